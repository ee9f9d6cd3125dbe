"""Diagnostics: each answers one question about a planning failure (docs/scripts.md)."""
