"""Embedded default station.toml and job.toml (package data, read via importlib.resources)."""
