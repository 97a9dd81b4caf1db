"""The discrete model: particles (1D chain now; spheres with beam bonds next) and its participant loop."""
