from pathlib import Path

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


@pytest.mark.parametrize("config", [WorldModelConfig.preset("tiny"),
                                    WorldModelConfig.preset("tiny", object_dims=3, object_scale=7.0, object_dynamics="mlp",
                                                            object_dynamics_width=8),
                                    WorldModelConfig.preset("tiny", object_dims=3, object_scale=7.0,
                                                            object_dynamics="mlp+proprio", object_dynamics_width=8)])
def test_rollout_matches_step_by_step_prediction(config):
    wm = JEPAWorldModel(config).eval()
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


def recorded_attention(wm):
    """Wraps the predictor's ``attend`` to note each call's (rows, frames)."""
    calls, attend = [], wm.predictor.attend

    def noted(tok, past=None, last_only=False):
        calls.append((tok.shape[0], tok.shape[1]))
        return attend(tok, past, last_only=last_only)

    wm.predictor.attend = noted
    return calls


@pytest.mark.parametrize("t, groups, want", [
    # T=3 frames, K=3: frames 0-1 were executed, shared by all 8 candidates (one row per episode)
    (3, 1, [(1, 2), (8, 1), (1, 1), (8, 2)]),
    (3, 2, [(2, 2), (8, 1), (2, 1), (8, 2)]),
    # T=2: frame 0 shared once; the window then grows by one frame and reuses the cache
    (2, 1, [(1, 1), (8, 1), (8, 1)]),
])
def test_the_rollout_runs_the_shared_executed_frames_once_per_episode(t, groups, want):
    """What makes a CEM call cheap: the executed context frames, identical for every candidate
    of an episode, go through the predictor once per episode; the candidates' own frames once each."""
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    cfg = wm.config
    z_v = torch.randn(groups, 1, t, cfg.visual_dim).expand(groups, 8 // groups, t, -1).reshape(8, t, -1)
    z_p = torch.randn(groups, 1, t, cfg.proprio_dim).expand(groups, 8 // groups, t, -1).reshape(8, t, -1)
    executed = torch.randn(groups, 1, t - 1, cfg.action_dim).expand(groups, 8 // groups, -1, -1).reshape(8, t - 1, -1)
    z_a = torch.cat([executed, torch.randn(8, 2, cfg.action_dim)], 1)  # then each candidate's 2 blocks
    calls = recorded_attention(wm)
    with torch.no_grad():
        wm.rollout(z_v, z_p, z_a, 2, **({"groups": groups} if groups > 1 else {}))  # one block by default
    assert calls == want  # (that the predictions equal the full window's: test_fast_planning.py)


def test_candidates_with_their_own_contexts_share_nothing():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    cfg = wm.config
    calls = recorded_attention(wm)
    with torch.no_grad():
        wm.rollout(torch.randn(8, 3, cfg.visual_dim), torch.randn(8, 3, cfg.proprio_dim), torch.randn(8, 4, cfg.action_dim), 2)
    assert calls == [(8, 3), (8, 3)]


def test_prediction_returns_every_position_unless_asked_for_the_last():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    cfg = wm.config
    z_v, z_p, z_a = torch.randn(2, 3, cfg.visual_dim), torch.randn(2, 3, cfg.proprio_dim), torch.randn(2, 3, cfg.action_dim)
    with torch.no_grad():
        all_v, all_p = wm.predict(z_v, z_p, z_a)
        last_v, last_p = wm.predict(z_v, z_p, z_a, last_only=True)
    assert all_v.shape == (2, 3, cfg.visual_dim) and last_v.shape == (2, 1, cfg.visual_dim)
    torch.testing.assert_close(last_v, all_v[:, -1:], atol=1e-6, rtol=0)
    torch.testing.assert_close(last_p, all_p[:, -1:], atol=1e-6, rtol=0)


def test_a_model_without_proprio_predicts_through_its_residuals():
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).eval()
    model = make_arm("sandwich", wm).model
    cfg = wm.config
    pred_v, pred_p = model.predict(torch.randn(2, 3, cfg.visual_dim), None, torch.randn(2, 3, cfg.action_dim))
    assert pred_v.shape == (2, 3, cfg.visual_dim) and pred_p is None


@pytest.mark.parametrize("call, message", [
    (lambda wm, c: wm.rollout(torch.zeros(1, 2, c.visual_dim), torch.zeros(1, 2, c.proprio_dim), torch.zeros(4, 4, c.action_dim), 2),
     "z_a_raw must hold 3 actions (T=2 context + horizon=2 - 1), got 4"),
    (lambda wm, c: wm.rollout(torch.zeros(1, 4, c.visual_dim), torch.zeros(1, 4, c.proprio_dim), torch.zeros(4, 5, c.action_dim), 2),
     "predictor context is at most 3 frames, got 4"),
    (lambda wm, c: wm.rollout(torch.zeros(1, 2, c.visual_dim), torch.zeros(1, 2, c.proprio_dim), torch.zeros(7, 3, c.action_dim), 2, groups=2),
     "batch 7 is not 2 equal blocks"),
    (lambda wm, c: wm.predict(torch.zeros(1, 4, c.visual_dim), torch.zeros(1, 4, c.proprio_dim), torch.zeros(1, 4, c.action_dim)),
     "predictor context is at most 3 frames, got 4"),
])
def test_rollouts_and_predictions_the_model_cannot_make_say_why(call, message):
    wm = JEPAWorldModel("tiny").eval()
    with pytest.raises(ValueError) as info:
        call(wm, wm.config)
    assert str(info.value) == message


def test_the_shipped_maze_model_predicts_what_it_predicted_when_its_records_were_made():
    """A pin on the forward pass's arithmetic (blocks, attention, position embedding, tokens):
    the committed Medium Maze records were made with these predictions, and a change of the
    model's math that a fresh random model cannot reveal (a residual's sign, say) shows here.
    Numbers printed by this rollout on the shipped checkpoint; update them only together with
    the checkpoint."""
    wm = JEPAWorldModel.from_checkpoint(Path(__file__).resolve().parents[2] / "checkpoints" / "medium_maze").eval()
    c = wm.config
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (1, 3, c.image_size, c.image_size, 3), generator=g, dtype=torch.uint8)
    proprio = torch.randn(1, 3, c.proprio_in, generator=g)
    actions = torch.rand(1, 4, c.frameskip, c.action_in, generator=g) * 2 - 1  # 2 executed, 2 to predict
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(frames, proprio)
        pred_v, pred_p = wm.rollout(z_v, z_p, wm.encode_action_raw(actions), 2)
    torch.testing.assert_close(pred_v[0, :, :4], torch.tensor(
        [[0.28979, 0.25618, -0.40834, -0.18840], [0.37850, 0.66280, -0.88070, 0.03541]]), atol=1e-4, rtol=0)
    torch.testing.assert_close(pred_p[0, :, :4], torch.tensor(
        [[-0.02574, -0.48472, -2.42841, -0.99926], [1.12794, -1.13680, -2.15397, -1.05452]]), atol=1e-4, rtol=0)


def test_an_object_block_ends_z_v_scaled_and_without_layernorm(tmp_path):
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny", object_dims=3, object_scale=7.0)
    wm = JEPAWorldModel(cfg).eval()
    head = wm.image_encoder.head
    pixels = torch.randint(0, 256, (5, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
    z_v, _ = wm.encode_obs(pixels, torch.randn(5, cfg.proprio_in))
    h = wm.image_encoder.backbone((pixels.permute(0, 3, 1, 2).float() / 255 - 0.5) / 0.5).flatten(1)
    assert torch.allclose(z_v[:, -3:], 7.0 * head.object(h), atol=1e-5)
    rest = z_v[:, :-3]  # the LayerNorm'd part: zero mean, unit spread per frame (its affine at init)
    assert torch.allclose(rest.mean(-1), torch.zeros(5), atol=1e-5)
    # the enclast arms adapt the whole head, object block included; a checkpoint keeps the block
    arm = make_arm("predlast", wm)
    assert all(p.requires_grad for p in arm.model.image_encoder.head.object.parameters())
    wm.save(tmp_path / "ckpt")
    again = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")
    assert torch.equal(again.encode_obs(pixels, torch.zeros(5, cfg.proprio_in))[0][:, -3:], z_v[:, -3:])
    with pytest.raises(ValueError, match="object_dims must be in"):
        WorldModelConfig.preset("tiny", object_dims=-1)
    with pytest.raises(ValueError, match="needs the one-token mlp head or the 'patch' encoder"):
        WorldModelConfig.preset("tiny", head="spatial", visual_dim=384, object_dims=2)


def test_object_dynamics_predicts_the_object_block_change_from_the_frame_itself(tmp_path):
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny", object_dims=3, object_scale=7.0, object_dynamics="mlp", object_dynamics_width=8)
    wm = JEPAWorldModel(cfg).eval()
    dyn = wm.predictor.object_dynamics
    z_v, z_p, z_a = torch.randn(2, 3, cfg.visual_dim), torch.randn(2, 3, cfg.proprio_dim), torch.randn(2, 3, cfg.action_dim)
    with torch.no_grad():
        pred_v, _ = wm.predict(z_v, z_p, z_a)
        want = z_v[..., -3:] + 7.0 * dyn.net(torch.cat([z_v[..., -3:] / 7.0, z_p, z_a], -1))
        torch.testing.assert_close(pred_v[..., -3:], want)
        for p in wm.predictor.blocks.parameters():  # the transformer does not reach the object block
            p.add_(torch.randn_like(p))
        again, _ = wm.predict(z_v, z_p, z_a)
        torch.testing.assert_close(again[..., -3:], want)
        assert not torch.allclose(again[..., :-3], pred_v[..., :-3])
        dyn.net[-1].weight.zero_(), dyn.net[-1].bias.zero_()  # no change: the block stays where it is
        torch.testing.assert_close(wm.predict(z_v, z_p, z_a)[0][..., -3:], z_v[..., -3:])
    # AdaJEPA's predlast adapts the predictor's output stage, the object dynamics with it
    arm = make_arm("predlast", wm)
    assert all(p.requires_grad for p in arm.model.predictor.object_dynamics.parameters())
    wm.save(tmp_path / "ckpt")
    assert JEPAWorldModel.from_checkpoint(tmp_path / "ckpt").config.object_dynamics == "mlp"
    with pytest.raises(ValueError, match="needs object_dims > 0"):
        WorldModelConfig.preset("tiny", object_dynamics="mlp")
    with pytest.raises(ValueError, match="object_dynamics must be"):
        WorldModelConfig.preset("tiny", object_dims=3, object_dynamics="gru")
    with pytest.raises(ValueError, match="pass tok"):
        wm.predictor.readout(torch.zeros(1, 1, 1, cfg.token_dim))


def test_proprio_dynamics_predicts_z_p_from_the_frame_itself():
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny", object_dims=3, object_scale=7.0, object_dynamics="mlp+proprio",
                                  object_dynamics_width=8)
    wm = JEPAWorldModel(cfg).eval()
    dyn = wm.predictor.proprio_dynamics
    z_v, z_p, z_a = torch.randn(2, 3, cfg.visual_dim), torch.randn(2, 3, cfg.proprio_dim), torch.randn(2, 3, cfg.action_dim)
    with torch.no_grad():
        _, pred_p = wm.predict(z_v, z_p, z_a)
        want = z_p + dyn.net(torch.cat([z_p, z_v[..., -3:] / 7.0, z_a], -1))  # z_p's change, at scale 1
        torch.testing.assert_close(pred_p, want)
        for p in wm.predictor.blocks.parameters():  # the transformer reaches neither z_p nor the object block
            p.add_(torch.randn_like(p))
        torch.testing.assert_close(wm.predict(z_v, z_p, z_a)[1], want)
    arm = make_arm("predlast", wm)  # the output stage AdaJEPA adapts holds it
    assert all(p.requires_grad for p in arm.model.predictor.proprio_dynamics.parameters())
    with pytest.raises(ValueError, match="needs proprio_in > 0"):
        WorldModelConfig.preset("tiny", object_dims=3, object_dynamics="mlp+proprio", proprio_in=0)


def test_a_per_feature_object_scale_rescales_the_block_and_leaves_its_dynamics_in_feature_units(tmp_path):
    torch.manual_seed(0)
    even = WorldModelConfig.preset("tiny", object_dims=3, object_scale=7.0, object_dynamics="mlp+proprio",
                                   object_dynamics_width=8)
    wm = JEPAWorldModel(even).eval()
    scaled = JEPAWorldModel(even.replace(object_scale=[7.0, 7.0, 2.0])).eval()
    scaled.load_state_dict(wm.state_dict())  # the factors are the config's, not weights
    assert scaled.config.object_scale == (7.0, 7.0, 2.0) and scaled.config.object_scales == (7.0, 7.0, 2.0)
    factor = torch.tensor([1.0, 1.0, 2.0 / 7.0])
    pixels = torch.randint(0, 256, (4, even.image_size, even.image_size, 3), dtype=torch.uint8)
    proprio = torch.randn(4, even.proprio_in)
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(pixels, proprio)
        s_v, s_p = scaled.encode_obs(pixels, proprio)
        torch.testing.assert_close(s_v[:, -3:], z_v[:, -3:] * factor)  # the third feature at 2 instead of 7
        torch.testing.assert_close(s_v[:, :-3], z_v[:, :-3])
        # the MLPs read block / scale, so the object block and z_p roll out the same, in feature units
        z_a = torch.randn(4, 1, even.action_dim)
        pred_v, pred_p = wm.predict(z_v[:, None], z_p[:, None], z_a)
        s_pred_v, s_pred_p = scaled.predict(s_v[:, None], s_p[:, None], z_a)
        torch.testing.assert_close(s_pred_v[..., -3:], pred_v[..., -3:] * factor)
        torch.testing.assert_close(s_pred_p, pred_p)
    scaled.save(tmp_path / "ckpt")
    assert JEPAWorldModel.from_checkpoint(tmp_path / "ckpt").config.object_scale == (7.0, 7.0, 2.0)
    with pytest.raises(ValueError, match="2 factors for 3 object_dims"):
        even.replace(object_scale=[1.0, 2.0])
    with pytest.raises(ValueError, match="must be positive"):
        even.replace(object_scale=[1.0, 0.0, 2.0])
