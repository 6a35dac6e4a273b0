"""Zenoh: status publishing, operator command queryables, and the client the CLI uses."""
