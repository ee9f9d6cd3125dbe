"""Bad input gives an error that names the file, key or shape (expected and actual): never a bare
library error from deep inside, never a number computed from bad data."""
import json
import re
import runpy
import shutil
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from sandwich_rl import (AdaptationBuffer, CheckpointError, JEPAWorldModel, LatentCEMPlanner, TestTimeAdapter,
                         make_arm)
from sandwich_rl.offline import load_arm_parameters, save_arm_parameters

FRAME = torch.zeros(16, 16, 3, dtype=torch.uint8)
NAN4 = torch.tensor([0.0, float("nan"), 0.0, 0.0])


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    JEPAWorldModel("tiny").save(root / "ok")
    return root


def corrupted(saved, tmp_path, how):
    path = tmp_path / how
    shutil.copytree(saved / "ok", path)
    weights, config = path / "model.safetensors", path / "config.json"
    if how == "truncated":
        weights.write_bytes(weights.read_bytes()[:100])
    elif how == "empty":
        weights.write_bytes(b"")
    elif how == "not_safetensors":
        weights.write_bytes(b"PK\x03\x04 a zip file, say" * 50)
    elif how == "no_config":
        config.unlink()
    elif how == "malformed_config":
        config.write_text("{oops")
    elif how == "other_models_config":
        stored = json.loads(config.read_text())
        stored["config"]["visual_dim"] = 64
        config.write_text(json.dumps(stored))
    return path


@pytest.mark.parametrize("how, message", [
    ("truncated", "model.safetensors is not a readable safetensors file"),
    ("empty", "model.safetensors is not a readable safetensors file"),
    ("not_safetensors", "model.safetensors is not a readable safetensors file"),
    ("no_config", "is not a checkpoint: expected model.safetensors and config.json"),
    ("malformed_config", "config.json does not hold a valid world-model config"),
    ("other_models_config", r"has shape \(384,\), this model expects \(64,\)"),
])
def test_a_bad_checkpoint_is_refused_naming_the_file(saved, tmp_path, how, message):
    path = corrupted(saved, tmp_path, how)
    with pytest.raises(CheckpointError, match=message) as error:
        JEPAWorldModel.from_checkpoint(path)
    assert str(path) in str(error.value)


def test_bad_arm_parameters_are_refused_naming_the_file(saved, tmp_path):
    wm = JEPAWorldModel.from_checkpoint(saved / "ok").eval()
    arm = make_arm("sandwich", wm)
    save_arm_parameters(arm, tmp_path / "fit", {"condition": "c"})
    (tmp_path / "fit" / "arm.safetensors").write_bytes(b"")
    with pytest.raises(CheckpointError, match="arm.safetensors is not a readable safetensors file"):
        load_arm_parameters(arm, tmp_path / "fit")
    with pytest.raises(ValueError, match="holds parameters of arm 'sandwich', not of arm 'predfirst'"):
        save_arm_parameters(arm, tmp_path / "fit2", {"condition": "c"})
        load_arm_parameters(make_arm("predfirst", wm), tmp_path / "fit2")


@pytest.mark.parametrize("pixels, message", [
    (torch.zeros(1, 32, 32, 3, dtype=torch.uint8), r"trailing shape \(16, 16, 3\), got tensor of shape \(1, 32, 32, 3\)"),
    (torch.zeros(1, 16, 16, 4, dtype=torch.uint8), r"trailing shape \(16, 16, 3\), got tensor of shape \(1, 16, 16, 4\)"),
    (torch.zeros(1, 3, 16, 16, dtype=torch.uint8), r"trailing shape \(16, 16, 3\), got tensor of shape \(1, 3, 16, 16\)"),
    (torch.full((1, 16, 16, 3), 200.0), r"float pixels must lie in \[0, 1\], got values in \[200, 200\]"),
    (torch.full((1, 16, 16, 3), float("nan")), r"float pixels must lie in \[0, 1\]"),
])
def test_a_bad_image_is_refused_with_both_shapes_or_the_range(pixels, message):
    with pytest.raises(ValueError, match=message):
        JEPAWorldModel("tiny").eval().encode_obs(pixels, torch.zeros(1, 4))


def test_bad_proprio_and_action_shapes_name_both_shapes():
    wm = JEPAWorldModel("tiny").eval()
    with pytest.raises(ValueError, match=r"proprio must have trailing shape \(4,\), got tensor of shape \(1, 5\)"):
        wm.encode_obs(FRAME[None], torch.zeros(1, 5))
    with pytest.raises(ValueError, match=r"action must have trailing shape \(5, 2\), got tensor of shape \(3, 4, 2\)"):
        wm.encode_action_raw(torch.zeros(3, 4, 2))


@pytest.mark.parametrize("key", ["proprio", "goal_proprio"])
def test_the_planner_refuses_non_finite_observations(key):
    planner = LatentCEMPlanner(JEPAWorldModel("tiny").eval(), num_candidates=8, top_k=2, optim_steps=1)
    td = TensorDict(pixels=FRAME, proprio=torch.zeros(4), goal_pixels=FRAME, goal_proprio=torch.zeros(4))
    td[key] = NAN4
    with pytest.raises(ValueError, match=f"'{key}' holds 1 non-finite value"):
        planner(td)


@pytest.mark.parametrize("kwargs, message", [
    ({"top_k": 9, "num_candidates": 8}, r"need 0 < top_k <= num_candidates, got top_k=9, num_candidates=8"),
    ({"top_k": 0, "num_candidates": 8}, r"need 0 < top_k <= num_candidates, got top_k=0"),
    ({"cost": "cheapest"}, "cost must be one of"),
])
def test_bad_planner_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        LatentCEMPlanner(JEPAWorldModel("tiny"), **kwargs)
    for top_k in (1, 8):  # the bounds themselves are fine
        assert LatentCEMPlanner(JEPAWorldModel("tiny"), top_k=top_k, num_candidates=8).top_k == top_k


@pytest.mark.parametrize("action, obs, message", [
    (torch.zeros(4, 2), {}, r"action block must have shape \(5, 2\), got \(4, 2\)"),
    (torch.full((5, 2), float("inf")), {}, "the executed action block holds 10 non-finite"),
    (torch.zeros(5, 2), {"pixels": torch.zeros(8, 8, 3, dtype=torch.uint8)},
     r"obs\['pixels'\] must have shape \(16, 16, 3\), got \(8, 8, 3\)"),
    (torch.zeros(5, 2), {"proprio": NAN4}, r"obs\['proprio'\] holds 1 non-finite"),
])
def test_the_adapter_refuses_a_bad_transition(action, obs, message):
    adapter = TestTimeAdapter(make_arm("sandwich", JEPAWorldModel("tiny").eval()))
    good = TensorDict(pixels=FRAME, proprio=torch.zeros(4))
    with pytest.raises(ValueError, match=message):
        adapter.observe(good.clone().update(obs), action, good)
    assert len(adapter.buffer) == 0  # nothing half-added


def test_unknown_names_list_the_choices():
    import envs

    with pytest.raises(ValueError, match="unknown arm 'sandwhich'; choose from"):
        make_arm("sandwhich", JEPAWorldModel("tiny"))
    with pytest.raises(KeyError, match="Did you mean 'pusht/kv2x'"):
        envs.make_env("pusht/kv2")  # not a token (pusht/kv3x would be a condition: k_v x 3)
    with pytest.raises(KeyError, match="unknown preset 'cpu-maz'"):
        JEPAWorldModel("cpu-maz")
    with pytest.raises(ValueError, match="capacity must be at least 1, got 0"):
        AdaptationBuffer(capacity=0)


RECIPES = Path(__file__).resolve().parents[2] / "recipes"


@pytest.mark.parametrize("recipe, argv, message", [
    ("evaluate.py", ["--conditions", "pusht/kv2", "--arms", "frozen"], "--conditions: unknown condition 'pusht/kv2'"),
    ("evaluate.py", ["--conditions", "pusht/kv2x", "--arms", "frozen", "--checkpoints", "{tmp}/none"],
     "pusht/kv2x is played on the checkpoint .*/none/pusht: .* is not a checkpoint"),
    ("pretrain.py", ["--data", "{tmp}/nodata", "--run-dir", "{tmp}/run"], "nodata holds no buffer written by recipes/collect.py"),
    ("collect.py", ["--condition", "pusht/kv2"], None),  # argparse's usage error: exit status 2
])
def test_recipes_exit_with_a_message_not_a_traceback(tmp_path, monkeypatch, recipe, argv, message):
    argv = [a.format(tmp=tmp_path) for a in argv] + ["--out", str(tmp_path / "out")]
    monkeypatch.setattr(sys, "argv", [recipe, *argv])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(RECIPES / recipe), run_name="__main__")
    if message is None:
        assert exit_.value.code == 2
    else:
        assert re.search(message, str(exit_.value.code)), exit_.value.code


def test_bad_dinov2_weights_and_bad_frames_for_a_shift_are_refused(tmp_path):
    from sandwich_rl import load_dinov2
    from envs.shifts import Brightness, GaussianBlur

    (tmp_path / "vit.safetensors").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="vit.safetensors is not a readable safetensors file"):
        load_dinov2(tmp_path / "vit.safetensors")
    with pytest.raises(CheckpointError, match="missing.pth: no such file"):
        load_dinov2(tmp_path / "missing.pth")
    frames = torch.zeros(4, 4, 3)
    with pytest.raises(TypeError, match=r"Brightness expects uint8 frames .* got torch.float32 \(4, 4, 3\)"):
        Brightness(0.9)(TensorDict(pixels=frames, goal_pixels=frames))
    with pytest.raises(ValueError, match="factor must be >= 0, got -1"):
        Brightness(-1.0)
    with pytest.raises(TypeError, match="GaussianBlur expects uint8 frames"):
        GaussianBlur(2.0, 13)(TensorDict(pixels=frames, goal_pixels=frames))
