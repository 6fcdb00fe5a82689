"""Pharos clients: the Python SDK, simulated fleet and pedestrian feed, MAVLink bridge and vehicle."""
