"""The continuum model: natural-neighbour interpolation with nodal integration (1D bar now) and its participant loop."""
