"""The compiled (numba) driving world, the planner's objective and its L-BFGS-B."""
