import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential

from sandwich_rl import CheckpointError, JEPAWorldModel, WorldModelConfig, make_arm


def count(module):
    return sum(p.numel() for p in module.parameters())


def batch(cfg, b=2, t=3):
    s = cfg.image_size
    return TensorDict(
        {
            "pixels": torch.randint(0, 256, (b, t, s, s, 3), dtype=torch.uint8),
            "proprio": torch.randn(b, t, cfg.proprio_in),
            "action": torch.rand(b, t, cfg.frameskip, cfg.action_in) * 2 - 1,
        },
        [b, t],
    )


def test_is_a_sequence_of_tensordict_modules():
    wm = JEPAWorldModel("tiny")
    assert isinstance(wm, TensorDictSequential)
    assert all(isinstance(m, TensorDictModule) for m in wm.module)
    assert wm.stage_names == ("image_encoder", "proprio_encoder", "action_encoder", "predictor")
    out = wm(batch(wm.config))
    assert out["pred_z_v"].shape == (2, 3, 384) and out["pred_z_p"].shape == (2, 3, 10)


def test_paper_maze_sizes():
    wm = JEPAWorldModel("paper-maze")
    assert wm.config.token_dim == 404
    assert count(wm.predictor.blocks[0]) == 3_314_040
    assert count(wm.predictor.blocks[-1]) + count(wm.predictor.norm) == 3_314_848
    assert count(wm.image_encoder.head) == 6_620_800
    assert abs(make_arm("predfirst", wm).num_trainable - 9.93e6) < 0.01e6


def test_teacher_forced_prediction_is_frame_causal():
    wm = JEPAWorldModel("tiny").eval()
    td = batch(wm.config)
    ref = wm(td.clone())["pred_z_v"]
    td["pixels"][:, 2] = 0  # changing the last frame must not change earlier predictions
    out = wm(td)["pred_z_v"]
    torch.testing.assert_close(out[:, :2], ref[:, :2])
    assert not torch.allclose(out[:, 2], ref[:, 2])


def test_rollout_matches_step_by_step_prediction():
    wm = JEPAWorldModel("tiny").eval()
    td = batch(wm.config, b=4, t=2)
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(td["pixels"], td["proprio"])
        actions = torch.rand(4, 4, 5, 2) * 2 - 1  # 1 executed + 3 planned
        z_a = wm.encode_action_raw(actions)
        pred_v, pred_p = wm.rollout(z_v, z_p, z_a, horizon=3)
        # Same thing by hand: append each prediction, keep the last K frames.
        vs, ps, az = z_v, z_p, z_a[:, :2]
        for h in range(3):
            v, p = wm.predict(vs[:, -3:], ps[:, -3:], az[:, -3:])
            torch.testing.assert_close(pred_v[:, h], v[:, -1])
            torch.testing.assert_close(pred_p[:, h], p[:, -1])
            vs, ps = torch.cat([vs, v[:, -1:]], 1), torch.cat([ps, p[:, -1:]], 1)
            az = torch.cat([az, z_a[:, 2 + h : 3 + h]], 1)


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    wm = JEPAWorldModel("tiny").eval()
    with torch.no_grad():
        wm.action_encoder.mean.fill_(0.3)
    td = batch(wm.config)
    wm.save(tmp_path / "ckpt", metadata={"task": "test"})
    loaded = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")
    assert loaded.config == wm.config and loaded.checkpoint_hash == wm.checkpoint_hash
    torch.testing.assert_close(loaded(td.clone())["pred_z_v"], wm(td.clone())["pred_z_v"], rtol=0, atol=0)


def test_checkpoint_errors_are_clear(tmp_path):
    wm = JEPAWorldModel("tiny")
    wm.save(tmp_path / "ckpt")
    other = WorldModelConfig.preset("tiny", depth=2)
    with pytest.raises(CheckpointError, match="depth"):
        JEPAWorldModel.from_checkpoint(tmp_path / "ckpt", config=other)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        JEPAWorldModel.from_checkpoint(tmp_path / "missing")
    state = {k: v for k, v in JEPAWorldModel(other).state_dict().items()}
    with pytest.raises(CheckpointError, match="does not match"):
        JEPAWorldModel("tiny").load_weights({"predictor.blocks.1.x": torch.zeros(1), **state})


def test_wrong_image_and_action_shapes_name_both_shapes():
    wm = JEPAWorldModel("tiny")
    with pytest.raises(ValueError, match=r"\(16, 16, 3\).*\(2, 3, 32, 32, 3\)"):
        wm.encode_obs(torch.zeros(2, 3, 32, 32, 3, dtype=torch.uint8), torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match=r"\(5, 2\).*\(2, 10\)"):
        wm.encode_action_raw(torch.zeros(2, 10))


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="divisible"):
        WorldModelConfig(image_size=50)
    with pytest.raises(KeyError, match="unknown preset"):
        WorldModelConfig.preset("nope")
    with pytest.raises(ValueError, match="unknown WorldModelConfig fields"):
        WorldModelConfig.from_dict({"widht": 3})


def test_action_statistics_are_saved_loaded_and_keep_the_encoder(tmp_path):
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny"))
    blocks = torch.rand(7, 5, 2) * 2 - 1
    before = wm.encode_action_raw(blocks)
    assert torch.equal(wm.action_statistics[0], torch.zeros(5, 2))  # a fresh model plans in raw units
    wm.set_action_statistics(torch.tensor([0.1, -0.2]), torch.tensor([0.3, 0.6]))
    torch.testing.assert_close(wm.encode_action_raw(blocks), before, atol=1e-5, rtol=1e-5)
    wm.save(tmp_path)
    loaded = JEPAWorldModel.from_checkpoint(tmp_path)
    mean, std = loaded.action_statistics
    assert mean.shape == (5, 2) and torch.allclose(mean[:, 1], torch.tensor(-0.2))
    assert torch.allclose(std[:, 0], torch.tensor(0.3))
    torch.testing.assert_close(loaded.encode_action_raw(blocks), before, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="std > 0"):
        wm.set_action_statistics(torch.zeros(2), torch.tensor([0.0, 1.0]))


def test_spatial_head_keeps_the_grid_in_one_token(tmp_path):
    cfg = WorldModelConfig.preset("cpu-push", image_size=64, encoder_channels=(32, 64, 128), head="spatial")
    wm = JEPAWorldModel(cfg)
    frames = torch.zeros(2, 3, 64, 64, 3, dtype=torch.uint8)
    z = wm.image_encoder(frames)
    assert z.shape == (2, 3, 384) and cfg.token_dim == 404
    conv = wm.image_encoder.head[0]
    assert (conv.in_channels, conv.out_channels, conv.kernel_size) == (128, 6, (1, 1))
    assert sum(p.numel() for p in wm.image_encoder.parameters()) == 166_048 + 774 + 768  # conv stages, the 1x1 conv, the LayerNorm
    assert make_arm("sandwich", wm).num_trainable == 99_520  # the residuals see the same 384-d z_v
    wm.save(tmp_path)
    assert JEPAWorldModel.from_checkpoint(tmp_path).config.head == "spatial"
    with pytest.raises(ValueError, match="divisible"):
        WorldModelConfig.preset("cpu-push", image_size=64, encoder_channels=(32, 64, 128), head="spatial", visual_dim=100)


def test_decode_proprio_inverts_the_proprio_encoder_and_refuses_what_it_cannot():
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny")).eval()
    with torch.no_grad():  # a trained-looking encoder: nontrivial statistics and LayerNorm affine
        wm.proprio_encoder.norm.weight.uniform_(0.5, 2.0)
        wm.proprio_encoder.norm.bias.normal_()
        wm.proprio_encoder.restandardise(torch.tensor([3.0, 4.0, 0.0, 0.1]), torch.tensor([2.0, 1.5, 1.9, 0.5]))
    proprio = torch.randn(7, 3, 4) * 3
    with torch.no_grad():
        decoded = wm.decode_proprio(wm.proprio_encoder(proprio))
    assert decoded.shape == proprio.shape
    assert torch.allclose(decoded, proprio, atol=1e-3)
    with pytest.raises(ValueError, match="no proprio encoder"):
        JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).decode_proprio(torch.zeros(10))
    narrow = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_dim=5))
    with pytest.raises(ValueError, match="width 5 cannot be inverted for 4 inputs"):
        narrow.decode_proprio(torch.zeros(5))
