"""Experiments: network impairment, scripted faults, parameter sweeps."""
