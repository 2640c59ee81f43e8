"""Scenario files and run settings: parsed once into typed, frozen values."""
