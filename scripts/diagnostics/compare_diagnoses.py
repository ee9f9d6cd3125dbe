"""Cube diagnoses of several models on the same windows, paired window by window.

    python -m scripts.diagnostics.compare_diagnoses \\
        control=results/reference/search/diagnose_cube_ft_control_pickups.json.gz \\
        wander=results/reference/search/diagnose_cube_ft_wander_pickups.json.gz

Each argument is ``NAME=FILE[,FILE...]``: one model's ``diagnose_planning --task cube --json``
files (plain or ``.gz``). A window (its trajectory and start step) drawn in more than one of a
model's files counts once, from the first file that holds it. For every two models, on the
windows both were screened on: the mean difference of the effector's closest approach to the cube
(mm, first minus second) with its standard error, on how many windows the first came closer and
further, both medians, and how many of CEM's plans succeeded in the simulator for each. Windows
from the same buffer drawn with the same ``--seed`` are the same windows for every model, so the
difference is paired.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from scripts.diagnostics.diagnose_planning import read_diagnosis


def windows(files: list[Path]) -> dict[tuple[int, int], dict]:
    """The pairs of ``files`` by window ``(trajectory, start step)``, the first file's where two hold one."""
    out: dict[tuple[int, int], dict] = {}
    for f in files:
        for row in read_diagnosis(f)["pairs"]:
            if "window" not in row or "closest_m" not in row:
                raise SystemExit(f"{f}: a pair without its window or closest approach "
                                 "(a cube diagnosis written by diagnose_planning --task cube --json)")
            out.setdefault(tuple(row["window"]), row)
    return out


def paired(a: dict, b: dict) -> dict:
    """The closest-approach difference (mm, ``a`` − ``b``) and the successes on the windows both hold.

        >>> a = {(0, 2): {"closest_m": 0.05, "success": False}, (1, 2): {"closest_m": 0.02, "success": True}}
        >>> b = {(0, 2): {"closest_m": 0.09, "success": False}, (1, 2): {"closest_m": 0.04, "success": False}}
        >>> r = paired(a, b); (r["windows"], round(r["mean_mm"], 1), r["closer"], r["further"], r["success"])
        (2, -30.0, 2, 0, (1, 0))
    """
    keys = sorted(set(a) & set(b))
    d = np.array([1e3 * (a[k]["closest_m"] - b[k]["closest_m"]) for k in keys])
    se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else float("nan")
    return {"windows": len(keys), "mean_mm": float(d.mean()) if len(d) else float("nan"), "se_mm": se,
            "closer": int((d < 0).sum()), "further": int((d > 0).sum()),
            "medians_mm": tuple(float(1e3 * np.median([m[k]["closest_m"] for k in keys])) if keys else float("nan")
                                for m in (a, b)),
            "success": tuple(sum(bool(m[k]["success"]) for k in keys) for m in (a, b))}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("models", nargs="+", metavar="NAME=FILE[,FILE...]")
    args = p.parse_args(argv)
    models = {}
    for spec in args.models:
        name, sep, files = spec.partition("=")
        if not sep or not name or not files:
            p.error(f"{spec!r}: give NAME=FILE[,FILE...]")
        if name in models:
            p.error(f"{name!r} named twice")
        models[name] = windows([Path(f) for f in files.split(",")])
    if len(models) < 2:
        p.error("name at least two models to pair")
    for name, rows in models.items():
        closest = [1e3 * r["closest_m"] for r in rows.values()]
        print(f"{name}: {len(rows)} windows, CEM's plan succeeds in {sum(bool(r['success']) for r in rows.values())}, "
              f"closest approach median {np.median(closest):.0f} mm ({sum(c < 10 for c in closest)} within 1 cm)")
    out = {}
    names = list(models)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            r = out[(a, b)] = paired(models[a], models[b])
            if not r["windows"]:
                print(f"{a} − {b}: no window in common")
                continue
            print(f"{a} − {b}: {r['windows']} windows, closest approach {r['mean_mm']:+.1f} ± {r['se_mm']:.1f} mm "
                  f"(closer in {r['closer']}, further in {r['further']}; medians {r['medians_mm'][0]:.0f} / "
                  f"{r['medians_mm'][1]:.0f} mm), CEM's plan succeeds {r['success'][0]} / {r['success'][1]}")
    return out


if __name__ == "__main__":
    main()
