"""Command-line scripts beside the recipes, run from the repository root as ``python -m scripts.<folder>.<name>``.

``tools``: what a user needs to read, compare and package results and checkpoints; ``diagnostics``:
one question each about a planning failure; ``maintenance``: the project's own upkeep. Each is
listed with its command in ``docs/scripts.md``. Scripts import the library and ``envs``, never a
recipe.
"""
