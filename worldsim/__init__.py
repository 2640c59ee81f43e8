"""`python -m worldsim`: ground truth, clock and recorder (see zenform.nodes.world)."""
