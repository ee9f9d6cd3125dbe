import pytest
import torch
from tensordict import TensorDict

from sandwich_rl import JEPAWorldModel, WorldModelConfig
from sandwich_rl.pretraining import latent_prediction_errors, pretraining_loss, vcreg, window_frames


@pytest.fixture
def model_and_windows():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny")
    c = wm.config
    windows = TensorDict(
        pixels=torch.randint(0, 256, (8, c.history + 1, c.image_size, c.image_size, 3), dtype=torch.uint8),
        proprio=torch.randn(8, c.history + 1, c.proprio_in),
        action=torch.rand(8, c.history + 1, c.frameskip, c.action_in) * 2 - 1,
        batch_size=[8, c.history + 1],
    )
    return wm, windows


def test_visual_vcreg_weights_default_to_the_shared_ones(model_and_windows):
    wm, windows = model_and_windows
    shared, _ = pretraining_loss(wm, windows, variance_weight=3.0, covariance_weight=0.5)
    same, _ = pretraining_loss(
        wm, windows, variance_weight=3.0, covariance_weight=0.5, visual_variance_weight=3.0, visual_covariance_weight=0.5
    )
    torch.testing.assert_close(same, shared)


def test_visual_vcreg_weights_weigh_only_the_visual_terms(model_and_windows):
    wm, windows = model_and_windows
    frames, index = window_frames(windows, wm.config.history)
    _, (z_v, _) = latent_prediction_errors(wm, frames, index, return_latents=True)
    var_v, cov_v = vcreg(z_v.flatten(0, -2))
    full, parts = pretraining_loss(wm, windows)
    no_visual, parts_nv = pretraining_loss(wm, windows, visual_variance_weight=0.0, visual_covariance_weight=0.0)
    torch.testing.assert_close(full - no_visual, 10.0 * var_v + 1.0 * cov_v)
    assert parts == parts_nv  # the logged parts do not depend on the weights


def test_vcreg_with_one_group_is_plain_vcreg():
    z = torch.randn(32, 6)
    plain = vcreg(z)
    grouped = vcreg(z, groups=torch.zeros(32, dtype=torch.long))
    torch.testing.assert_close(grouped, plain)


def test_vcreg_on_hand_computed_batches_with_and_without_groups():
    # centred: (-0.5, 0), (0, 0.5), (0.5, -0.5); variances 0.25 over 2 dof; std sqrt(0.25 + 1e-4) in both dims
    z = torch.tensor([[0.0, 0.0], [0.5, 0.5], [1.0, -0.5]], dtype=torch.float64)
    variance, covariance = vcreg(z)
    assert variance.item() == pytest.approx(1.0 - (0.25 + 1e-4) ** 0.5, rel=1e-12)
    assert covariance.item() == pytest.approx(2 * 0.125**2 / 2, rel=1e-12)  # off-diagonal -0.25 / 2, squared, / D
    assert vcreg(z, eps=0.75)[0].item() == pytest.approx(0.0, abs=1e-12)  # std 1: the hinge is flat
    # two scenes: each centred on its own mean, 4 frames - 2 scenes = 2 dof
    z = torch.tensor([[0.0, 0.0], [1.0, 1.0], [10.0, 10.0], [10.0, 12.0]], dtype=torch.float64)
    variance, covariance = vcreg(z, groups=torch.tensor([0, 0, 1, 1]))
    std = torch.tensor([0.5 / 2, 2.5 / 2], dtype=torch.float64).add(1e-4).sqrt()  # squares summed per dim / dof
    assert variance.item() == pytest.approx(torch.relu(1.0 - std).mean().item(), rel=1e-12)
    assert covariance.item() == pytest.approx(2 * (0.5 / 2) ** 2 / 2, rel=1e-12)
    # unsorted, non-contiguous scene ids are the same scenes
    same = vcreg(z[[0, 2, 1, 3]], groups=torch.tensor([7, 3, 7, 3]))
    assert same[0].item() == pytest.approx(variance.item()) and same[1].item() == pytest.approx(covariance.item())


def test_vcreg_groups_measure_spread_within_scenes():
    torch.manual_seed(0)
    scenes = torch.arange(64) // 16  # 4 scenes of 16 frames
    z = torch.randn(64, 8) * 0.1 + 10.0 * scenes[:, None].float()  # spread between scenes only
    assert vcreg(z)[0] < 0.01 < 0.8 < vcreg(z, groups=scenes)[0]


def test_precomputed_latents_give_the_pixel_loss(model_and_windows):
    wm, windows = model_and_windows
    wm.eval()
    with torch.no_grad():
        latents = windows.exclude("pixels").set("z_v", wm.image_encoder(windows["pixels"]))
        assert pretraining_loss(wm, windows)[1] == pretraining_loss(wm, latents)[1]


def test_straightening_term_on_a_hand_computed_window(model_and_windows):
    from sandwich_rl.pretraining import straightening

    # differences (1, 0), (1, 0), (0, 1): cosines 1 and 0 -> mean(1 - cos) = 0.5
    z = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0]]])
    assert straightening(z).item() == pytest.approx(0.5)
    assert straightening(torch.tensor([[[0.0], [1.0], [0.0]]])).item() == pytest.approx(2.0)  # turns back
    with pytest.raises(ValueError, match=r"^straightening needs at least 3 frames per trajectory, got shape \(1, 2, 2\)$"):
        straightening(z[:, :2])
    wm, windows = model_and_windows
    wm.eval()
    base, parts = pretraining_loss(wm, windows)
    loss, parts = pretraining_loss(wm, windows, straightening_weight=0.1)
    with torch.no_grad():
        expected = straightening(wm.image_encoder(windows["pixels"]))
    assert parts["straight"] == pytest.approx(expected.item(), rel=1e-5)
    assert loss.item() == pytest.approx(base.item() + 0.1 * expected.item(), rel=1e-5)


def test_rollout_error_scores_the_models_own_open_loop_predictions(model_and_windows):
    from sandwich_rl.pretraining import rollout_error

    wm, windows = model_and_windows
    wm.eval()
    h = windows.shape[1] - 1
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(windows["pixels"], windows["proprio"])
        pred_v, pred_p = wm.rollout(z_v[:, :1], z_p[:, :1], wm.encode_action_raw(windows["action"][:, :h]), h)
        expected = torch.cat([(pred_v - z_v[:, 1:]).pow(2), (pred_p - z_p[:, 1:]).pow(2)], -1).mean()
        assert rollout_error(wm, windows, h).item() == pytest.approx(expected.item(), rel=1e-5)
        weighed = torch.cat([(pred_v - z_v[:, 1:]).pow(2), 5.0 * (pred_p - z_p[:, 1:]).pow(2)], -1).mean()
        assert rollout_error(wm, windows, h, proprio_weight=5.0).item() == pytest.approx(weighed.item(), rel=1e-5)
        # one step from a true frame is the teacher-forced prediction of position 0
        tf = latent_prediction_errors(wm, *window_frames(windows, wm.config.history))[:, 0].mean()
        assert rollout_error(wm, windows, 1).item() == pytest.approx(tf.item(), rel=1e-5)
    with pytest.raises(ValueError, match=f"^a {h + 1}-step rollout needs windows of {h + 2} frames, got {h + 1}$"):
        rollout_error(wm, windows, h + 1)
    loss, parts = pretraining_loss(wm, windows, rollout_steps=h, rollout_weight=2.0)
    base, _ = pretraining_loss(wm, windows)
    assert loss.item() == pytest.approx(base.item() + 2.0 * parts["rollout"], rel=1e-5)


def test_the_total_loss_is_its_parts_at_their_weights(model_and_windows):
    """pred + w_var (var_v + var_p) + w_cov (cov_v + cov_p), the optional terms each at its weight."""
    from sandwich_rl.pretraining import PixelDecoder, reconstruction_loss

    wm, windows = model_and_windows
    wm.eval()
    base, parts = pretraining_loss(wm, windows, variance_weight=2.0, covariance_weight=3.0)
    assert set(parts) == {"pred", "var", "cov"}
    assert base.item() == pytest.approx(parts["pred"] + 2.0 * parts["var"] + 3.0 * parts["cov"], rel=1e-5)
    _, default = pretraining_loss(wm, windows)
    assert pretraining_loss(wm, windows)[0].item() == pytest.approx(
        default["pred"] + 10.0 * default["var"] + 1.0 * default["cov"], rel=1e-5)
    # the visual weights replace the shared ones for z_v only: zero them and only z_p's terms stay
    z_v, z_p = wm.encode_obs(*[window_frames(windows, wm.config.history)[0][k] for k in ("pixels", "proprio")])
    var_p, cov_p = vcreg(z_p)
    only_p, _ = pretraining_loss(wm, windows, visual_variance_weight=0.0, visual_covariance_weight=0.0)
    assert only_p.item() == pytest.approx(parts["pred"] + 10.0 * var_p.item() + cov_p.item(), rel=1e-4)

    torch.manual_seed(1)
    decoder = PixelDecoder(wm.config.visual_dim, wm.config.image_size, channels=(8, 8, 8))
    with_recon, rparts = pretraining_loss(wm, windows, variance_weight=2.0, covariance_weight=3.0, decoder=decoder,
                                          reconstruction_weight=0.5, reconstruction_frames=5)
    assert with_recon.item() == pytest.approx(base.item() + 0.5 * rparts["recon"], rel=1e-5)
    frames, _ = window_frames(windows, wm.config.history)
    pick = torch.linspace(0, frames.shape[0] - 1, 5).long()  # five frames spread over the batch
    expected = reconstruction_loss(decoder, z_v[pick], frames["pixels"][pick])
    assert rparts["recon"] == pytest.approx(expected.item(), rel=1e-5)
    straight, sparts = pretraining_loss(wm, windows, variance_weight=2.0, covariance_weight=3.0,
                                        straightening_weight=0.25)
    assert straight.item() == pytest.approx(base.item() + 0.25 * sparts["straight"], rel=1e-5)


def test_the_pixel_decoder_reconstructs_frames_in_the_unit_range_and_its_loss_is_the_pixel_mse():
    from sandwich_rl.pretraining import PixelDecoder, reconstruction_loss

    torch.manual_seed(0)
    decoder = PixelDecoder(12, 16, channels=(6, 5, 4))
    assert decoder.grid == 2 and decoder.inp.out_features == 6 * 2 * 2
    convs = [m for m in decoder.net if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.padding) for c in convs] == [(6, 5, (1, 1)), (5, 4, (1, 1)), (4, 3, (1, 1))]
    out = decoder(torch.randn(3, 12))
    assert out.shape == (3, 3, 16, 16) and out.min() >= 0 and out.max() <= 1
    pixels = torch.randint(0, 256, (3, 16, 16, 3), dtype=torch.uint8)
    z = torch.randn(3, 12)
    expected = (decoder(z) - pixels.permute(0, 3, 1, 2).float() / 255).pow(2).mean()
    assert reconstruction_loss(decoder, z, pixels).item() == pytest.approx(expected.item(), rel=1e-6)
    with pytest.raises(ValueError, match="^image_size must be a multiple of 8, got 12$"):
        PixelDecoder(12, 12)
    assert PixelDecoder(12, 16).inp.out_features == 128 * 4  # default widths (128, 64, 32)


def test_the_object_term_regresses_the_scaled_block_and_stays_out_of_vcreg(model_and_windows):
    _, windows = model_and_windows
    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=2, object_scale=4.0))
    windows["object"] = torch.randn(*windows.shape, 2)
    loss, parts = pretraining_loss(wm, windows, object_weight=3.0)
    base, base_parts = pretraining_loss(wm, windows)
    z_v = wm.encode_obs(windows["pixels"].reshape(-1, *windows["pixels"].shape[2:]),
                        windows["proprio"].reshape(-1, windows["proprio"].shape[-1]))[0]
    expected = (z_v[:, -2:] / 4.0 - windows["object"].reshape(-1, 2)).pow(2).mean()
    assert parts["object"] == pytest.approx(expected.item(), rel=1e-5)
    assert loss.item() == pytest.approx(base.item() + 3.0 * expected.item(), rel=1e-5)
    # VCReg sees the LayerNorm'd features only: the object block's spread does not enter it
    var_rest, cov_rest = vcreg(z_v[:, :-2])
    var_p, cov_p = vcreg(wm.encode_obs(None, windows["proprio"].reshape(-1, windows["proprio"].shape[-1]),
                                       z_v=z_v)[1])
    assert base_parts["var"] == pytest.approx((var_rest + var_p).item(), rel=1e-5)
    with pytest.raises(ValueError, match="^object_weight needs a model with an object block and 'object' targets in the windows$"):
        pretraining_loss(JEPAWorldModel("tiny"), windows, object_weight=1.0)


def test_the_decoder_upsamples_through_a_gelu_before_each_stage_at_any_grid():
    from sandwich_rl.pretraining import PixelDecoder

    torch.manual_seed(0)
    decoder = PixelDecoder(12, 64, channels=(4, 3, 2))
    assert decoder.grid == 8 and decoder.inp.out_features == 4 * 8 * 8
    z = torch.randn(2, 12)
    gelu, up = torch.nn.functional.gelu, torch.nn.Upsample(scale_factor=2)
    x = decoder.inp(z).reshape(2, 4, 8, 8)
    for conv in [m for m in decoder.net if isinstance(m, torch.nn.Conv2d)]:
        x = conv(up(gelu(x)))
    torch.testing.assert_close(decoder(z), torch.sigmoid(x))


def test_vcreg_pools_within_group_spread_over_frames_minus_groups():
    # scene 0: (0, 0), (0.5, 0.2) -> centred (-0.25, -0.1), (0.25, 0.1); scene 1 alone: (0, 0). 3 - 2 = 1 dof
    z = torch.tensor([[0.0, 0.0], [0.5, 0.2], [5.0, 1.0]], dtype=torch.float64)
    variance, covariance = vcreg(z, groups=torch.tensor([0, 0, 1]))
    std = torch.tensor([0.125, 0.02], dtype=torch.float64).add(1e-4).sqrt()
    assert variance.item() == pytest.approx(torch.relu(1.0 - std).mean().item(), rel=1e-12)
    assert covariance.item() == pytest.approx(2 * 0.05**2 / 2, rel=1e-12)


def test_straightening_over_longer_trajectories_with_small_steps():
    from sandwich_rl.pretraining import straightening

    line = torch.tensor([[[0.0, 0.0], [0.01, 0.0], [0.02, 0.0], [0.03, 0.0], [0.04, 0.0]]])
    assert straightening(line).item() == pytest.approx(0.0, abs=1e-6)  # steps of norm 0.01 are still a line
    # differences (1, 0), (1, 0), (0, 1), (0, -1): 1 - cos = 0, 1, 2
    turns = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 0.0]]])
    assert straightening(turns).item() == pytest.approx(1.0)


def test_rollout_error_of_a_model_without_proprio_is_the_visual_error():
    from sandwich_rl.pretraining import rollout_error

    torch.manual_seed(0)
    wm = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).eval()
    c = wm.config
    windows = TensorDict(
        pixels=torch.randint(0, 256, (4, 3, c.image_size, c.image_size, 3), dtype=torch.uint8),
        action=torch.rand(4, 3, c.frameskip, c.action_in) * 2 - 1,
        batch_size=[4, 3],
    )
    with torch.no_grad():
        z_v, _ = wm.encode_obs(windows["pixels"], None)
        pred_v, pred_p = wm.rollout(z_v[:, :1], None, wm.encode_action_raw(windows["action"][:, :2]), 2)
        assert pred_p is None
        expected = (pred_v - z_v[:, 1:]).pow(2).mean()
        assert rollout_error(wm, windows, 2).item() == pytest.approx(expected.item(), rel=1e-5)


def _windows(c, batch, frames, seed=0):
    torch.manual_seed(seed)
    return TensorDict(
        pixels=torch.randint(0, 256, (batch, frames, c.image_size, c.image_size, 3), dtype=torch.uint8),
        proprio=torch.randn(batch, frames, c.proprio_in),
        action=torch.rand(batch, frames, c.frameskip, c.action_in) * 2 - 1,
        layout=(torch.arange(batch) % 3)[:, None].expand(batch, frames).clone(),
        batch_size=[batch, frames],
    )


def test_the_loss_defaults_are_the_documented_settings():
    """Defaults: targets not detached, no reconstruction weight, 64 reconstruction frames, rollout weights 1."""
    from sandwich_rl.pretraining import PixelDecoder, rollout_error

    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    windows = _windows(wm.config, 24, wm.config.history + 1)  # 96 frames: more than 64
    torch.manual_seed(1)
    decoder = PixelDecoder(wm.config.visual_dim, wm.config.image_size, channels=(8, 8, 8))
    explicit = dict(variance_weight=10.0, covariance_weight=1.0, detach_targets=False, reconstruction_weight=0.0,
                    reconstruction_frames=64, rollout_steps=2, rollout_weight=1.0, rollout_proprio_weight=1.0)
    default, parts = pretraining_loss(wm, windows, decoder=decoder, rollout_steps=2)
    same, same_parts = pretraining_loss(wm, windows, decoder=decoder, **explicit)
    assert default.item() == pytest.approx(same.item(), rel=1e-6) and parts == pytest.approx(same_parts, rel=1e-6)
    base, base_parts = pretraining_loss(wm, windows)
    assert default.item() == pytest.approx(base.item() + parts["rollout"], rel=1e-5)  # recon weighs 0 by default
    with torch.no_grad():
        assert parts["rollout"] == pytest.approx(rollout_error(wm, windows, 2).item(), rel=1e-5)
        assert pretraining_loss(wm, windows, rollout_steps=2, rollout_proprio_weight=5.0)[1]["rollout"] == pytest.approx(
            rollout_error(wm, windows, 2, proprio_weight=5.0).item(), rel=1e-5)
    # every frame once when fewer than asked: 96 frames, not 100 picks of them
    more = pretraining_loss(wm, windows, decoder=decoder, reconstruction_frames=100)[1]["recon"]
    every = pretraining_loss(wm, windows, decoder=decoder, reconstruction_frames=96)[1]["recon"]
    assert more == pytest.approx(every, rel=1e-6) != pytest.approx(parts["recon"], rel=1e-6)

    def grads(**kw):
        wm.zero_grad()
        pretraining_loss(wm, windows, **kw)[0].backward()
        return torch.cat([p.grad.flatten() for p in wm.image_encoder.parameters()])

    torch.testing.assert_close(grads(), grads(detach_targets=False))
    assert not torch.allclose(grads(), grads(detach_targets=True))  # the targets' own gradient


def test_the_teacher_forced_terms_read_only_the_first_history_plus_one_frames():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    k = wm.config.history
    long = _windows(wm.config, 6, k + 3)
    with torch.no_grad():
        assert pretraining_loss(wm, long)[1] == pytest.approx(pretraining_loss(wm, long[:, : k + 1])[1], rel=1e-6)


def test_scene_groups_centre_the_vcreg_terms_of_both_latents():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    windows = _windows(wm.config, 12, wm.config.history + 1)
    frames, _ = window_frames(windows, wm.config.history)
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(frames["pixels"], frames["proprio"])
        _, parts = pretraining_loss(wm, windows, group_key="layout")
        plain = pretraining_loss(wm, windows)[1]
    groups = frames["layout"]
    (vv, cv), (vp, cp) = vcreg(z_v, groups=groups), vcreg(z_p, groups=groups)
    assert parts["var"] == pytest.approx((vv + vp).item(), rel=1e-5)
    assert parts["cov"] == pytest.approx((cv + cp).item(), rel=1e-5)
    assert parts["cov"] != pytest.approx(plain["cov"], rel=1e-3)


def test_scene_groups_reach_every_patch_token_of_a_frame():
    from sandwich_rl import PatchWorldModel

    torch.manual_seed(0)
    wm = PatchWorldModel("tiny-cube").eval()
    c = wm.config
    windows = _windows(c, 6, c.history + 1).exclude("proprio")
    frames, _ = window_frames(windows, c.history)
    with torch.no_grad():
        z_v, _ = wm.encode_obs(frames["pixels"], None)  # (F, P, Dv)
        _, parts = pretraining_loss(wm, windows, group_key="layout")
    assert z_v.dim() == 3 and z_v.shape[1] < z_v.shape[2]
    variance, covariance = vcreg(z_v.flatten(0, 1), groups=frames["layout"].repeat_interleave(z_v.shape[1]))
    assert parts["var"] == pytest.approx(variance.item(), rel=1e-5)
    assert parts["cov"] == pytest.approx(covariance.item(), rel=1e-5)


def test_the_mlp_dynamics_loss_sums_its_parts_and_refuses_a_transformer_predictor():
    from sandwich_rl.networks import Predictor
    from sandwich_rl.pretraining import mlp_dynamics_loss

    torch.manual_seed(0)
    for dynamics in ("mlp", "mlp+proprio"):
        cfg = WorldModelConfig.preset("tiny", object_dims=2, object_scale=3.0, object_dynamics=dynamics)
        pred = Predictor(cfg)
        obj, z_p, z_a = torch.randn(6, 2), torch.randn(6, cfg.proprio_dim), torch.randn(6, cfg.action_dim)
        loss, parts = mlp_dynamics_loss(pred, obj, z_p, z_a, obj + 1.0, z_p - 1.0)
        assert sorted(parts) == (["object"] if dynamics == "mlp" else ["object", "proprio"])
        assert loss.item() == pytest.approx(sum(parts.values()), rel=1e-6)
    with pytest.raises(ValueError, match=r"^this predictor has no MLP dynamics to fit \(its config's object_dynamics is 'transformer'\)$"):
        mlp_dynamics_loss(Predictor(WorldModelConfig.preset("tiny")), obj, z_p, z_a, obj, z_p)
