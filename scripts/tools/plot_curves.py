"""Held-out prediction error of several pretraining runs on one plot, continued runs joined on.

    python -m scripts.tools.plot_curves runs/pretrain/pusht_slow runs/pretrain/pusht_mix_vc0_8k --out curves.png

Each run directory's ``log.jsonl`` gives its held-out latent prediction MSE against steps. A run
started with ``--init-from OTHER/last.pt`` is drawn after the run it came from (its steps offset
by the steps that run had trained), so a continued run reads as one curve; one started from a
saved checkpoint is drawn after the run its checkpoint names (``--run-dir`` of its recipe), when
that run directory is here. The errors of runs
on different data are each on their own held-out split: compare shapes, not levels, across data.

It also prints the curves as a table (held-out MSE per logged step, one column per run) and each
run's mean wall time per training step (its last logged ``time`` over its steps, validation
included), e.g. to compare fp32 and ``--autocast bfloat16`` runs on the same data and seed.
"""
from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path


def val_curve(run_dir: Path) -> tuple[list[int], list[float]]:
    """(steps, held-out prediction MSE) of a run, steps counted from the first run it continues."""
    if not (run_dir / "log.jsonl").is_file():
        raise SystemExit(f"{run_dir}: no log.jsonl (not a recipes/pretrain.py run directory)")
    rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "val_pred" in r]
    errors = [r["val_pred"] for r in rows if "val_pred" in r]
    args = json.loads((run_dir / "args.json").read_text()) if (run_dir / "args.json").is_file() else {}
    parent = args.get("init_from", "None")
    if parent != "None" and Path(parent).is_dir():  # a saved checkpoint: continue the run that made it
        recipe = shlex.split(json.loads((Path(parent) / "config.json").read_text())["metadata"].get("recipe", ""))
        parent = str(Path(recipe[recipe.index("--run-dir") + 1]) / "last.pt") if "--run-dir" in recipe else "None"
        if parent != "None" and not Path(parent).parent.joinpath("log.jsonl").is_file():
            parent = "None"  # that run is not on this machine: the curve starts at 0
    if parent != "None":
        parent_steps, _ = val_curve(Path(parent).parent)
        offset = parent_steps[-1] if parent_steps else 0
        steps = [s + offset for s in steps]
    return steps, errors


def seconds_per_step(run_dir: Path) -> float:
    """Mean wall time per step of one run (no continuation): its last logged time over its steps."""
    rows = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    return rows[-1]["time"] / rows[-1]["step"] if rows else float("nan")


def table(runs: list[Path], curves: dict) -> str:
    """The held-out curves side by side as a markdown table, with each run's seconds per step."""
    steps = sorted({s for c in curves.values() for s in c})
    lines = ["| step | " + " | ".join(r.name for r in runs) + " |", "|---" * (len(runs) + 1) + "|"]
    for step in steps:
        cells = [f"{curves[r][step]:.4f}" if step in curves[r] else "" for r in runs]
        lines.append(f"| {step} | " + " | ".join(cells) + " |")
    lines.append("| s / step | " + " | ".join(f"{seconds_per_step(r):.3f}" for r in runs) + " |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    curves = {}
    for run in args.runs:
        steps, errors = val_curve(run)
        curves[run] = dict(zip(steps, errors))
        ax.plot(steps, errors, "o-", ms=3, label=run.name)
    print(table(args.runs, curves))
    ax.set(xlabel="training step (continued runs after their parent)", ylabel="held-out latent prediction MSE",
           yscale="log", title="pretraining runs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
