"""Offline trajectory buffers on disk (the collection recipe's format) and window sampling."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, Sampler

__all__ = ["action_statistics", "collect_config", "load_buffer", "proprio_statistics", "read_rows",
           "trajectory_arrays", "window_frames"]

PROGRESS_FILE = "collect_progress.json"  # written by recipes/collect.py beside its buffer
_READ_CHUNK = 4096  # rows per read from a memory-mapped storage: bounds the memory of a pass


def load_buffer(path: str | Path, sampler: Sampler | None = None, batch_size: int | None = None) -> ReplayBuffer:
    """Opens a buffer written by ``recipes/collect.py`` (memory-mapped, nothing is read into RAM).

    Args:
        path: ``DIR`` or ``DIR/heldout``.
        sampler: e.g. ``SliceSampler(slice_len=4, traj_key="episode")`` for 4-frame windows
            that never cross trajectories. Defaults to a ``RandomSampler`` over rows.
        batch_size: default batch size of :meth:`~torchrl.data.ReplayBuffer.sample`.

    Examples:
        >>> from torchrl.data.replay_buffers import SliceSampler
        >>> rb = load_buffer("data/medium_maze", SliceSampler(slice_len=4, traj_key="episode"), 256)  # doctest: +SKIP
        >>> rb.sample()["pixels"].shape  # doctest: +SKIP
        torch.Size([256, 64, 64, 3])
    """
    path = Path(path)
    meta = path / "storage" / "storage_metadata.json"
    if not meta.is_file():
        raise FileNotFoundError(f"{path} holds no buffer written by recipes/collect.py (no {meta})")
    length = json.loads(meta.read_text())["len"]
    storage = LazyMemmapStorage(length, scratch_dir=path / "storage", existsok=True)
    storage.loads(path / "storage")
    return ReplayBuffer(storage=storage, sampler=sampler or RandomSampler(), batch_size=batch_size)


def collect_config(path: str | Path) -> dict:
    """The arguments ``recipes/collect.py`` wrote a buffer with (``DIR`` or ``DIR/heldout``), or ``{}``.

    Examples:
        >>> collect_config("no/such/buffer")
        {}
    """
    path = Path(path)
    for candidate in (path / PROGRESS_FILE, path.parent / PROGRESS_FILE):
        if candidate.is_file():
            return json.loads(candidate.read_text()).get("config", {})
    return {}


POOLED_KEYS = ("task", "condition", "image_size")


def collection_differences(reference: str | Path, other: str | Path, keys: tuple[str, ...] = POOLED_KEYS) -> list[str]:
    """What makes collection ``other`` another collection than ``reference`` for pooling: for
    each of ``keys`` of their :func:`collect_config` that differ, ``"key 'theirs', not 'ours'"``
    (empty when they may be pooled: one task, shift condition and frame size).

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> a, b = Path(tempfile.mkdtemp()), Path(tempfile.mkdtemp())
        >>> _ = (a / "collect_progress.json").write_text(json.dumps({"config": {"task": "pusht", "image_size": 64}}))
        >>> _ = (b / "collect_progress.json").write_text(json.dumps({"config": {"task": "pusht", "image_size": 32}}))
        >>> collection_differences(a, b)
        ['image_size 32, not 64']
    """
    ours, theirs = collect_config(reference), collect_config(other)
    return [f"{k} {theirs.get(k)!r}, not {ours.get(k)!r}" for k in keys if ours.get(k) != theirs.get(k)]


def read_rows(buffer: ReplayBuffer, keys: list[str], index: torch.Tensor | None = None) -> TensorDictBase:
    """Rows ``index`` (all by default, in that order) of ``keys`` from the buffer's storage.

    A slice of a memory-mapped storage is a view: selecting the keys before indexing reads
    only those keys of those rows from disk.
    """
    if index is None:
        return torch.cat([buffer.storage.get(slice(i, min(i + _READ_CHUNK, len(buffer)))).select(*keys).clone()
                          for i in range(0, len(buffer), _READ_CHUNK)])
    rows, order = torch.sort(index)
    chunks = []
    for i in range(0, len(rows), _READ_CHUNK):
        part = rows[i : i + _READ_CHUNK]
        lo, hi = int(part[0]), int(part[-1]) + 1
        chunks.append(buffer.storage.get(slice(lo, hi)).select(*keys)[part - lo])
    return torch.cat(chunks)[torch.argsort(order)]


def trajectory_arrays(buffer: ReplayBuffer, keys: list[str]) -> dict[str, np.ndarray]:
    """``keys`` of a buffer's trajectories as arrays ``(trajectories, rows, ...)``, each trajectory's
    rows in step order and trajectories by id (all trajectories must have the same length).

    Only ``keys`` (and ``episode``, ``step``) are read from disk, in chunks: no frames unless asked.
    """
    rows = read_rows(buffer, [*dict.fromkeys([*keys, "episode", "step"])])
    rows = rows[torch.argsort(rows["episode"] * (int(rows["step"].max()) + 1) + rows["step"])]  # by id, then step
    n_traj = int(rows["episode"].unique().numel())
    return {k: rows[k].reshape(n_traj, -1, *rows[k].shape[1:]).numpy() for k in keys}


def proprio_statistics(buffer: ReplayBuffer, max_rows: int = 100_000) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of ``proprio`` over (up to ``max_rows`` evenly spaced) rows of a buffer."""
    n = len(buffer)
    index = torch.linspace(0, n - 1, min(n, max_rows)).long()
    proprio = buffer.storage.get(index)["proprio"].float()
    return proprio.mean(0), proprio.std(0).clamp_min(1e-6)


def action_statistics(buffer: ReplayBuffer, max_rows: int = 100_000) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std per action dimension ``(action_in,)`` of the executed blocks of a buffer.

    Rows whose ``action_valid`` is False (the last row of a trajectory, zeros) are left out; the
    statistics are pooled over the blocks' low-level steps (every step of a block is the same
    kind of action), as DINO-WM normalises each action dimension.
    """
    n = len(buffer)
    index = torch.linspace(0, n - 1, min(n, max_rows)).long()
    rows = buffer.storage.get(index)
    actions = rows["action"][rows["action_valid"]].float()  # (N, frameskip, action_in)
    if actions.shape[0] < 2:
        raise ValueError(f"{actions.shape[0]} executed action blocks: too few to fit action statistics")
    flat = actions.reshape(-1, actions.shape[-1])
    return flat.mean(0), flat.std(0).clamp_min(1e-6)


def window_frames(windows: TensorDictBase, history: int) -> tuple[TensorDictBase, TensorDictBase]:
    """Dense windows ``(B, K + 1)`` → the ``(frames, windows)`` layout of the adaptation loss.

    ``frames`` is the flattened ``(B * (K + 1),)`` tensordict; ``windows`` has ``index`` and
    ``mask`` of shape ``(B, K)`` so that position ``j`` of window ``b`` predicts frame
    ``index + 1`` from frames ``index - j .. index``.
    """
    b, length = windows.shape
    if length != history + 1:
        raise ValueError(f"windows must hold K + 1 = {history + 1} frames, got {length}")
    frames = windows.reshape(-1)
    index = torch.arange(b)[:, None] * length + torch.arange(history)[None, :]
    return frames, TensorDict({"index": index, "mask": torch.ones(b, history, dtype=torch.bool)}, [b, history])
