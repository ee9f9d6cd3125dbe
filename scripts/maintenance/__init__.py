"""Maintenance: mutation scores, the README's condition frames, packing records (docs/scripts.md)."""
