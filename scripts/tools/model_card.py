"""Writes ``<checkpoint>/README.md``: what the model is, how it was trained, and how it plans.

    python -m scripts.tools.model_card checkpoints/medium_maze --eval runs/frozen_medium_maze

Training facts come from the checkpoint's ``config.json`` (written by ``recipes/pretrain.py``);
success rates from the evaluation run's records (``recipes/evaluate.py``), with that run's command.
``--notes FILE`` appends a hand-written Markdown file (what the model departs from, its
diagnostics), so the whole card regenerates from the repository.
"""
import argparse
import json
import shlex
from pathlib import Path

from sandwich_rl import JEPAWorldModel
from sandwich_rl.evaluation import RecordStore
from sandwich_rl.metrics import condition_stats


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("--eval", type=Path, nargs="*", default=[], help="evaluation run directories")
    p.add_argument("--curves", type=Path, help="learning-curve PNG to copy beside the card")
    p.add_argument("--status", help="a sentence on what the model is fit for, shown under the title")
    p.add_argument("--notes", type=Path, help="a Markdown file appended to the card as it is")
    args = p.parse_args(argv)
    if args.notes is not None and not args.notes.is_file():
        p.error(f"--notes {args.notes}: no such file")
    wm = JEPAWorldModel.from_checkpoint(args.checkpoint)
    meta = json.loads((args.checkpoint / "config.json").read_text())["metadata"]
    n_params = sum(x.numel() for x in wm.parameters())
    lines = [
        f"# {args.checkpoint.name}", "",
        f"{'Patch-token' if type(wm).__name__ == 'PatchWorldModel' else 'JEPA'} world model "
        f"(`{type(wm).__name__}`, `{wm.config.encoder}` encoder, {wm.config.image_size} px, predictor depth "
        f"{wm.config.depth}, {wm.config.heads}×{wm.config.head_dim} heads, MLP {wm.config.mlp_dim}); "
        f"{n_params:,} parameters; checkpoint hash `{wm.checkpoint_hash}`.", "",
        *([f"**Status:** {args.status}", ""] if args.status else []),
        "## Training", "",
        f"- data: `{meta.get('data')}`" + "".join(f" + `{d}`" for d in meta.get("extra_data") or [])
        + f": {meta.get('train_rows'):,} training rows (frames), "
        f"{meta.get('heldout_rows'):,} held-out rows",
        f"- {meta.get('steps')} steps of {meta.get('batch_windows')} windows of 4 frames, "
        f"{meta.get('train_seconds', 0) / 60:.0f} min on "
        + (f"{meta['machine']} (2 cores)" if meta.get("machine") else "this project's 2-core CPU machine")
        + (f", continued from `{meta['init_from']}` ({meta.get('init_steps', '?')} steps before)"
           if meta.get("init_from") else ""),
        f"- final latent prediction MSE (visual + proprio): train {meta.get('final_train_pred_mse'):.3f}, "
        f"held-out {meta.get('final_val_pred_mse'):.3f}",
        f"- command: `python {meta.get('recipe')}`",
        *(["- the collections after the first pooled as the frozen encoder's latents (`--extra-data`)"]
          if meta.get("extra_data") else []),
    ]
    fit = meta.get("dynamics_fit")
    if fit:
        lines += [f"- then its MLP dynamics ({', '.join(fit.get('fresh') or []) or 'refitted'} new) fitted on "
                  f"{fit['transitions']:,} block transitions of `{'`, `'.join(fit['data'])}` as frozen latents, "
                  f"{fit['steps']:,} steps of {fit['batch']}"
                  + (f" ({fit['seconds'] / 60:.0f} min" + (f" on {fit['machine']}" if fit.get("machine") else "") + ")"
                     if fit.get("seconds") is not None else "")
                  + f", from `{fit['source']}` (hash `{fit['source_hash']}`); "
                  f"held-out one-step loss: object {fit['val_object']:.4f}"
                  + (f", proprio {fit['val_proprio']:.4f}" if fit.get("val_proprio") is not None else "")
                  + f"; command: `python {fit['recipe']}`"]
    progress = Path(meta.get("data", "")) / "collect_progress.json"
    if progress.is_file():
        cfg = json.loads(progress.read_text())["config"]
        def value(v):
            return " ".join(shlex.quote(f"{x:g}" if isinstance(x, float) else str(x)) for x in v) \
                if isinstance(v, list) else shlex.quote(str(v))

        flags = " ".join(f"--{k.replace('_', '-')} {value(v)}" for k, v in cfg.items() if v is not None)
        lines.append(f"- data collected with `python recipes/collect.py {flags} --out {meta['data']}`")
    lines.append("")
    if args.curves:
        (args.checkpoint / "curves.png").write_bytes(args.curves.read_bytes())
        lines += ["![learning curves](curves.png)", ""]
    for run in args.eval:
        records = RecordStore(run).load()
        grid = json.loads((run / "grid.json").read_text())
        block = any("block" in (r.get("success_tests") or {}) for r in records)
        lines += [f"## Planning success ({run})", "",
                  "| condition | arm | success (%) | episodes |" + (" block-only (%) |" if block else ""),
                  "|---|---|---|---|" + ("---|" if block else "")]
        counts, blocks = {}, {}
        for r in records:
            counts[(r["condition"], r["arm"])] = counts.get((r["condition"], r["arm"]), 0) + 1
            blocks[(r["condition"], r["arm"])] = blocks.get((r["condition"], r["arm"]), 0) + bool(
                (r.get("success_tests") or {}).get("block"))
        for (cond, arm), (mean, std, seeds) in sorted(condition_stats(records).items()):
            n = counts[(cond, arm)]
            lines.append(f"| `{cond}` | {arm} | {mean:.1f}" + (f" ± {std:.1f}" if seeds > 1 else "") + f" | {n} |"
                         + (f" {100 * blocks[(cond, arm)] / n:.1f} |" if block else ""))
        s = grid["settings"]
        command = (run / "command.txt").read_text().strip() if (run / "command.txt").exists() else "?"
        planning = s.get("planning") or {}
        lines += ["", f"Measured with `{command}`.", "", f"Settings: {s['num_candidates']} candidates, {s['top_k']} elites, {s['optim_steps']} iterations, "
                  f"horizon {s['horizon']}, {s['cycles']} cycles, seeds {s['seeds']}"
                  + (f"; planner options over them `{json.dumps(planning)}`" if planning else "")
                  + (", success under the task's test (for the push tasks AdaJEPA's: pusher and block jointly) with the "
                     "block-only test beside it" if block else "") + ".", ""]
    if args.notes is not None:
        lines += [args.notes.read_text().rstrip(), ""]
    (args.checkpoint / "README.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
