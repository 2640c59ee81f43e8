"""`python -m agent`: one robot's agent process (see zenform.nodes.agent)."""
