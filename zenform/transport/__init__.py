"""Messages and transport: the wire schema, the Bus seam and its implementations."""
