"""Writes ``docs/conditions.png``: one observed frame per task and per appearance shift.

Rows: the tasks (Diverse Maze on a training and an unseen layout), the PushObj shapes, the
appearance shifts. Every frame of a row group is drawn from the same seed, so within a task the
frames show the same state and differ only by the shift.

    python -m scripts.maintenance.render_conditions   # from the repository root
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import envs

ROWS = {
    "tasks": [
        ("medium_maze/none", {}),
        ("diverse_maze/unseen_layouts", {"layout": "diverse_train"}),
        ("diverse_maze/unseen_layouts", {}),
        ("pusht/none", {}),
    ],
    "PushObj shapes": [(name, {}) for name in envs.list_conditions("pushobj/*") if "+" not in name],
    "appearance shifts": [
        (name, {})
        for name in envs.list_conditions("primary")
        if envs.get_condition(name).kind == "appearance"
    ],
}


def title(name: str, kwargs: dict) -> str:
    if kwargs.get("layout") == "diverse_train":
        return "diverse_maze/train_layouts"
    return name


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/conditions.png"))
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    n_cols = max(len(cells) for cells in ROWS.values())
    fig, axes = plt.subplots(len(ROWS), n_cols, figsize=(2.0 * n_cols, 2.3 * len(ROWS)), squeeze=False)
    for row, (group, cells) in zip(axes, ROWS.items()):
        for ax in row:
            ax.axis("off")
        for ax, (name, kwargs) in zip(row, cells):
            env = envs.make_env(name, seed=args.seed, image_size=args.image_size, **kwargs)
            ax.imshow(env.reset()["pixels"].numpy(), interpolation="nearest")
            ax.set_title(title(name, kwargs), fontsize=8)
        row[0].text(-0.12, 0.5, group, transform=row[0].transAxes, rotation=90, ha="right", va="center")
    fig.suptitle(f"Observed frames per condition ({args.image_size} px, seed {args.seed})", fontsize=11)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)


if __name__ == "__main__":
    main()
