"""Episode videos: what the agent saw beside its goal, cycle by cycle, as an animated GIF.

``recipes/evaluate.py --video N`` writes one for each of the first ``N`` episodes of every cell,
beside the records (``OUT/videos/<condition>/<arm>/seed<s>/ep<e>.gif``). Each frame is the observed
frame (left) and the goal frame (right), enlarged, under a line with the cycle and the cost of
the plan made from it (the latent distance the model expects the plan to leave to the goal), and a
line with the adaptation loss of the step taken after that cycle's block and the one-step
prediction error; a frame bordered green is a success. Where the rollout carries the proprio the
model imagines along its plan (``imagined_proprio``, see
:class:`~sandwich_rl.AdaptivePlanningPolicy`) and a map from proprio to the frame is given
(``to_pixels``, e.g. ``PointMazeEnv.proprio_pixels``), the observed frame shows that imagined path
in magenta, a dot at the end of each planned block, from the agent's measured position. :func:`side_by_side` puts two arms' videos of the same episode next to each
other (``docs/medium_maze_damping50x.gif``).

Examples:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from tensordict import TensorDict
    >>> frames = torch.zeros(3, 16, 16, 3, dtype=torch.uint8)
    >>> rollout = TensorDict({"pixels": frames, "goal_pixels": frames, "adapt_loss": torch.rand(3, 1),
    ...                       "prediction_error": torch.rand(3, 1),
    ...                       "next": {"pixels": frames, "success": torch.zeros(3, 1, dtype=torch.bool)}}, [3])
    >>> path = write_gif(Path(tempfile.mkdtemp()) / "ep.gif", episode_frames(rollout, title="demo"))
    >>> count_frames(path)
    4
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

__all__ = ["count_frames", "episode_frames", "side_by_side", "write_gif"]

SCALE = 4
TEXT_H = 14
_SUCCESS = (40, 200, 60)
_PATH = (230, 0, 200)


def _image(pixels) -> Image.Image:
    array = np.asarray(pixels.cpu() if hasattr(pixels, "cpu") else pixels, dtype=np.uint8)
    return Image.fromarray(array).resize((array.shape[1] * SCALE, array.shape[0] * SCALE), Image.NEAREST)


def _fmt(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3g}"


def _draw_path(view: Image.Image, points: np.ndarray) -> None:
    """Draws ``points`` ``(n, 2)`` (frame coordinates, the first one the agent) on an enlarged frame."""
    xy = [tuple(p) for p in (np.asarray(points, dtype=np.float64) * SCALE).tolist()]
    draw = ImageDraw.Draw(view)
    draw.line(xy, fill=_PATH, width=2)
    for x, y in xy[1:]:
        draw.ellipse([x - 2.5, y - 2.5, x + 2.5, y + 2.5], fill=_PATH)


def episode_frames(rollout, title: str = "", to_pixels=None) -> list[Image.Image]:
    """One image per observation of an episode ``rollout`` (``env.rollout`` of the planning
    policy): its ``T`` observed frames and the last next frame, each beside the goal frame.

    ``to_pixels`` maps proprio readings ``(n, proprio_in)`` to frame coordinates ``(n, 2)``
    (column, row; the frame spans ``[0, size]``): with it and a rollout holding
    ``imagined_proprio`` ``(T, horizon, proprio_in)``, each planning frame shows the imagined path.
    """
    pixels = list(rollout["pixels"]) + [rollout["next", "pixels"][-1]]
    paths = []
    if to_pixels is not None and "imagined_proprio" in rollout.keys():
        measured, imagined = rollout["proprio"].cpu().numpy(), rollout["imagined_proprio"].cpu().numpy()
        paths = [to_pixels(np.concatenate([measured[t][None], imagined[t]])) for t in range(len(imagined))]
    goal = _image(rollout["goal_pixels"][0])
    losses = rollout["adapt_loss"].reshape(-1).tolist() if "adapt_loss" in rollout.keys() else []
    errors = rollout["prediction_error"].reshape(-1).tolist() if "prediction_error" in rollout.keys() else []
    costs = rollout["plan_cost"].reshape(-1).tolist() if "plan_cost" in rollout.keys() else []
    success = rollout["next", "success"].reshape(-1).tolist()
    frames = []
    for t, obs in enumerate(pixels):
        view = _image(obs)
        if t < len(paths):
            _draw_path(view, paths[t])
        canvas = Image.new("RGB", (view.width + goal.width + 6, view.height + 2 * TEXT_H + 6), "white")
        canvas.paste(view, (2, 2 * TEXT_H + 4))
        canvas.paste(goal, (view.width + 4, 2 * TEXT_H + 4))
        draw = ImageDraw.Draw(canvas)
        cost = f"  plan cost {_fmt(costs[t])}" if t < len(costs) else ""
        draw.text((2, 1), f"{title}  cycle {t}{cost}", fill="black")
        if t < len(losses):
            line = f"adapt loss {_fmt(losses[t])}  pred err {_fmt(errors[t] if t < len(errors) else None)}"
        else:
            line = "end of episode"
        legend = "   (observed, imagined path | goal)" if t < len(paths) else "   (observed | goal)"
        draw.text((2, TEXT_H + 1), line + legend, fill="black")
        if t > 0 and success[t - 1]:
            draw.rectangle([0, 2 * TEXT_H + 2, view.width + 3, canvas.height - 1], outline=_SUCCESS, width=2)
        frames.append(canvas)
    return frames


def side_by_side(*videos: list[Image.Image]) -> list[Image.Image]:
    """Frames of several videos of the same episode next to each other; a video that ended
    earlier (an early success) holds its last frame."""
    n = max(len(v) for v in videos)
    out = []
    for t in range(n):
        parts = [v[min(t, len(v) - 1)] for v in videos]
        canvas = Image.new("RGB", (sum(p.width for p in parts) + 4 * (len(parts) - 1), max(p.height for p in parts)), "gray")
        x = 0
        for p in parts:
            canvas.paste(p, (x, 0))
            x += p.width + 4
        out.append(canvas)
    return out


def write_gif(path: str | Path, frames: list[Image.Image], fps: float = 2.0) -> Path:
    """Writes ``frames`` as a looping GIF (written to a temporary name, then moved: never half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0,
                   optimize=True)
    tmp.replace(path)
    return path


def count_frames(path: str | Path) -> int:
    """Decodes a written GIF and counts its frames."""
    with Image.open(path) as image:
        return getattr(image, "n_frames", 1)
