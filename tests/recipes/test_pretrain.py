import json
import math
import logging
import runpy
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from sandwich_rl import JEPAWorldModel, LatentCEMPlanner

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def run(monkeypatch, script, *argv):
    monkeypatch.setattr(sys, "argv", [script, *map(str, argv)])
    runpy.run_path(str(RECIPES / script), run_name="__main__")


TINY = json.dumps({"image_size": 16, "encoder_channels": [8, 8], "head_hidden": 32, "depth": 1,
                   "heads": 2, "head_dim": 8, "mlp_dim": 32})


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "pusht"
    mp = pytest.MonkeyPatch()
    run(mp, "collect.py", "--task", "pusht", "--episodes", "6", "--blocks-per-episode", "6",
        "--image-size", "16", "--heldout-fraction", "0.34", "--out", out)
    mp.undo()
    return out


def pretrain(monkeypatch, data, run_dir, out, steps, *extra):
    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY,
        "--steps", steps, "--batch-size", "4", "--val-windows", "4", "--val-every", "2", "--ckpt-every", "2",
        "--warmup", "2", "--threads", "1", "--run-dir", run_dir, "--out", out, *extra)


def killed_after_first_checkpoint(monkeypatch, train):
    """Runs ``train`` until its first atomic checkpoint lands, then kills it (KeyboardInterrupt)."""
    real_replace = Path.replace

    def replace_then_die(self, target):
        real_replace(self, target)
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "replace", replace_then_die)
    with pytest.raises(KeyboardInterrupt):
        train()
    monkeypatch.setattr(Path, "replace", real_replace)


def test_collect_train_save_load_plan(monkeypatch, tmp_path, data):
    pretrain(monkeypatch, data, tmp_path / "run", tmp_path / "ckpt", 4)
    wm = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())["metadata"]
    assert meta["steps"] == 4 and meta["train_rows"] == 4 * 7 and meta["final_val_pred_mse"] > 0
    assert (tmp_path / "ckpt" / "goal_trajectories.npz").is_file()
    assert (tmp_path / "run" / "curves.png").is_file()
    from sandwich_rl.loggers import read_csv  # the curves' source: the CSV log, the same numbers as log.jsonl

    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    for name, key in (("train/pred", "pred"), ("val/pred", "val_pred")):
        logged = read_csv(tmp_path / "run", name)
        assert [s for s, _ in logged] == [r["step"] for r in rows if key in r]
        assert [v for _, v in logged] == pytest.approx([r[key] for r in rows if key in r])
    assert not torch.equal(wm.proprio_encoder.std, torch.ones(4)), "proprio statistics were not fitted"
    frame = torch.zeros(16, 16, 3, dtype=torch.uint8)
    td = TensorDict({"pixels": frame, "proprio": torch.zeros(4), "goal_pixels": frame,
                     "goal_proprio": torch.zeros(4)}, [])
    action = LatentCEMPlanner(wm, num_candidates=8, top_k=2, optim_steps=1)(td)["action"]
    assert action.shape == (5, 2)


def test_training_lowers_the_loss_and_moves_the_weights(monkeypatch, tmp_path, data):
    """Eight steps against two from the same seed: the logged training loss and held-out
    prediction error end below their first readings, and the weights are not the same."""
    pretrain(monkeypatch, data, tmp_path / "r8", tmp_path / "c8", 8)
    pretrain(monkeypatch, data, tmp_path / "r2", tmp_path / "c2", 2)
    rows = [json.loads(line) for line in (tmp_path / "r8" / "log.jsonl").read_text().splitlines() if "val_pred" in line]
    assert rows[-1]["step"] == 8 and rows[-1]["loss"] < rows[0]["loss"] and rows[-1]["val_pred"] < rows[0]["val_pred"]
    a, b = (JEPAWorldModel.from_checkpoint(tmp_path / c) for c in ("c8", "c2"))
    for part in ("image_encoder", "predictor"):
        assert all(not torch.equal(p, q) for p, q in zip(getattr(a, part).parameters(), getattr(b, part).parameters()))


def test_resumed_training_equals_an_uninterrupted_run(monkeypatch, tmp_path, data):
    pretrain(monkeypatch, data, tmp_path / "a", tmp_path / "a_ckpt", 4)
    # The same command, killed right after its first checkpoint (step 2), then started again.
    killed_after_first_checkpoint(monkeypatch, lambda: pretrain(monkeypatch, data, tmp_path / "b", tmp_path / "b_ckpt", 4))
    assert torch.load(tmp_path / "b" / "last.pt", weights_only=False)["step"] == 2
    assert not (tmp_path / "b_ckpt").exists()
    pretrain(monkeypatch, data, tmp_path / "b", tmp_path / "b_ckpt", 4)
    a = JEPAWorldModel.from_checkpoint(tmp_path / "a_ckpt").state_dict()
    b = JEPAWorldModel.from_checkpoint(tmp_path / "b_ckpt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # The CSV logger's scalars: no step twice after the resume, the same losses as the uninterrupted run.
    from sandwich_rl.loggers import read_csv

    assert [step for step, _ in read_csv(tmp_path / "b", "train/pred")] == [2, 4]
    for name in ("train/loss", "train/pred", "val/pred", "lr"):
        assert read_csv(tmp_path / "b", name) == read_csv(tmp_path / "a", name), name
    assert len(read_csv(tmp_path / "b", "time/step_s")) == 2


def test_a_snapshot_of_the_last_checkpoint_equals_the_final_model(monkeypatch, tmp_path, data):
    from scripts.tools.export_snapshot import export

    pretrain(monkeypatch, data, tmp_path / "run", tmp_path / "ckpt", 4)
    export(tmp_path / "run", tmp_path / "snap" / "pusht")  # last.pt is step 4, the final step
    final = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt").state_dict()
    snap = JEPAWorldModel.from_checkpoint(tmp_path / "snap" / "pusht")
    assert all(torch.equal(final[k], v) for k, v in snap.state_dict().items())
    assert json.loads((tmp_path / "snap" / "pusht" / "config.json").read_text())["metadata"]["steps"] == 4
    assert (tmp_path / "snap" / "pusht" / "goal_trajectories.npz").is_file()
    with pytest.raises(SystemExit, match="not a pretraining run"):
        export(tmp_path / "ckpt", tmp_path / "nothing")


def test_vcreg_groups_train_and_a_missing_key_is_refused(monkeypatch, tmp_path, data):
    base = ["--data", data, "--preset", "cpu-push", "--config-override", TINY, "--steps", 2, "--batch-size", "4",
            "--val-windows", "4", "--val-every", "2", "--ckpt-every", "2", "--warmup", "2", "--threads", "1"]
    run(monkeypatch, "pretrain.py", *base, "--vcreg-groups", "layout", "--run-dir", tmp_path / "a", "--out", tmp_path / "c")
    assert JEPAWorldModel.from_checkpoint(tmp_path / "c") is not None
    with pytest.raises(SystemExit, match="no such key"):
        run(monkeypatch, "pretrain.py", *base, "--vcreg-groups", "room", "--run-dir", tmp_path / "b", "--out", tmp_path / "d")


def test_a_logger_whose_package_is_missing_is_named(monkeypatch, tmp_path, data):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(SystemExit, match="pip install wandb"):
        run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY,
            "--steps", 2, "--logger", "wandb", "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")


def test_other_arguments_into_the_same_run_dir_are_refused(monkeypatch, tmp_path, data):
    pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2)
    with pytest.raises(SystemExit, match="other arguments"):
        pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 3)


def test_reconstruction_term_is_logged_and_resumes_exactly(monkeypatch, tmp_path, data):
    extra = ("--reconstruction-weight", "10")

    def train(name):
        run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY,
            "--steps", 4, "--batch-size", "4", "--val-windows", "4", "--val-every", "2", "--ckpt-every", "2",
            "--warmup", "2", "--threads", "1", "--run-dir", tmp_path / name, "--out", tmp_path / f"{name}_ckpt",
            *extra)

    train("a")
    rows = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert all(r["recon"] > 0 for r in rows)
    assert "decoder" in torch.load(tmp_path / "a" / "last.pt", weights_only=False)
    killed_after_first_checkpoint(monkeypatch, lambda: train("b"))
    train("b")
    a = JEPAWorldModel.from_checkpoint(tmp_path / "a_ckpt").state_dict()
    b = JEPAWorldModel.from_checkpoint(tmp_path / "b_ckpt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the decoder is training-only: the checkpoint has the world model's weights alone
    assert not any(k.startswith("decoder") for k in a)


def test_bf16_autocast_trains_is_recorded_and_is_not_resumed_in_fp32(monkeypatch, tmp_path, data, cpu_reports):
    cpu_reports("AVX512", amx=True)  # bf16 without the warning of a CPU that emulates it (tested below)
    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY,
        "--steps", 2, "--batch-size", "4", "--val-windows", "4", "--val-every", "2", "--warmup", "2",
        "--threads", "1", "--autocast", "bfloat16", "--run-dir", tmp_path / "r", "--out", tmp_path / "bf16")
    pretrain(monkeypatch, data, tmp_path / "fp32", tmp_path / "fp32_ckpt", 2, "--autocast", "none")
    card = lambda name: json.loads((tmp_path / name / "config.json").read_text())["metadata"]  # noqa: E731
    assert card("bf16")["autocast"] == "bfloat16" and "autocast" not in card("fp32_ckpt")
    bf16, fp32 = (JEPAWorldModel.from_checkpoint(tmp_path / name) for name in ("bf16", "fp32_ckpt"))
    a, b = bf16.state_dict(), fp32.state_dict()
    assert all(a[k].dtype == b[k].dtype for k in a)  # weights stay fp32
    assert not all(torch.equal(a[k], b[k]) for k in a)  # the products were bf16
    with pytest.raises(SystemExit, match="other arguments .*--autocast bfloat16 \\(now none\\)"):
        pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2, "--autocast", "none")


def test_a_run_recorded_before_an_option_existed_resumes_with_its_default(monkeypatch, tmp_path, data, cpu_reports):
    pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2)
    args_file = tmp_path / "r" / "args.json"
    old = json.loads(args_file.read_text())
    del old["reconstruction_weight"]
    args_file.write_text(json.dumps(old))
    pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2)  # no refusal
    del old["autocast"]  # a run from before bf16 training: it trained in fp32
    args_file.write_text(json.dumps(old))
    pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2, "--autocast", "none")  # no refusal
    args_file.write_text(json.dumps(old))
    pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2)  # the default resumes it in its own fp32
    cpu_reports("AVX512", amx=True)  # bf16 without the warning of a CPU that emulates it
    with pytest.raises(SystemExit, match="--autocast none \\(now bfloat16\\)"):
        pretrain(monkeypatch, data, tmp_path / "r", tmp_path / "c", 2, "--autocast", "bfloat16")


def test_the_default_autocast_follows_the_cpu_and_a_run_resumes_in_its_own(monkeypatch, tmp_path, data,
                                                                           cpu_reports, caplog):
    recorded = lambda run: json.loads((tmp_path / run / "args.json").read_text())["autocast"]  # noqa: E731
    caplog.set_level(logging.INFO)
    cpu_reports("AVX512", amx=True)
    pretrain(monkeypatch, data, tmp_path / "amx", tmp_path / "c_amx", 2)
    assert recorded("amx") == "bfloat16" and "training in bfloat16: this CPU has native bf16 (AMX" in caplog.text
    cpu_reports("AVX2")
    pretrain(monkeypatch, data, tmp_path / "avx2", tmp_path / "c_avx2", 2)
    assert recorded("avx2") == "none" and "training in float32: this CPU has no native bf16 (AVX2" in caplog.text
    # the AMX machine's run, trained further on the AVX2 one: in its own bf16, slowly, and the warning says why
    with pytest.warns(UserWarning, match=r"training in bfloat16 although this CPU has no native bf16 \(AVX2.*"
                                         r"several times slower.*--autocast none starts a new run in another --run-dir"):
        pretrain(monkeypatch, data, tmp_path / "amx", tmp_path / "c_amx", 2)
    assert recorded("amx") == "bfloat16"


@pytest.mark.parametrize("option, value", [("--steps", 0), ("--steps", -5), ("--batch-size", 0), ("--threads", 0),
                                           ("--val-every", 0), ("--rollout-steps", -1)])
def test_counts_that_cannot_mean_anything_are_refused_naming_the_option(monkeypatch, tmp_path, capsys, option, value):
    with pytest.raises(SystemExit) as e:
        run(monkeypatch, "pretrain.py", "--data", tmp_path, "--run-dir", tmp_path / "r", "--out", tmp_path / "c",
            option, value)
    assert e.value.code == 2 and f"argument {option}: must be at least" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_patch_token_model_pretrains_from_a_cube_buffer(monkeypatch, tmp_path):
    pytest.importorskip("ogbench")
    data = tmp_path / "cube"
    run(monkeypatch, "collect.py", "--task", "cube", "--episodes", "3", "--blocks-per-episode", "4",
        "--image-size", "16", "--heldout-fraction", "0.34", "--out", data)
    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "tiny-cube", "--steps", 2, "--batch-size", "2",
        "--val-windows", "2", "--val-every", "2", "--ckpt-every", "2", "--warmup", "1", "--threads", "1",
        "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")
    wm = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")
    assert type(wm).__name__ == "PatchWorldModel" and wm.config.num_patches == 16
    # the checkpoint gains an object token grounded in the grasp's state and its own dynamics: those parts
    # start fresh, every other weight is the checkpoint's (lr 0)
    token = json.dumps({"object_dims": 7, "object_scale": 5.0, "object_dynamics": "mlp", "object_dynamics_width": 8})
    common = ["--data", data, "--preset", "tiny-cube", "--steps", 2, "--batch-size", "2", "--val-windows", "2",
              "--val-every", "2", "--warmup", "1", "--threads", "1", "--autocast", "none"]
    run(monkeypatch, "pretrain.py", *common, "--config-override", token, "--init-from", tmp_path / "ckpt", "--lr", 0,
        "--object-weight", 1, "--object-target", "envs.cube:grasp_features", "--rollout-steps", 2,
        "--run-dir", tmp_path / "run_obj", "--out", tmp_path / "ckpt_obj")
    grown = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt_obj")
    assert grown.config.frame_tokens == 17
    before, after = wm.state_dict(), grown.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    added = set(after) - set(before)
    assert all(any(part in k for part in ("object_token", "object_pos_embedding", "object_dynamics")) for k in added)
    assert any("object_token" in k for k in added) and any("object_dynamics" in k for k in added)
    logged = json.loads((tmp_path / "run_obj" / "log.jsonl").read_text().splitlines()[-1])
    assert math.isfinite(logged["object"]) and math.isfinite(logged["val_rollout"])
    with pytest.raises(SystemExit, match="mlp_dim"):  # any other field than the ones adding the token is refused
        run(monkeypatch, "pretrain.py", *common, "--config-override", json.dumps({**json.loads(token), "mlp_dim": 64}),
            "--init-from", tmp_path / "ckpt", "--run-dir", tmp_path / "run_bad", "--out", tmp_path / "ckpt_bad")
    # the token's MLP is then fitted on the collection's block transitions alone, as the push models' are:
    # every other weight stays, the MLP's held-out loss falls
    run(monkeypatch, "fit_dynamics.py", "--checkpoint", tmp_path / "ckpt_obj", "--data", data, "--steps", 30,
        "--batch-size", 8, "--lr", "3e-3", "--val-every", 10, "--ckpt-every", 10, "--threads", 1,
        "--run-dir", tmp_path / "run_fit", "--out", tmp_path / "ckpt_fit")
    fitted = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt_fit").state_dict()
    assert all(torch.equal(v, fitted[k]) for k, v in after.items() if "object_dynamics" not in k)
    mlp = [k for k in after if "object_dynamics" in k]
    assert mlp and not all(torch.equal(after[k], fitted[k]) for k in mlp)
    val = [json.loads(line)["val_object"] for line in (tmp_path / "run_fit" / "log.jsonl").read_text().splitlines()
           if "val_object" in line]
    assert len(val) == 3 and val[-1] < val[0]


def test_diagnose_planning_compares_cem_with_the_expert(monkeypatch, tmp_path, capsys):
    from scripts.diagnostics.diagnose_planning import main as diagnose

    data = tmp_path / "pusht"
    run(monkeypatch, "collect.py", "--task", "pusht", "--episodes", "3", "--blocks-per-episode", "8",
        "--image-size", "16", "--heldout-fraction", "0.34", "--out", data)
    pretrain(monkeypatch, data, tmp_path / "run", tmp_path / "ckpt", 2)
    diagnose([str(tmp_path / "ckpt"), "--buffer", str(data / "heldout"), "--pairs", "2",
              "--planning", '{"num_candidates": 8, "top_k": 2, "optim_steps": 1}'])
    out = capsys.readouterr().out
    assert "CEM's plan costs less than the expert's in" in out and "executed open-loop: success" in out


def test_init_from_starts_a_new_run_from_another_runs_weights(monkeypatch, tmp_path, data):
    pretrain(monkeypatch, data, tmp_path / "a", tmp_path / "a_ckpt", 2)
    base = ["--data", data, "--preset", "cpu-push", "--steps", 2, "--batch-size", "4", "--val-windows", "4",
            "--val-every", "2", "--ckpt-every", "2", "--warmup", "2", "--threads", "1"]
    # lr 0: the new run's steps leave the loaded weights as they were
    run(monkeypatch, "pretrain.py", *base, "--config-override", TINY, "--lr", 0, "--init-from",
        tmp_path / "a" / "last.pt", "--run-dir", tmp_path / "b", "--out", tmp_path / "b_ckpt")
    a = JEPAWorldModel.from_checkpoint(tmp_path / "a_ckpt").state_dict()
    b = JEPAWorldModel.from_checkpoint(tmp_path / "b_ckpt").state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    meta = json.loads((tmp_path / "b_ckpt" / "config.json").read_text())["metadata"]
    assert meta["init_steps"] == 2 and meta["init_from"].endswith("last.pt")

    wider = json.dumps({**json.loads(TINY), "mlp_dim": 64})
    with pytest.raises(SystemExit, match="do not fit this configuration"):
        run(monkeypatch, "pretrain.py", *base, "--config-override", wider, "--init-from",
            tmp_path / "a" / "last.pt", "--run-dir", tmp_path / "c", "--out", tmp_path / "c_ckpt")
    with pytest.raises(SystemExit, match="no such file"):
        run(monkeypatch, "pretrain.py", *base, "--config-override", TINY, "--init-from",
            tmp_path / "a" / "missing.pt", "--run-dir", tmp_path / "d", "--out", tmp_path / "d_ckpt")
    with pytest.raises(SystemExit, match="no reconstruction decoder"):
        run(monkeypatch, "pretrain.py", *base, "--config-override", TINY, "--reconstruction-weight", 1,
            "--init-from", tmp_path / "a" / "last.pt", "--run-dir", tmp_path / "e", "--out", tmp_path / "e_ckpt")


def test_goal_data_sets_the_goal_trajectories_saved_beside_the_checkpoint(monkeypatch, tmp_path, data):
    import numpy as np

    base = ["--data", data, "--preset", "cpu-push", "--config-override", TINY, "--steps", 2, "--batch-size", "4",
            "--val-windows", "4", "--val-every", "2", "--ckpt-every", "2", "--warmup", "2", "--threads", "1"]
    run(monkeypatch, "pretrain.py", *base, "--goal-data", data, "--run-dir", tmp_path / "a", "--out", tmp_path / "c")
    saved = np.load(tmp_path / "c" / "goal_trajectories.npz")
    assert saved["states"].shape[0] == 4, "the 4 training trajectories, not the 2 held-out ones"
    assert saved["push_speed"].tolist() == [15.0, 40.0], "collected at the pusher's default speed"
    maze = tmp_path / "maze"
    run(monkeypatch, "collect.py", "--task", "medium_maze", "--episodes", "1", "--blocks-per-episode", "2",
        "--image-size", "16", "--out", maze)
    with pytest.raises(SystemExit, match="another task"):
        run(monkeypatch, "pretrain.py", *base, "--goal-data", maze, "--run-dir", tmp_path / "b", "--out", tmp_path / "d")
    # another checkpoint's goal file, copied as it is (a candidate plays the shipped model's pairs)
    run(monkeypatch, "pretrain.py", *base, "--goal-trajectories", tmp_path / "c" / "goal_trajectories.npz",
        "--run-dir", tmp_path / "e", "--out", tmp_path / "f")
    assert (tmp_path / "f" / "goal_trajectories.npz").read_bytes() == (tmp_path / "c" / "goal_trajectories.npz").read_bytes()
    assert json.loads((tmp_path / "f" / "config.json").read_text())["metadata"]["goal_trajectories"].endswith("c/goal_trajectories.npz")
    (tmp_path / "bad.npz").write_text("not an archive")
    with pytest.raises(SystemExit, match="not a readable .npz"):
        run(monkeypatch, "pretrain.py", *base, "--goal-trajectories", tmp_path / "bad.npz", "--run-dir", tmp_path / "g",
            "--out", tmp_path / "h")
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(SystemExit, match="no \\['goal_offset', 'states'\\]"):
        run(monkeypatch, "pretrain.py", *base, "--goal-trajectories", tmp_path / "other.npz", "--run-dir", tmp_path / "g",
            "--out", tmp_path / "h")
    with pytest.raises(SystemExit, match="not both"):
        run(monkeypatch, "pretrain.py", *base, "--goal-data", data, "--goal-trajectories", tmp_path / "other.npz",
            "--run-dir", tmp_path / "g", "--out", tmp_path / "h")


def test_plot_curves_joins_a_continued_run_after_its_parent(monkeypatch, tmp_path, data):
    from scripts.tools.plot_curves import main, val_curve

    pretrain(monkeypatch, data, tmp_path / "a", tmp_path / "a_ckpt", 4)
    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY, "--steps", 2,
        "--batch-size", "4", "--val-windows", "4", "--val-every", "2", "--ckpt-every", "2", "--warmup", "2",
        "--threads", "1", "--init-from", tmp_path / "a" / "last.pt", "--run-dir", tmp_path / "b", "--out", tmp_path / "b_ckpt")
    assert val_curve(tmp_path / "a")[0] == [2, 4]
    assert val_curve(tmp_path / "b")[0] == [6]
    main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "curves.png")])
    assert (tmp_path / "curves.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="not a recipes/pretrain.py run"):
        main([str(tmp_path), "--out", str(tmp_path / "x.png")])


def test_action_statistics_are_fitted_and_saved(monkeypatch, tmp_path, data):
    from sandwich_rl.data import action_statistics, load_buffer

    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY,
        "--steps", 2, "--batch-size", "4", "--val-windows", "4", "--val-every", "2", "--warmup", "1",
        "--action-stats", "fit", "--threads", "1", "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")
    mean, std = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt").action_statistics
    want_mean, want_std = action_statistics(load_buffer(data))
    assert mean.shape == (5, 2) and not torch.allclose(std, torch.ones(5, 2))
    torch.testing.assert_close(mean, want_mean.expand(5, 2))
    torch.testing.assert_close(std, want_std.expand(5, 2))


def test_frozen_encoder_continues_a_checkpoint_on_mixed_data(monkeypatch, tmp_path, data):
    pretrain(monkeypatch, data, tmp_path / "base_run", tmp_path / "base", 2)
    run(monkeypatch, "pretrain.py", "--data", data, "--mix-data", data / "heldout", "--mix-fraction", "0.5",
        "--preset", "cpu-push", "--config-override", TINY, "--init-from", tmp_path / "base", "--freeze-encoder",
        "--action-stats", "fit", "--rollout-steps", "5", "--steps", 3, "--batch-size", "4", "--val-windows", "4",
        "--val-every", "3", "--warmup", "1", "--threads", "1", "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")
    base, tuned = (JEPAWorldModel.from_checkpoint(tmp_path / d) for d in ("base", "ckpt"))
    for (name, a), b in zip(base.image_encoder.state_dict().items(), tuned.image_encoder.state_dict().values()):
        assert torch.equal(a, b), name  # the encoder, hence the planning cost, is the base's
    assert not torch.equal(base.predictor.blocks[0].mlp[1].weight, tuned.predictor.blocks[0].mlp[1].weight)
    blocks = torch.rand(3, 5, 2) * 2 - 1  # the action statistics were refolded, not retrained from scratch
    assert tuned.action_statistics[1].ne(1).all()
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())["metadata"]
    assert meta["frozen_encoder"] and meta["mix_data"] == [str(data / "heldout")] and meta["init_steps"] == 2
    assert torch.isfinite(tuned.encode_action_raw(blocks)).all()
    last = json.loads((tmp_path / "run" / "log.jsonl").read_text().splitlines()[-1])
    assert last["rollout"] > 0 and last["val_rollout"] > 0  # 5-block rollouts from 6-frame windows


def test_frozen_encoder_needs_a_loaded_encoder(monkeypatch, tmp_path, data):
    with pytest.raises(SystemExit, match="--freeze-encoder"):
        pretrain_args = ["--data", data, "--preset", "cpu-push", "--config-override", TINY, "--freeze-encoder",
                         "--steps", 1, "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt"]
        run(monkeypatch, "pretrain.py", *pretrain_args)
    other = json.dumps({**json.loads(TINY), "depth": 2})
    pretrain(monkeypatch, data, tmp_path / "base_run", tmp_path / "base", 2)
    with pytest.raises(SystemExit, match="another config"):
        run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", other,
            "--init-from", tmp_path / "base", "--steps", 1, "--run-dir", tmp_path / "run2", "--out", tmp_path / "c2")


def test_an_object_block_is_grounded_in_the_tasks_object_state(monkeypatch, tmp_path, data):
    grounded = json.dumps({**json.loads(TINY), "object_dims": 4, "object_scale": 5.0})
    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", grounded,
        "--object-weight", "10", "--steps", "4", "--batch-size", "4", "--val-windows", "4", "--val-every", "2",
        "--warmup", "2", "--threads", "1", "--autocast", "none", "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert all(r["object"] > 0 for r in rows) and "val_object" in rows[-1]
    wm = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")
    assert wm.config.object_dims == 4 and wm.config.object_scale == 5.0
    with pytest.raises(SystemExit, match="needs config object_dims > 0"):
        pretrain(monkeypatch, data, tmp_path / "run2", tmp_path / "ckpt2", 2, "--object-weight", "1")


def test_object_target_grounds_the_block_in_other_state_features(monkeypatch, tmp_path, data):
    common = ["--data", data, "--preset", "cpu-push", "--object-weight", "10", "--steps", "2", "--batch-size", "4",
              "--val-windows", "4", "--threads", "1", "--autocast", "none"]
    six = json.dumps({**json.loads(TINY), "object_dims": 6, "object_scale": 5.0})
    run(monkeypatch, "pretrain.py", *common, "--config-override", six, "--object-target",
        "envs.push:block_and_agent_features", "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")
    assert JEPAWorldModel.from_checkpoint(tmp_path / "ckpt").config.object_dims == 6
    four = json.dumps({**json.loads(TINY), "object_dims": 4})
    with pytest.raises(SystemExit, match="gives 6 features per state, the config's object_dims is 4"):
        run(monkeypatch, "pretrain.py", *common, "--config-override", four, "--object-target",
            "envs.push:block_and_agent_features", "--run-dir", tmp_path / "r2", "--out", tmp_path / "c2")
    with pytest.raises(SystemExit, match="--object-target 'envs.push:no_such'"):
        run(monkeypatch, "pretrain.py", *common, "--config-override", six, "--object-target", "envs.push:no_such",
            "--run-dir", tmp_path / "r3", "--out", tmp_path / "c3")


def test_object_weight_refuses_a_task_without_object_features(monkeypatch, tmp_path):
    maze = tmp_path / "maze"
    run(monkeypatch, "collect.py", "--task", "medium_maze", "--episodes", "2", "--blocks-per-episode", "3",
        "--image-size", "16", "--heldout-fraction", "0.5", "--out", maze)
    grounded = json.dumps({**json.loads(TINY), "object_dims": 2})
    with pytest.raises(SystemExit, match="'medium_maze' data, a task with no object_features"):
        run(monkeypatch, "pretrain.py", "--data", maze, "--preset", "cpu-maze", "--config-override", grounded,
            "--object-weight", "1", "--steps", "2", "--batch-size", "2", "--val-windows", "2", "--threads", "1",
            "--run-dir", tmp_path / "run", "--out", tmp_path / "ckpt")


def test_rest_scale_shrinks_a_frozen_encoders_z_v_around_its_object_block(monkeypatch, tmp_path, data):
    grounded = json.dumps({**json.loads(TINY), "object_dims": 4, "object_scale": 5.0})
    common = ["--data", data, "--preset", "cpu-push", "--batch-size", "4", "--val-windows", "4", "--val-every", "2",
              "--warmup", "2", "--threads", "1", "--autocast", "none"]
    run(monkeypatch, "pretrain.py", *common, "--config-override", grounded, "--object-weight", "1", "--steps", "2",
        "--run-dir", tmp_path / "a", "--out", tmp_path / "ckpt_a")
    run(monkeypatch, "pretrain.py", *common, "--config-override", grounded, "--init-from", tmp_path / "a" / "last.pt",
        "--freeze-encoder", "--rest-scale", "0.1", "--rollout-steps", "2", "--steps", "2",
        "--run-dir", tmp_path / "b", "--out", tmp_path / "ckpt_b")
    before = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt_a").image_encoder.head
    after = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt_b").image_encoder.head
    assert torch.allclose(after.rest[-1].weight, 0.1 * before.rest[-1].weight)
    assert torch.equal(after.object[0].weight, before.object[0].weight)  # the block itself is unchanged
    meta = json.loads((tmp_path / "ckpt_b" / "config.json").read_text())["metadata"]
    assert meta["rest_scale"] == 0.1 and meta["frozen_encoder"]
    with pytest.raises(SystemExit, match="--rest-scale rescales a frozen encoder"):
        run(monkeypatch, "pretrain.py", *common, "--config-override", grounded, "--rest-scale", "0.1", "--steps", "2",
            "--run-dir", tmp_path / "c", "--out", tmp_path / "ckpt_c")
    # a run may add the object-dynamics MLP to the model it starts from: only that part starts fresh
    with_dynamics = json.dumps({**json.loads(grounded), "object_dynamics": "mlp", "object_dynamics_width": 8})
    run(monkeypatch, "pretrain.py", *common, "--config-override", with_dynamics, "--init-from", tmp_path / "b" / "last.pt",
        "--freeze-encoder", "--rollout-steps", "2", "--steps", "2", "--lr", "0", "--run-dir", tmp_path / "d", "--out", tmp_path / "ckpt_d")
    b, d = (JEPAWorldModel.from_checkpoint(tmp_path / c).state_dict() for c in ("ckpt_b", "ckpt_d"))
    assert all(torch.equal(b[k], d[k]) for k in b) and any("object_dynamics" in k for k in set(d) - set(b))
    with pytest.raises(SystemExit, match="missing keys .*norm"):  # any other missing part is refused, named
        state = torch.load(tmp_path / "b" / "last.pt", weights_only=False)
        state["model"] = {k: v for k, v in state["model"].items() if not k.endswith("module.3.module.norm.weight")}
        torch.save(state, tmp_path / "broken.pt")
        run(monkeypatch, "pretrain.py", *common, "--config-override", grounded, "--init-from", tmp_path / "broken.pt",
            "--freeze-encoder", "--steps", "2", "--run-dir", tmp_path / "e", "--out", tmp_path / "ckpt_e")


def test_extra_collections_train_as_one_with_the_data_on_a_frozen_encoder(monkeypatch, tmp_path, data):
    from sandwich_rl.data import load_buffer

    encoded_buffer = runpy.run_path(str(RECIPES / "pretrain.py"))["encoded_buffer"]  # a recipe is run, never imported

    more = tmp_path / "more"
    run(monkeypatch, "collect.py", "--task", "pusht", "--episodes", "3", "--blocks-per-episode", "6",
        "--image-size", "16", "--seed", "1", "--out", more)
    pretrain(monkeypatch, data, tmp_path / "base_run", tmp_path / "base", 2)
    base = JEPAWorldModel.from_checkpoint(tmp_path / "base")
    pooled = encoded_buffer([load_buffer(data), load_buffer(more)], base, 2, 3)
    rows = pooled.storage[: len(pooled)]
    assert len(pooled) == len(load_buffer(data)) + len(load_buffer(more)) == (4 + 3) * 7
    assert rows["episode"].unique().numel() == 4 + 3  # trajectory ids stay apart across the collections
    with torch.no_grad():
        frames = load_buffer(more).storage[:21]["pixels"]  # the second collection's rows follow the first's
        torch.testing.assert_close(rows["z_v"][-21:], base.image_encoder(frames))
    frozen = ["--init-from", tmp_path / "base", "--freeze-encoder", "--extra-data", more]
    pretrain(monkeypatch, data, tmp_path / "run", tmp_path / "ckpt", 2, *frozen)
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())["metadata"]
    assert meta["extra_data"] == [str(more)] and meta["train_rows"] == (4 + 3) * 7
    with pytest.raises(SystemExit, match="--extra-data pools collections as the latents of a frozen encoder"):
        pretrain(monkeypatch, data, tmp_path / "run2", tmp_path / "ckpt2", 2, "--extra-data", more)
    other = tmp_path / "maze"
    run(monkeypatch, "collect.py", "--task", "medium_maze", "--episodes", "1", "--blocks-per-episode", "6",
        "--image-size", "16", "--out", other)
    with pytest.raises(SystemExit, match=r"--extra-data .*maze: another collection than --data .* \(task 'medium_maze', "
                                         r"not 'pusht'\)"):
        pretrain(monkeypatch, data, tmp_path / "run3", tmp_path / "ckpt3", 2, *frozen[:3], "--extra-data", other)
