"""`python -m launch`: the launcher (zenform run / agents / router)."""
