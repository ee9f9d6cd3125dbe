import json
import runpy
import sys
from pathlib import Path

import pytest
import torch

from sandwich_rl import JEPAWorldModel, make_arm
from sandwich_rl.data import load_buffer
from sandwich_rl.evaluation import RecordStore
from sandwich_rl.offline import load_arm_parameters, read_provenance

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
CONDITION = "medium_maze/damping50x"


def run(monkeypatch, script: str, *argv) -> None:
    monkeypatch.setattr(sys, "argv", [script, *map(str, argv)])
    runpy.run_path(str(RECIPES / script), run_name="__main__")


@pytest.fixture(scope="module")
def shifted_buffer(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "medium_maze__damping50x"
    with pytest.MonkeyPatch.context() as mp:
        run(mp, "collect.py", "--condition", CONDITION, "--episodes", 6, "--blocks-per-episode", 4,
            "--image-size", 16, "--out", out)
    return out


def test_collect_under_a_condition_applies_its_dynamics(tmp_path, monkeypatch, shifted_buffer):
    run(monkeypatch, "collect.py", "--task", "medium_maze", "--episodes", 6, "--blocks-per-episode", 4,
        "--image-size", 16, "--out", tmp_path / "nominal")
    nominal, shifted = (load_buffer(p) for p in (tmp_path / "nominal", shifted_buffer))
    nominal, shifted = nominal[: len(nominal)], shifted[: len(shifted)]
    # Same starts and actions (same seed), but damping x50 slows the agent down.
    first = nominal["step"] == 0
    assert torch.equal(nominal["state"][first], shifted["state"][first])
    assert torch.equal(nominal["action"], shifted["action"])
    speed = lambda rows: rows["state"][~first][:, 2:].norm(dim=-1).mean()  # noqa: E731
    assert speed(shifted) < 0.5 * speed(nominal)
    progress = json.loads((shifted_buffer / "collect_progress.json").read_text())["config"]
    assert progress["condition"] == CONDITION and progress["task"] == "medium_maze"
    assert "condition" not in json.loads((tmp_path / "nominal" / "collect_progress.json").read_text())["config"]


def test_collect_applies_appearance_filters_to_frames(tmp_path, monkeypatch):
    for name, condition in (("nominal", "medium_maze/none"), ("blur", "medium_maze/blur2")):
        run(monkeypatch, "collect.py", "--condition", condition, "--episodes", 2, "--blocks-per-episode", 2,
            "--image-size", 16, "--out", tmp_path / name)
    nominal, blurred = (load_buffer(tmp_path / n) for n in ("nominal", "blur"))
    nominal, blurred = nominal[: len(nominal)], blurred[: len(blurred)]
    from envs.shifts import GaussianBlur

    expected = GaussianBlur(2.0, 13, in_keys=["pixels"])(nominal.select("pixels").clone())["pixels"]
    assert torch.equal(blurred["pixels"], expected) and not torch.equal(blurred["pixels"], nominal["pixels"])
    assert torch.equal(blurred["state"], nominal["state"])


def test_offline_adapt_writes_parameters_provenance_and_curve(tmp_path, monkeypatch, checkpoints, shifted_buffer):
    ckpt = checkpoints / "medium_maze"
    run(monkeypatch, "offline_adapt.py", "--checkpoint", ckpt, "--buffer", shifted_buffer, "--arm", "sandwich",
        "--epochs", 2, "--batch-size", 8, "--max-transitions", 16, "--out", tmp_path / "fit")
    prov = read_provenance(tmp_path / "fit")
    wm = JEPAWorldModel.from_checkpoint(ckpt)
    assert prov["arm"] == "sandwich" and prov["checkpoint_hash"] == wm.checkpoint_hash
    assert prov["buffer"] == str(shifted_buffer) and prov["transitions"] <= 16 and prov["transitions"] % 4 == 0
    assert prov["epochs"] <= 2 and len(prov["val_errors"]) == prov["epochs"] + 1
    assert prov["final_val_error"] == min(prov["val_errors"]) and "code_version" in prov
    assert (tmp_path / "fit" / "learning_curve.png").stat().st_size > 0
    load_arm_parameters(make_arm("sandwich", wm), tmp_path / "fit")
    other = JEPAWorldModel("tiny")
    other.save(tmp_path / "other")
    with pytest.raises(ValueError, match="checkpoint hash"):
        load_arm_parameters(make_arm("sandwich", other), tmp_path / "fit")


def test_evaluate_pins_init_params_and_online_in_the_grid(tmp_path, monkeypatch, checkpoints, shifted_buffer):
    run(monkeypatch, "offline_adapt.py", "--checkpoint", checkpoints / "medium_maze", "--buffer", shifted_buffer,
        "--epochs", 1, "--batch-size", 8, "--out", tmp_path / "fit")
    base = ["--conditions", CONDITION, "--arms", "frozen", "sandwich", "--preset", "smoke", "--episodes", 1,
            "--checkpoints", checkpoints, "--out", tmp_path / "eval"]
    run(monkeypatch, "evaluate.py", *base)
    grid = json.loads((tmp_path / "eval" / "grid.json").read_text())
    assert set(grid["settings"]).isdisjoint({"init_params", "online"})  # as before these options
    for extra in (["--init-params", tmp_path / "fit"], ["--no-online"]):
        with pytest.raises(SystemExit, match="another grid"):
            run(monkeypatch, "evaluate.py", *base, *extra)
    run(monkeypatch, "evaluate.py", *base[:-1], tmp_path / "fixed", "--init-params", tmp_path / "fit", "--no-online")
    settings = json.loads((tmp_path / "fixed" / "grid.json").read_text())["settings"]
    assert settings["init_params"] == str(tmp_path / "fit") and settings["online"] is False
    assert len(RecordStore(tmp_path / "fixed").load()) == 2
    with pytest.raises(SystemExit, match="cannot initialise the arms \\['predlast'\\]"):
        run(monkeypatch, "evaluate.py", *base[:-1], tmp_path / "bad", "--arms", "sandwich", "predlast",
            "--init-params", tmp_path / "fit")


def test_offline_study_runs_on_tiny_inputs_and_resumes(tmp_path, monkeypatch, checkpoints):
    args = ["--conditions", CONDITION, "--checkpoints", checkpoints, "--data", tmp_path / "data",
            "--collect-episodes", 5, "--blocks-per-episode", 4, "--arms", "sandwich", "predlast",
            "--sizes", 4, 12, "--epochs", 1, "--batch-size", 8, "--preset", "smoke", "--episodes", 1,
            "--out", tmp_path / "study"]
    run(monkeypatch, "offline_study.py", *args)
    out = tmp_path / "study"
    fits = sorted(out.glob("fits/*/*/n*/arm.json"))
    assert len(fits) == 2 * 2
    transitions = {p.parent.name: json.loads(p.read_text())["transitions"] for p in fits if "sandwich" in str(p)}
    assert transitions == {"n4": 4, "n12": 12}
    for variant in ("frozen", "online", "offline", "offline_online"):
        assert len(RecordStore(out / "eval" / "medium_maze__damping50x" / variant).load()) == 1
    report = (out / "study.md").read_text()
    assert "| sandwich |" in report and "offline_online" in report and (out / "study.png").stat().st_size > 0
    assert "Relative error" in report

    stamps = {p: p.stat().st_mtime_ns for p in out.rglob("*.json") if p.name != "study.json"}
    run(monkeypatch, "offline_study.py", *args)  # resumed: nothing fitted or played again
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # A study started before an option existed resumes with the option at its default.
    spec = json.loads((out / "study.json").read_text())
    del spec["collect_args"]
    (out / "study.json").write_text(json.dumps(spec))
    run(monkeypatch, "offline_study.py", *args)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # A clone keeps a fit's arm.json and score.json, not its parameters: nothing is refitted
    # while its records are whole; an evaluation that needs them fits them again.
    for params in out.glob("fits/*/*/n*/arm.safetensors"):
        params.unlink()
    run(monkeypatch, "offline_study.py", *args)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    for cell in (out / "eval" / "medium_maze__damping50x" / "offline").rglob("seed*.jsonl"):
        cell.unlink()
    run(monkeypatch, "offline_study.py", *args)
    eval_fit = out / "fits" / "medium_maze__damping50x" / "sandwich" / "n12"
    assert [p.parent for p in out.glob("fits/*/*/n*/arm.safetensors")] == [eval_fit]
    assert len(RecordStore(out / "eval" / "medium_maze__damping50x" / "offline").load()) == 1
    with pytest.raises(SystemExit, match="other arguments"):
        run(monkeypatch, "offline_study.py", *args[:-1], out, "--epochs", 2)
