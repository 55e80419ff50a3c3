"""Simulated devices: every one reads the same simulated world."""
