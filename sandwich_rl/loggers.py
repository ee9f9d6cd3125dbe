"""Training and evaluation metrics through TorchRL's loggers (``torchrl.record.loggers``).

``recipes/pretrain.py`` and ``recipes/evaluate.py`` take ``--logger csv|tensorboard|wandb|none``
(CSV by default: no extra package). The CSV logger writes one ``<name>.csv`` of ``step,value``
lines per scalar under ``<run dir>/logs/scalars/``; a resumed run first drops the lines of the
steps it plays again (:func:`truncate_csv`), so a log never holds a step twice.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> run = Path(tempfile.mkdtemp())
    >>> logger = make_logger("csv", run)
    >>> for step in (1, 2, 3):
    ...     logger.log_scalar("train/loss", 1.0 / step, step=step)
    >>> truncate_csv(run, 2)
    >>> read_csv(run, "train/loss")
    [(1, 1.0), (2, 0.5)]
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

__all__ = ["LOGGERS", "make_logger", "read_csv", "truncate_csv"]

LOGGERS = ("csv", "tensorboard", "wandb", "none")
EXPERIMENT = "logs"  # <run dir>/logs/scalars/<name>.csv for the CSV logger
_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


def make_logger(kind: str, run_dir: str | Path):
    """A TorchRL logger writing under ``run_dir`` (``None`` for ``"none"``).

    Raises:
        ValueError: an unknown kind, or one whose package is not installed (naming it).
    """
    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}; choose from {LOGGERS}")
    if kind == "none":
        return None
    package = _PACKAGES.get(kind)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ValueError(f"the {kind} logger needs the {package} package: pip install {package} (or --logger csv)")
    from torchrl.record.loggers import get_logger

    return get_logger(kind, logger_name=str(run_dir), experiment_name=EXPERIMENT)


def _csv_files(run_dir: str | Path):
    return sorted((Path(run_dir) / EXPERIMENT / "scalars").rglob("*.csv"))


def truncate_csv(run_dir: str | Path, step: int) -> None:
    """Drops the CSV lines logged after ``step`` (a run resumed from its checkpoint at ``step``)."""
    for file in _csv_files(run_dir):
        lines = file.read_text().splitlines()
        kept = [line for line in lines if line and int(float(line.split(",", 1)[0])) <= step]
        file.write_text("".join(line + "\n" for line in kept))


def read_csv(run_dir: str | Path, name: str) -> list[tuple[int, float]]:
    """``(step, value)`` pairs of one scalar of the CSV logger (empty if never logged)."""
    file = Path(run_dir) / EXPERIMENT / "scalars" / f"{name}.csv"
    if not file.is_file():
        return []
    pairs = (line.split(",", 1) for line in file.read_text().splitlines() if line)
    return [(int(float(s)), float(v)) for s, v in pairs]
