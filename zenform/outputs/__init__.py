"""Outputs: recording, metrics, the report figure, rerun, result folders."""
