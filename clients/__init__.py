"""Clients of the sean-together server that are written in Python (the simulator)."""
