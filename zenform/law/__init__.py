"""The control law (the paper's eqs 6-18) and its centralized reference simulator."""
