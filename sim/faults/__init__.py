"""Fault injection ([faults]): lossy, late and cut measurement and broadcast channels, GPS outages, failed robots."""
