"""The adaptation buffer: the most recent observed transitions of the current episode."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

__all__ = ["ADAPTATION_BUFFER_SIZE", "AdaptationBuffer"]

ADAPTATION_BUFFER_SIZE = 5
"""Transitions the adaptation loss is computed on: the five most recent (paper §III-B)."""


class AdaptationBuffer(ReplayBuffer):
    """A FIFO :class:`~torchrl.data.ReplayBuffer` of the ``capacity`` most recent transitions.

    Each entry is one observed transition ``(o_i, a_i, o_{i+1})`` stored as a tensordict with
    ``pixels``, ``proprio`` (optional), ``action``, ``("next", "pixels")``,
    ``("next", "proprio")``, plus ``episode`` and ``step`` counters. The storage is a ring of
    size ``capacity``, so the oldest transition is overwritten first.

    :meth:`windows` turns the stored transitions into every window of up to ``K`` consecutive
    transitions (paper §III-B: five transitions, K = 3 → 12 windows); windows never cross an
    episode or a gap in the step counter.

    Args:
        capacity: transitions kept (5 in the paper).
        history: the predictor context ``K``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> buf = AdaptationBuffer(capacity=5, history=3)
        >>> obs = lambda i: TensorDict({"pixels": torch.full((4, 4, 3), i, dtype=torch.uint8),
        ...                             "proprio": torch.full((4,), float(i))}, [])
        >>> for i in range(7):
        ...     buf.add_transition(obs(i), torch.zeros(5, 2), obs(i + 1), episode=0, step=i)
        >>> len(buf)
        5
        >>> frames, windows = buf.windows()
        >>> frames["proprio"][:, 0].tolist()
        [2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
        >>> int(windows["mask"].sum())
        12
    """

    def __init__(self, capacity: int = ADAPTATION_BUFFER_SIZE, history: int = 3):
        if capacity < 1 or history < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}" if capacity < 1
                             else f"history must be at least 1, got {history}")
        super().__init__(storage=LazyTensorStorage(capacity), batch_size=capacity)
        self.capacity = capacity
        self.history = history

    def add_transition(
        self,
        obs: TensorDictBase,
        action: torch.Tensor,
        next_obs: TensorDictBase,
        *,
        episode: int,
        step: int,
    ) -> None:
        """Stores ``(obs, action, next_obs)``; ``obs`` holds ``pixels`` and optionally ``proprio``."""
        entry = obs.select(*[k for k in ("pixels", "proprio") if k in obs.keys()]).clone()
        entry["action"] = action.detach().clone()
        entry["next"] = next_obs.select(*entry.exclude("action").keys()).clone()
        entry["episode"] = torch.tensor(episode, dtype=torch.int64)
        entry["step"] = torch.tensor(step, dtype=torch.int64)
        self.add(entry)

    def transitions(self) -> TensorDictBase:
        """All stored transitions in time order (oldest first)."""
        if len(self) == 0:
            raise RuntimeError("the adaptation buffer is empty")
        data = self.storage.get(torch.arange(len(self)))
        order = torch.argsort(data["episode"] * (1 << 32) + data["step"])
        return data[order]

    def windows(self) -> tuple[TensorDictBase, TensorDictBase]:
        """Frames and windows for the adaptation loss.

        Returns:
            ``frames``: a tensordict of the distinct observations, in time order (``n + r``
            frames for ``n`` transitions in ``r`` runs of consecutive steps), with ``pixels``,
            ``proprio``, and ``action`` (the action taken from that frame; zeros for a run's
            last frame).
            ``windows``: a tensordict of batch size ``(W, K)`` with ``index`` (the frame that is
            input at each position; the target is ``index + 1``) and ``mask`` (valid positions).
            Window ``w`` starts at a transition; position ``j`` of it is the final prediction of
            the window of length ``j + 1``, so the valid positions are exactly all windows of
            up to ``K`` consecutive transitions.
        """
        data = self.transitions()
        n = data.shape[0]
        new_run = torch.ones(n, dtype=torch.bool)
        new_run[1:] = (data["episode"][1:] != data["episode"][:-1]) | (data["step"][1:] != data["step"][:-1] + 1)
        frames, starts, run_end = [], [], []
        for i in range(n):
            if new_run[i]:
                if i:
                    frames.append(_last_frame(data[i - 1]))
                    run_end.append(len(frames))
            starts.append(len(frames))
            frames.append(data[i].exclude("next"))
        frames.append(_last_frame(data[n - 1]))
        run_end.append(len(frames))
        frames = torch.stack(frames)  # (F,)
        ends = torch.tensor([next(e for e in run_end if e > s) for s in starts])  # frame after run end
        start = torch.tensor(starts)
        pos = torch.arange(self.history)
        index = start[:, None] + pos[None, :]  # (W, K)
        mask = index < (ends[:, None] - 1)  # the target index + 1 must lie in the same run
        index = torch.where(mask, index, start[:, None])
        windows = TensorDict({"index": index, "mask": mask}, [len(starts), self.history])
        return frames, windows


def _last_frame(transition: TensorDictBase) -> TensorDictBase:
    frame = transition["next"].clone()
    frame["action"] = torch.zeros_like(transition["action"])
    frame["episode"] = transition["episode"]
    frame["step"] = transition["step"] + 1
    return frame
