"""Shipped actuator descriptions (TOML data files)."""
