"""Command-line argument types shared by the recipes."""
from __future__ import annotations

import argparse

__all__ = ["at_least"]


def at_least(minimum: int):
    """An argparse ``type``: an integer of at least ``minimum``, so that a count that cannot mean
    anything (``--episodes 0``, ``--workers 0``, negative steps) is argparse's error naming the option.

    Examples:
        >>> parser = argparse.ArgumentParser(prog="evaluate.py", exit_on_error=False)
        >>> _ = parser.add_argument("--episodes", type=at_least(1))
        >>> parser.parse_args(["--episodes", "3"]).episodes
        3
        >>> parser.parse_args(["--episodes", "0"])
        Traceback (most recent call last):
        ...
        argparse.ArgumentError: argument --episodes: must be at least 1, got 0
    """

    def count(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return count
