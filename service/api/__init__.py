"""Payloads the daemon publishes and the commands it answers, defined once (pydantic)."""
