"""Numerics shared by the solvers and the interface: weights, natural-neighbour interpolation, nodal integration."""
