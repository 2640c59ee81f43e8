"""`python -m leader`: the virtual leader process (see zenform.leader_node)."""
