"""`python -m leader`: the virtual leader process (see zenform.nodes.leader)."""
