"""SIGKILL at random moments, then resume: the result equals an uninterrupted run.

Slow (a few minutes): ``python -m pytest -m slow tests/recipes/test_kills.py``. Each recipe runs
as a subprocess, is killed with SIGKILL (no cleanup of any kind) at several random times, and is
started again with the same command until it finishes.
"""
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sandwich_rl import JEPAWorldModel
from sandwich_rl.evaluation import RecordStore

ROOT = Path(__file__).resolve().parents[2]
VOLATILE = ("wall_time", "code_version")
pytestmark = pytest.mark.slow


ENV = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT)}


def _run(argv, timeout=600):
    """Runs ``argv`` to the end; returns the completed process with its wall time as ``.seconds``."""
    t0 = time.perf_counter()
    result = subprocess.run([sys.executable, *argv], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    result.seconds = time.perf_counter() - t0
    return result


def _killed_until_done(argv, progress, targets: list[int], rng: random.Random) -> int:
    """Starts ``argv`` and SIGKILLs it once ``progress()`` reaches each of ``targets`` (plus a random
    few tens of milliseconds, so the kill falls anywhere in the work that follows), then lets it
    finish. Returns how many kills landed on a live run."""
    landed = 0
    for target in sorted(targets):
        proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        while proc.poll() is None and progress() < target:
            time.sleep(0.02)
        time.sleep(rng.uniform(0.0, 0.08))
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the run and any worker it started
            landed += 1
        proc.wait()
    result = _run(argv)
    assert result.returncode == 0, result.stderr[-2000:]
    return landed


def _stable(records):
    return sorted(({k: v for k, v in r.items() if k not in VOLATILE} for r in records),
                  key=lambda r: (r["condition"], r["arm"], r["seed"], r["episode"]))


@pytest.mark.parametrize("backend", ["inprocess", "process"])
def test_an_evaluation_killed_at_random_moments_resumes_to_the_same_records(tmp_path, checkpoints, backend):
    grid = ["recipes/evaluate.py", "--conditions", "medium_maze/none", "pusht/kv2x", "--arms", "frozen", "sandwich",
            "--preset", "smoke", "--episodes", "6", "--no-early-stop", "--checkpoints", str(checkpoints),
            "--backend", backend, "--workers", "2", "--logger", "none"]
    reference = _run(grid + ["--out", str(tmp_path / "whole")])
    assert reference.returncode == 0, reference.stderr[-2000:]
    expected = _stable(RecordStore(tmp_path / "whole").load())
    rng = random.Random(0)
    out = tmp_path / "killed"
    done = lambda: len(RecordStore(out).load())  # noqa: E731
    landed = _killed_until_done(grid + ["--out", str(out)], done, rng.sample(range(1, len(expected)), 4), rng)
    assert landed >= 1, "no kill landed before the grid finished"
    assert _stable(RecordStore(out).load()) == expected  # none lost, none twice, none half-written


def test_a_pretraining_run_killed_at_random_moments_resumes_bitwise(tmp_path):
    data = tmp_path / "data"
    collected = _run(["recipes/collect.py", "--task", "pusht", "--episodes", "6", "--blocks-per-episode", "6",
                      "--image-size", "16", "--heldout-fraction", "0.34", "--out", str(data)])
    assert collected.returncode == 0, collected.stderr[-2000:]
    tiny = json.dumps({"image_size": 16, "encoder_channels": [8, 8], "head_hidden": 32, "depth": 1,
                       "heads": 2, "head_dim": 8, "mlp_dim": 32})

    def command(name):
        return ["recipes/pretrain.py", "--data", str(data), "--preset", "cpu-push", "--config-override", tiny,
                "--steps", "400", "--batch-size", "4", "--val-windows", "4", "--val-every", "50", "--ckpt-every", "20",
                "--warmup", "2", "--threads", "1", "--logger", "none", "--run-dir", str(tmp_path / name),
                "--out", str(tmp_path / f"{name}_ckpt")]

    whole = _run(command("whole"))
    assert whole.returncode == 0, whole.stderr[-2000:]
    rng = random.Random(1)
    log = tmp_path / "killed" / "log.jsonl"
    logged = lambda: len(log.read_text().splitlines()) if log.exists() else 0  # noqa: E731  (one line per 10 steps)
    landed = _killed_until_done(command("killed"), logged, rng.sample(range(1, 40), 4), rng)
    assert landed >= 1, "no kill landed before training finished"
    a = JEPAWorldModel.from_checkpoint(tmp_path / "whole_ckpt").state_dict()
    b = JEPAWorldModel.from_checkpoint(tmp_path / "killed_ckpt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(line)["step"] for line in (tmp_path / "killed" / "log.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps))  # no step logged twice
