"""Tools a user needs: tables, curves, model cards, videos, grid costs, checkpoint snapshots (docs/scripts.md)."""
