"""scripts/diagnostics/cube_probe.py: the cube model's linear probe and dynamics diagnostic."""
import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from scripts.diagnostics.cube_probe import (HORIZON, TARGETS, choose_alpha, cube_dynamics, cube_targets, main,
                                            target_errors)
from scripts.diagnostics.pose_probe import fit_ridge, pose_share, predict_ridge

RECIPES = Path(__file__).resolve().parents[2] / "recipes"


def trajectories(n=3, t=8, seed=0):
    """Cube states ``(n, t, 48)`` and proprio ``(n, t, 5)``: the cube pushed along x and lifted, the arm wandering."""
    rng = np.random.default_rng(seed)
    state, proprio = np.zeros((n, t, 48)), rng.uniform(0.0, 0.5, size=(n, t, 5))
    state[..., 14] = 0.4 + 0.02 * np.arange(t)  # 2 cm a block: 10 cm over a window
    state[..., 15] = rng.uniform(-0.1, 0.1, size=(n, 1))
    state[..., 16] = 0.02 + 0.03 * (np.arange(t) >= 3)  # off the table from the 4th frame
    return state, proprio


class _Predictor:
    """A stand-in world model whose rollout is a trajectory's own latents after the context frame
    (``oracle``) or that frame repeated: the block's first action carries its (trajectory, row)."""

    def __init__(self, z, oracle: bool):
        self.z, self.oracle = z, oracle

    def encode_action_raw(self, plans):
        return plans

    def rollout(self, first, z_p, z_a, horizon):
        if not self.oracle:
            return first.expand(-1, horizon, *first.shape[2:]), None
        n, t = z_a[:, 0, 0, 0].long(), z_a[:, 0, 0, 1].long()
        return torch.stack([self.z[i, j + 1 : j + 1 + horizon] for i, j in zip(n, t)]), None


def test_the_diagnostic_reads_the_6th_frame_against_an_oracle_and_a_still_predictor():
    state, proprio = trajectories()
    y = cube_targets(state, proprio)  # (3, 8, 7)
    z = torch.from_numpy(y).float()[:, :, None]  # a latent of one token that is the targets
    probe = fit_ridge(y.reshape(-1, 7), y.reshape(-1, 7), alpha=1e-9)
    actions = torch.zeros(3, 8, 5, 5)
    actions[..., 0, 0] = torch.arange(3.0)[:, None]
    actions[..., 0, 1] = torch.arange(8.0)
    oracle = cube_dynamics(_Predictor(z, oracle=True), probe, z, y, actions)
    still = cube_dynamics(_Predictor(z, oracle=False), probe, z, y, actions)
    windows = 3 * (8 - HORIZON)
    assert (oracle["all"]["windows"], oracle["moved"]["windows"]) == (windows, windows)  # 10 cm > 4 cm each
    assert oracle["lifted"]["windows"] == 3 * 3  # the windows starting on the table
    for sub in ("all", "lifted"):
        cube = oracle[sub]["cube_mm"]
        assert cube["encoder"] == pytest.approx(0.0, abs=1e-3) and cube["rollout"] == pytest.approx(0.0, abs=1e-3)
        assert oracle[sub]["cube_mm_rollout_per_block"] == pytest.approx([0.0] * HORIZON, abs=1e-3)
        # a predictor that keeps the first frame is read as "it stays"
        assert still[sub]["cube_mm"]["rollout"] == pytest.approx(still[sub]["cube_mm"]["stays"], rel=1e-4)
        assert still[sub]["effector_mm"]["rollout"] == pytest.approx(still[sub]["effector_mm"]["stays"], rel=1e-4)
    moved = np.linalg.norm(y[:, HORIZON:, :3] - y[:, :-HORIZON, :3], axis=-1)  # the cube's travel over each window
    assert oracle["all"]["cube_mm"]["stays"] == pytest.approx(1e3 * np.median(moved), rel=1e-6)


def test_the_probe_reads_a_latent_that_holds_the_targets_and_chooses_its_ridge_on_held_out_frames():
    state, proprio = trajectories(n=40, seed=1)
    y = cube_targets(state, proprio).reshape(-1, len(TARGETS))  # (320, 7)
    rng = np.random.default_rng(0)
    mixed = y @ rng.normal(size=(7, 12))
    z = np.c_[mixed, 0.01 * rng.normal(size=(len(y), 4))]  # the targets mixed, plus features of noise
    err = target_errors(predict_ridge(fit_ridge(z[:250], y[:250], alpha=1e-9), z[250:]), y[250:])
    assert err["cube_mm"] < 0.1 and err["effector_mm"] < 0.1 and err["gripper"] < 1e-4
    assert pose_share(z, y) > 0.99 and pose_share(rng.normal(size=z.shape), y) < 0.1
    # a noisy read of the targets beside 300 dimensions of noise, from 200 frames: unregularised,
    # the fit learns the noise; too strong a ridge reads nothing
    wide = np.c_[mixed + 0.01 * rng.normal(size=mixed.shape), 0.1 * rng.normal(size=(len(y), 300))]
    alpha, scores = choose_alpha(wide[:200], y[:200], wide[200:], y[200:], alphas=(1e-9, 1.0, 1e6))
    assert alpha == 1.0 and scores[1.0] < 0.9 * scores[1e-9] and scores[1e6] > 1.0  # 1e6: the mean's error


@pytest.fixture(scope="module")
def cube_data(tmp_path_factory):
    """A tiny cube collection (3 training and 1 held-out trajectory of 5 blocks, 16 px) and a tiny cube model
    (16 tokens of 16 dims: a ridge of 256 dims)."""
    pytest.importorskip("ogbench")
    from sandwich_rl import JEPAWorldModel, WorldModelConfig

    root = tmp_path_factory.mktemp("cube_probe")
    argv = ["--task", "cube", "--episodes", "4", "--blocks-per-episode", "5", "--heldout-fraction", "0.25",
            "--image-size", "16", "--out", root / "cube"]
    mp = pytest.MonkeyPatch()
    mp.setattr(sys, "argv", ["collect.py", *map(str, argv)])
    runpy.run_path(str(RECIPES / "collect.py"), run_name="__main__")
    mp.undo()
    torch.manual_seed(0)
    JEPAWorldModel.for_config(WorldModelConfig.preset("tiny-cube", image_size=16, visual_dim=16)).save(root / "model")
    return root


def test_the_cube_probe_scores_held_out_frames_and_windows(cube_data, capsys):
    out = cube_data / "probe.json"
    main([str(cube_data / "model"), "--data", str(cube_data / "cube"), "--fit-trajectories", "2",
          "--score-trajectories", "1", "--alphas", "1", "100", "--json", str(out)])
    assert "after 5 blocks on held-out windows" in capsys.readouterr().out
    written = json.loads(out.read_text())
    probe = written["probe"]
    # 6 frames a trajectory: the alpha is chosen fitting on one, scoring on the other, then refitted on both
    assert (probe["fit_frames"], probe["alpha_fit_frames"], probe["alpha_validation_frames"]) == (12, 6, 6)
    assert probe["flat"]["alpha"] in (1.0, 100.0) and probe["heldout"]["frames"] == probe["training"]["frames"] == 6
    assert 0.0 <= probe["pose_share"] <= 1.0 and probe["cube_share"] <= probe["pose_share"] + 1e-9
    for split in ("heldout", "training"):
        d = written["dynamics"][split]
        assert d["all"]["windows"] == 1  # 6 frames: one window
        assert set(d["all"]["cube_mm"]) == {"encoder", "rollout", "stays"}
        assert len(d["all"]["cube_mm_rollout_per_block"]) == HORIZON
    assert written["cpu"] == torch.backends.cpu.get_cpu_capability() and written["cpu_model"]


def test_the_cube_probe_refuses_other_buffers_models_and_splits(cube_data, tmp_path, capsys):
    from sandwich_rl import JEPAWorldModel, WorldModelConfig

    data = str(cube_data / "cube")
    with pytest.raises(SystemExit):
        main([str(cube_data / "model"), "--data", str(tmp_path)])
    assert "not a cube buffer of recipes/collect.py" in capsys.readouterr().err
    wider = WorldModelConfig.preset("tiny-cube", image_size=32, num_patches=64)  # frames of 32 px, not the data's 16
    JEPAWorldModel.for_config(wider).save(tmp_path / "model32")
    with pytest.raises(SystemExit):
        main([str(tmp_path / "model32"), "--data", data])
    assert "not a cube world model" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(cube_data / "model"), "--data", data, "--fit-trajectories", "3"])
    assert "must share the 3 training trajectories" in capsys.readouterr().err
