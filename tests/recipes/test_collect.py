import runpy
import sys
from pathlib import Path

import pytest
import torch
from torchrl.data.replay_buffers import SliceSampler

from envs.maze import PointMazeEnv
from sandwich_rl.data import load_buffer

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "collect.py"


def _collect(out: Path, monkeypatch) -> None:
    argv = ["collect.py", "--task", "medium_maze", "--episodes", "3", "--blocks-per-episode", "3",
            "--seed", "0", "--image-size", "16", "--heldout-fraction", "0.34",
            "--checkpoint-every", "1", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(SCRIPT), run_name="__main__")


def _killed_after(monkeypatch, env_cls, steps: int, run) -> None:
    """Runs ``run()`` with ``env_cls.step_low_level`` raising KeyboardInterrupt after ``steps`` steps."""
    original, calls = env_cls.step_low_level, {"n": 0}

    def crashing(self, action):
        calls["n"] += 1
        if calls["n"] > steps:
            raise KeyboardInterrupt
        original(self, action)

    with monkeypatch.context() as patch:
        patch.setattr(env_cls, "step_low_level", crashing)
        with pytest.raises(KeyboardInterrupt):
            run()


def _rows(path: Path):
    rb = load_buffer(path)
    return rb[: len(rb)]


def test_resumed_collection_equals_uninterrupted(tmp_path, monkeypatch):
    _collect(tmp_path / "full", monkeypatch)

    # Crash in the middle of the third trajectory (two are checkpointed, the third half written).
    _killed_after(monkeypatch, PointMazeEnv, 2 * 3 * 5 + 7, lambda: _collect(tmp_path / "resumed", monkeypatch))
    _collect(tmp_path / "resumed", monkeypatch)

    for split in ("", "heldout"):
        full, resumed = _rows(tmp_path / "full" / split), _rows(tmp_path / "resumed" / split)
        assert full.batch_size == resumed.batch_size
        assert (full == resumed).all()
    train, heldout = _rows(tmp_path / "full"), _rows(tmp_path / "full" / "heldout")
    assert len(train) == 2 * 4 and len(heldout) == 4
    assert set(train["episode"].tolist()).isdisjoint(heldout["episode"].tolist())
    assert train["pixels"].shape == (8, 16, 16, 3) and train["pixels"].dtype == torch.uint8
    assert train["action"].shape == (8, 5, 2)
    assert train["action_valid"].tolist() == [True, True, True, False] * 2
    assert torch.all(train["action"][~train["action_valid"]] == 0)


def test_slice_windows_never_cross_episodes(tmp_path, monkeypatch):
    _collect(tmp_path, monkeypatch)
    rb = load_buffer(tmp_path, SliceSampler(slice_len=4, traj_key="episode"), batch_size=8)
    for _ in range(5):
        windows = rb.sample().reshape(-1, 4)  # (windows, K + 1)
        assert torch.all(windows["episode"] == windows["episode"][:, :1])
        assert torch.all(windows["step"] == torch.arange(4))


def test_action_noise_is_pinned_for_push_tasks_and_refused_elsewhere(tmp_path, monkeypatch):
    import json

    def collect(task, out, *extra):
        monkeypatch.setattr(sys, "argv", ["collect.py", "--task", task, "--episodes", "2", "--blocks-per-episode", "2",
                                          "--image-size", "16", "--out", str(out), *extra])
        runpy.run_path(str(SCRIPT), run_name="__main__")

    collect("pusht", tmp_path / "noisy", "--action-noise", "0.5", "1.0")
    progress = json.loads((tmp_path / "noisy" / "collect_progress.json").read_text())
    assert progress["config"]["action_noise"] == [0.5, 1.0] and progress["completed"] == 2
    with pytest.raises(SystemExit, match=r"another configuration \(action_noise \[0.5, 1.0\] \(now \[0.0, 1.0\]\)\)"):
        collect("pusht", tmp_path / "noisy", "--action-noise", "0.0", "1.0")
    with pytest.raises(SystemExit):
        collect("medium_maze", tmp_path / "maze", "--action-noise", "0.5", "1.0")
    with pytest.raises(SystemExit):
        collect("pusht", tmp_path / "bad", "--action-noise", "1.0", "0.5")


def test_planner_collection_resumes_to_the_uninterrupted_buffer(tmp_path, monkeypatch):
    import json

    from envs.push import PushEnv
    from sandwich_rl import JEPAWorldModel, WorldModelConfig

    def collect(task, out, *extra):
        monkeypatch.setattr(sys, "argv", ["collect.py", "--task", task, "--image-size", "16", "--out", str(out),
                                          "--checkpoint-every", "1", *extra])
        runpy.run_path(str(SCRIPT), run_name="__main__")

    collect("pusht", tmp_path / "goals", "--episodes", "3", "--blocks-per-episode", "8")
    JEPAWorldModel(WorldModelConfig.preset("tiny")).eval().save(tmp_path / "ckpt")
    planner = ["--episodes", "3", "--blocks-per-episode", "2", "--planner", str(tmp_path / "ckpt"),
               "--planner-goals", str(tmp_path / "goals")]
    collect("pusht", tmp_path / "full", *planner)

    # dies inside the third trajectory (two are checkpointed)
    _killed_after(monkeypatch, PushEnv, 2 * 2 * 5 + 3, lambda: collect("pusht", tmp_path / "resumed", *planner))
    assert json.loads((tmp_path / "resumed" / "collect_progress.json").read_text())["completed"] == 2
    collect("pusht", tmp_path / "resumed", *planner)
    full, resumed = _rows(tmp_path / "full"), _rows(tmp_path / "resumed")
    assert full.batch_size == resumed.batch_size == torch.Size([3 * 3])
    assert (full == resumed).all()
    assert full["action_valid"].tolist() == [True, True, False] * 3
    assert full["action"].abs().max() <= 1.0 and full["pixels"].shape == (9, 16, 16, 3)
    with pytest.raises(SystemExit):  # --planner needs its goal buffer
        collect("pusht", tmp_path / "other", "--episodes", "1", "--planner", str(tmp_path / "ckpt"))


def _run(monkeypatch, *args) -> None:
    monkeypatch.setattr(sys, "argv", ["collect.py", *map(str, args)])
    runpy.run_path(str(SCRIPT), run_name="__main__")


def test_a_collection_of_another_configuration_is_refused_naming_the_difference(tmp_path, monkeypatch):
    out = tmp_path / "pusht"
    base = ["--task", "pusht", "--episodes", "2", "--blocks-per-episode", "2", "--image-size", "16", "--out", out]
    _run(monkeypatch, *base)
    with pytest.raises(SystemExit, match=r"another configuration \(seed 0 \(now 1\), push_speed not given "
                                         r"\(now \[3.0, 40.0\]\)\): give the same arguments to resume it"):
        _run(monkeypatch, *base, "--seed", "1", "--push-speed", "3", "40")
    before = _rows(out)
    _run(monkeypatch, *base)  # the same configuration resumes (here: finds it complete) and changes nothing
    assert (_rows(out) == before).all()


@pytest.mark.parametrize("option", ["--feint", "--wander"])
def test_feint_and_wander_are_the_cubes_and_probabilities(tmp_path, monkeypatch, capsys, option):
    base = ["--episodes", "1", "--blocks-per-episode", "1", "--image-size", "16"]
    with pytest.raises(SystemExit):
        _run(monkeypatch, "--task", "pusht", *base, option, "0.5", "--out", tmp_path / "pusht")
    assert f"{option} applies to the cube task, not pusht" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _run(monkeypatch, "--task", "cube", *base, option, "-0.1", "--out", tmp_path / "cube")
    assert f"{option} is a probability in [0, 1], got -0.1" in capsys.readouterr().err
    assert not (tmp_path / "pusht" / "collect_progress.json").exists()


def test_the_disk_a_collection_needs_is_its_rows_bytes_and_too_little_is_refused_before_any_work(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    out = tmp_path / "pusht"
    _run(monkeypatch, "--task", "pusht", "--episodes", "2", "--blocks-per-episode", "3", "--image-size", "16",
         "--out", out)
    stored = sum(f.stat().st_size for f in (out / "storage").rglob("*.memmap"))
    from envs.push import PushEnv

    row_bytes = runpy.run_path(str(SCRIPT))["row_bytes"]  # a recipe is run, never imported

    assert stored == 2 * 4 * row_bytes(PushEnv(), 16)  # the memory-mapped files hold exactly the rows' bytes
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: Usage(2**40, 2**40 - 2**30, 2**30))  # 1 GiB free
    played = []
    monkeypatch.setattr(PushEnv, "step_low_level", lambda self, a: played.append(a))
    # 5,000 trajectories of 21 rows of 12,397 bytes, and the margin: 1,303 MiB
    with pytest.raises(SystemExit, match=r"5000 more trajectories need about 1,303 MiB on disk and its file system has "
                                         r"1,024 MiB free: free some space"):
        _run(monkeypatch, "--task", "pusht", "--episodes", "5000", "--blocks-per-episode", "20", "--image-size", "64",
             "--out", tmp_path / "big")
    assert played == []
