"""Shared wiring of the HTTP services."""
