"""Packaged recipes offered by ``chipcell demo --serve`` (package data)."""
