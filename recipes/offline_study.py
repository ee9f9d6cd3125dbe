"""Offline adaptation study: how much shifted data each arm needs, and what planning gains from it.

Usage::

    python recipes/offline_study.py --checkpoints checkpoints --conditions pusht/kv2x medium_maze/damping50x \\
        --out results/offline/main

For each condition (default ``pusht/kv2x`` and ``medium_maze/damping50x``), with the
condition's checkpoint ``CHECKPOINTS/<model>``:

1. **data**: the buffer ``DATA/<condition>`` (``/`` written ``__``), recorded under the
   condition's shifts with ``recipes/collect.py --condition`` at the checkpoint's image size
   (collected first if absent; the collection resumes like any other).
2. **fits**: every arm of ``--arms`` (default Sandwich and AdaJEPA's three) fitted with
   ``sandwich_rl.offline.fit_arm`` on at most each of ``--sizes`` transitions, all scored on
   the same held-out trajectories; parameters and provenance go to
   ``OUT/fits/<condition>/<arm>/n<size>``.
3. **planning**: evaluation cells (``envs.benchmark.run_cell``) of four variants:
   ``frozen``, ``online`` (Sandwich adapted online, the paper's protocol), ``offline``
   (Sandwich fitted on ``--eval-size`` transitions, a fixed correction) and ``offline_online``
   (the offline fit as the starting point of every episode's online adaptation), records under
   ``OUT/eval/<condition>/<variant>``.

Then ``OUT/study.md`` (tables) and ``OUT/study.png`` (validation error vs transitions per arm;
success rate per variant). Beside the raw error the report gives each fit's
``sandwich_rl.offline.score_arm`` (error over target variance, and the targets' spread:
variance against the frozen model's and effective dimensions), cached in ``score.json`` next to
the fit: arms that adapt the encoder change their own targets, and only these tell a better
predictor from a collapsed latent. Started again with the same arguments the study skips finished
fits and episodes; ``OUT/study.json`` pins the arguments, and other arguments into the same
directory are refused.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402
from sandwich_rl import JEPAWorldModel, make_arm  # noqa: E402
from sandwich_rl.cli import at_least  # noqa: E402
from sandwich_rl.data import load_buffer  # noqa: E402
from envs.benchmark import run_cell  # noqa: E402
from sandwich_rl.evaluation import EVAL_PRESETS, RecordStore  # noqa: E402
from sandwich_rl.locking import command_lock, replace_file  # noqa: E402
from sandwich_rl.offline import (  # noqa: E402
    PARAMS_FILE, PROVENANCE_FILE, fit_arm, load_arm_parameters, read_provenance, save_arm_parameters, score_arm,
)

log = logging.getLogger("offline_study")
COLLECT = Path(__file__).resolve().parent / "collect.py"
VARIANTS = {  # name: (arm, loads the offline fit, adapts online)
    "frozen": ("frozen", False, True),
    "online": ("sandwich", False, True),
    "offline": ("sandwich", True, False),
    "offline_online": ("sandwich", True, True),
}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--conditions", nargs="+", default=["pusht/kv2x", "medium_maze/damping50x"])
    p.add_argument("--checkpoints", type=Path, default=Path("checkpoints"))
    p.add_argument("--data", type=Path, default=Path("data/shifted"), help="where the shifted buffers live")
    p.add_argument("--collect-episodes", type=at_least(1), default=200, help="trajectories per shifted buffer")
    p.add_argument("--blocks-per-episode", type=at_least(1), default=20)
    p.add_argument("--collect-args", default="",
                   help="more recipes/collect.py options for the shifted buffers, e.g. '--push-speed 3 8' to "
                        "record pushes like the checkpoint's training data")
    p.add_argument("--arms", nargs="+", default=["sandwich", "predlast", "predfirst", "lora"])
    p.add_argument("--sizes", nargs="+", type=at_least(1), default=[200, 400, 800, 1600, 3200],
                   help="--max-transitions of the fits")
    p.add_argument("--eval-size", type=at_least(1), help="transitions of the Sandwich fit planned with (default: the largest)")
    p.add_argument("--epochs", type=at_least(1), default=20)
    p.add_argument("--batch-size", type=at_least(1), default=64)
    p.add_argument("--val-fraction", type=float, default=0.2)
    p.add_argument("--patience", type=at_least(0), default=3)
    p.add_argument("--seed", type=at_least(0), default=0, help="collection, split and fit seed")
    p.add_argument("--preset", default="cpu", choices=sorted(EVAL_PRESETS))
    p.add_argument("--episodes", type=at_least(1), help="override the preset's episodes per seed")
    p.add_argument("--seeds", nargs="+", type=at_least(0), help="override the preset's evaluation seeds")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--threads", type=at_least(1), default=1)
    p.add_argument("--out", type=Path, default=Path("results/offline/main"))
    return p.parse_args(argv)


def slug(condition: str) -> str:
    return condition.replace("/", "__")


def collect(condition: str, buffer: Path, image_size: int, args) -> None:
    if (buffer / "collect_progress.json").is_file():
        progress = json.loads((buffer / "collect_progress.json").read_text())
        if progress["completed"] == progress["config"]["episodes"]:
            return
    cmd = [sys.executable, str(COLLECT), "--condition", condition, "--episodes", str(args.collect_episodes),
           "--blocks-per-episode", str(args.blocks_per_episode), "--seed", str(args.seed),
           "--image-size", str(image_size), "--out", str(buffer), *shlex.split(args.collect_args)]
    log.info("collecting %s", " ".join(cmd))
    subprocess.run(cmd, check=True)


def fit_dir(args, condition: str, arm: str, size: int) -> Path:
    return args.out / "fits" / slug(condition) / arm / f"n{size}"


SCORE_FILE = "score.json"


def scored(prov: dict, fit: Path, wm, buffer, frozen_scores: dict) -> dict:
    """The provenance with ``score``: :func:`~sandwich_rl.offline.score_arm` of the fitted arm and
    of the frozen model on the fit's validation trajectories (cached in ``fit/score.json``)."""
    file = fit / SCORE_FILE
    if file.is_file():
        return {**prov, "score": json.loads(file.read_text())}
    history, episodes = prov["settings"]["history"], tuple(prov["val_episodes"])
    if episodes not in frozen_scores:
        frozen_scores[episodes] = score_arm(make_arm("frozen", wm), buffer, episodes, history=history)
    arm = make_arm(prov["arm"], wm)
    load_arm_parameters(arm, fit)
    score = {"arm": score_arm(arm, buffer, episodes, history=history), "frozen": frozen_scores[episodes]}
    replace_file(file, json.dumps(score, indent=2))
    return {**prov, "score": score}


def mean(xs):
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    return sum(xs) / len(xs) if xs else math.nan


def write_report(args, fits: dict, evals: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = [f"# Offline adaptation study: {', '.join(args.conditions)}", "",
             "Validation latent prediction error (held-out shifted trajectories, the same for every size); "
             "`frozen` is the pretrained model's. Columns: the `--max-transitions` budget (transitions used).", ""]
    for condition in args.conditions:
        rows = fits[condition]
        lines += [f"## {condition}", "", "| arm | " + " | ".join(f"n{s}" for s in args.sizes) + " |",
                  "|---|" + "---|" * len(args.sizes)]
        frozen = next(iter(rows.values()))[0]["frozen_val_error"]
        lines.append("| frozen | " + " | ".join(f"{frozen:.5f}" for _ in args.sizes) + " |")
        for arm, provs in rows.items():
            lines.append(f"| {arm} | " + " | ".join(
                f"{p['final_val_error']:.5f} ({p['transitions']})" for p in provs) + " |")
        lines += ["", "Relative error: the same error divided by the variance of its targets (the arm's own "
                  "encoding of the validation frames; 1 = no better than the mean frame), then in brackets that "
                  "variance over the frozen model's and the targets' effective dimensions (participation ratio). "
                  "Arms that adapt the encoder (`lora`, the heads of `predlast` / `predfirst`) change their "
                  "targets: where the variance or the dimensions moved, their errors do not compare with the "
                  "others'.", "",
                  "| arm | " + " | ".join(f"n{s}" for s in args.sizes) + " |", "|---|" + "---|" * len(args.sizes)]
        frozen_score = next(iter(rows.values()))[0]["score"]["frozen"]
        lines.append("| frozen | " + " | ".join(
            f"{frozen_score['relative_error']:.4f} ({frozen_score['effective_dims']:.1f} dims)" for _ in args.sizes) + " |")
        for arm, provs in rows.items():
            cells = []
            for p in provs:
                fit, frozen = p["score"]["arm"], p["score"]["frozen"]
                ratio = fit["target_variance"] / frozen["target_variance"]
                cells.append(f"{fit['relative_error']:.4f} (×{ratio:.3g}, {fit['effective_dims']:.1f} dims)")
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Planning", "", f"Sandwich fitted on at most {args.eval_size} transitions; "
              f"preset `{args.preset}`.", "",
              "| condition | variant | success | episodes | mean prediction error | mean final distance |",
              "|---|---|---|---|---|---|"]
    for (condition, variant), records in evals.items():
        wins = sum(r["success"] for r in records)
        err = mean([mean(r["prediction_error"]) for r in records])
        rate = 100 * wins / max(1, len(records))
        dist = mean([r["final_distance"] for r in records])
        lines.append(f"| {condition} | {variant} | {rate:.1f}% | {len(records)} | {err:.5f} | {dist:.3f} |")
    lines += ["", "Paired episodes (same start, goal and planner noise): episodes the first variant solved "
              "and the second did not, and the reverse.", "", "| condition | variants | won | lost |", "|---|---|---|---|"]
    for condition in args.conditions:
        for a, b in (("online", "frozen"), ("offline", "frozen"), ("offline_online", "online")):
            if (condition, a) not in evals or (condition, b) not in evals:
                continue
            other = {(r["seed"], r["episode"]): r["success"] for r in evals[condition, b]}
            pairs = [(r["success"], other[r["seed"], r["episode"]]) for r in evals[condition, a]
                     if (r["seed"], r["episode"]) in other]
            won, lost = sum(x and not y for x, y in pairs), sum(y and not x for x, y in pairs)
            lines.append(f"| {condition} | {a} vs {b} | {won} | {lost} |")
    (args.out / "study.md").write_text("\n".join(lines) + "\n")

    panels = 2 * len(args.conditions) + 1
    fig, axes = plt.subplots(1, panels, figsize=(4.5 * panels, 3.6))
    for i, condition in enumerate(args.conditions):
        curves = (
            (axes[2 * i], "validation prediction MSE", lambda p: p["final_val_error"], lambda p: p["frozen_val_error"]),
            (axes[2 * i + 1], "MSE / target variance", lambda p: p["score"]["arm"]["relative_error"],
             lambda p: p["score"]["frozen"]["relative_error"]),
        )
        for ax, label, value, frozen in curves:
            for arm, provs in fits[condition].items():
                ax.plot([p["transitions"] for p in provs], [value(p) for p in provs], "o-", label=arm)
            ax.axhline(frozen(next(iter(fits[condition].values()))[0]), color="k", ls=":", label="frozen")
            ax.set(xscale="log", xlabel="fitting transitions", ylabel=label, title=condition)
            ax.set_xticks(args.sizes, [str(s) for s in args.sizes], fontsize=8)
            ax.minorticks_off()
            ax.legend(fontsize=8)
    ax = axes[-1]
    width = 0.8 / len(args.variants)
    for i, variant in enumerate(args.variants):
        rates = [100 * mean([float(r["success"]) for r in evals.get((c, variant), [])]) for c in args.conditions]
        bars = ax.bar([j + i * width for j in range(len(args.conditions))], rates, width, label=variant)
        ax.bar_label(bars, fmt="%.0f%%", fontsize=7)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(args.conditions))], args.conditions, fontsize=8)
    ax.set(ylabel="success rate (%)", title="planning", ylim=(0, 100))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "study.png", dpi=120)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    with command_lock(args.out, "offline study", min_free_mb=50):
        _study(args)


def _study(args):
    # ---- config ----
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    torch.set_num_threads(args.threads)
    args.sizes = sorted(set(args.sizes))
    args.eval_size = args.eval_size or args.sizes[-1]
    if args.eval_size not in args.sizes:
        raise SystemExit(f"--eval-size {args.eval_size} must be one of --sizes {args.sizes}")
    if "sandwich" not in args.arms and set(args.variants) & {"offline", "offline_online"}:
        raise SystemExit("the offline planning variants need the sandwich arm in --arms")
    # the study plans in fp32 whatever the preset's dtype: its committed records were played so
    settings = replace(EVAL_PRESETS[args.preset], planning_dtype="float32")
    settings = replace(settings, threads=args.threads, **{k: v for k, v in {
        "episodes": args.episodes, "seeds": tuple(args.seeds) if args.seeds else None}.items() if v is not None})
    spec = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k not in ("threads", "out")}
    defaults = vars(parse_args([]))
    spec["settings"] = settings.to_dict()
    args.out.mkdir(parents=True, exist_ok=True)
    spec_file = args.out / "study.json"
    # Options added since a study was started hold their defaults in it.
    saved = {**{k: v for k, v in spec.items() if v == defaults.get(k, object())},
             **json.loads(spec_file.read_text())} if spec_file.exists() else spec
    if saved != spec:
        raise SystemExit(f"{args.out} holds a study with other arguments ({spec_file}); use another --out")
    spec_file.write_text(json.dumps(spec, indent=2))

    fits, evals = {}, {}
    for condition in args.conditions:
        ckpt = args.checkpoints / envs.get_condition(condition).model
        wm = JEPAWorldModel.from_checkpoint(ckpt)
        buffer_dir = args.data / slug(condition)

        # ---- data ----
        collect(condition, buffer_dir, wm.config.image_size, args)
        buffer = load_buffer(buffer_dir)

        # ---- fits ----
        fits[condition], frozen_scores = {}, {}

        def fitted(arm_name: str, size: int, need_params: bool) -> Path:
            """The fit's directory, fitted now if it is not finished (``arm.json`` is written
            last), or if its parameters are needed and absent: the repository keeps a fit's
            provenance and score, not its regenerable ``arm.safetensors``."""
            out = fit_dir(args, condition, arm_name, size)
            if not (out / PROVENANCE_FILE).is_file() or (need_params and not (out / PARAMS_FILE).is_file()):
                log.info("fit %s on %s, at most %d transitions", arm_name, condition, size)
                arm = make_arm(arm_name, wm, init_seed=args.seed)
                result = fit_arm(arm, buffer, epochs=args.epochs, batch_size=args.batch_size,
                                 val_fraction=args.val_fraction, patience=args.patience, seed=args.seed,
                                 max_transitions=size)
                save_arm_parameters(arm, out, {"buffer": str(buffer_dir), "checkpoint": str(ckpt),
                                               "condition": condition, **result.summary()})
            return out

        for arm_name in args.arms:
            for size in args.sizes:
                out = fitted(arm_name, size, need_params=not (fit_dir(args, condition, arm_name, size) / SCORE_FILE).is_file())
                prov = read_provenance(out, require_params=False)
                fits[condition].setdefault(arm_name, []).append(scored(prov, out, wm, buffer, frozen_scores))

        # ---- planning ----
        for variant in args.variants:
            arm_name, offline, online = VARIANTS[variant]
            run_dir = args.out / "eval" / slug(condition) / variant
            store = RecordStore(run_dir)
            missing = any(set(range(settings.episodes)) - set(store.cell(condition, arm_name, seed))
                          for seed in settings.seeds)
            init = str(fitted("sandwich", args.eval_size, need_params=missing)) if offline else None
            cell_settings = replace(settings, init_params=init, online=online)
            for seed in settings.seeds:
                log.info("planning %s %s seed %d", condition, variant, seed)
                run_cell(condition, arm_name, seed, cell_settings, args.checkpoints, run_dir)
            evals[condition, variant] = [r for r in RecordStore(run_dir).load()
                                         if r["condition"] == condition and r["seed"] in settings.seeds
                                         and r["episode"] < settings.episodes]

    # ---- report ----
    write_report(args, fits, evals)
    log.info("wrote %s and %s", args.out / "study.md", args.out / "study.png")


if __name__ == "__main__":
    main()
