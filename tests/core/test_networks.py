"""The encoders' blocks: what a frame, a proprio vector and an object block become, number for number."""
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from sandwich_rl import WorldModelConfig
from sandwich_rl.networks import (ImageEncoder, ObjectBlockHead, ObjectDynamics, ObjectToken, Predictor, ResBlock,
                                  VectorEncoder, check_trailing_shape, conv_stage, image_batch)
from tests.core.configs import config_with


def test_a_tensor_of_the_wrong_trailing_shape_is_refused_naming_both_shapes():
    check_trailing_shape("proprio", torch.zeros(2, 3, 4), (3, 4))
    check_trailing_shape("proprio", torch.zeros(3, 4), (3, 4))  # no leading dimensions: one of them
    for bad in (torch.zeros(2, 4, 3), torch.zeros(4)):
        with pytest.raises(ValueError) as refused:
            check_trailing_shape("proprio", bad, (3, 4))
        assert str(refused.value) == f"proprio must have trailing shape (3, 4), got tensor of shape {tuple(bad.shape)}"


def test_frames_become_channels_first_floats_in_the_unit_range():
    frames = torch.randint(0, 256, (2, 3, 4, 4, 3), dtype=torch.uint8)
    x, lead = image_batch(frames, 4)
    assert lead == (2, 3) and x.shape == (6, 3, 4, 4) and x.dtype == torch.float32
    torch.testing.assert_close(x[4, 2, 1, 3], frames[1, 1, 1, 3, 2].float() / 255.0)  # (b, c, h, w) of (..., h, w, c)
    floats = frames.float() / 255.0
    torch.testing.assert_close(image_batch(floats, 4)[0], x)
    torch.testing.assert_close(image_batch(torch.ones(1, 4, 4, 3), 4)[0], torch.ones(1, 3, 4, 4))  # 1 is in range
    assert image_batch(torch.zeros(0, 4, 4, 3), 4)[0].shape == (0, 3, 4, 4)  # an empty batch: nothing to check
    assert image_batch(torch.full((1, 4, 4, 3), 7.0, device="meta"), 4)[0].shape == (1, 3, 4, 4)  # no values to read
    assert image_batch(frames[0, 0], 4)[1] == ()  # one frame
    for low, high in ((-0.5, 0.5), (0.0, 255.0), (0.0, 1.5)):
        bad = torch.zeros(1, 4, 4, 3)
        bad[0, 0, 0, 0], bad[0, 1, 1, 1] = low, high
        with pytest.raises(ValueError) as refused:
            image_batch(bad, 4)
        assert str(refused.value) == (f"float pixels must lie in [0, 1], got values in [{low:.4g}, {high:.4g}] "
                                      "(frames of 0-255 intensities: pass them as uint8)")
    with pytest.raises(ValueError, match=r"^pixels must have trailing shape \(4, 4, 3\), got tensor of shape \(1, 8, 8, 3\)$"):
        image_batch(torch.zeros(1, 8, 8, 3), 4)


def test_a_residual_stage_halves_the_grid_and_adds_its_shortcut():
    torch.manual_seed(0)
    block = ResBlock(3, 4).eval()
    x = torch.randn(2, 3, 8, 8)
    h = F.leaky_relu(block.bn1(block.conv1(x)), 0.2)
    want = F.leaky_relu(block.bn2(block.conv2(h)) + block.shortcut(x), 0.2)
    out = block(x)
    assert out.shape == (2, 4, 4, 4) and block.conv1.bias is None and block.conv2.bias is None
    torch.testing.assert_close(out, want)
    assert (out < 0).any()  # leaky: the negative side is kept at 0.2
    bn = {f"{name}.{part}": (4,) for name in ("bn1", "bn2", "shortcut.1") for part in ("weight", "bias", "running_mean",
                                                                                  "running_var")}
    assert {k: tuple(v.shape) for k, v in block.state_dict().items() if v.dim()} == {  # what a checkpoint holds
        "conv1.weight": (4, 3, 3, 3), "conv2.weight": (4, 4, 3, 3), "shortcut.0.weight": (4, 3, 1, 1), **bn}
    stage = conv_stage(3, 16)
    assert stage(x).shape == (2, 16, 4, 4) and stage[1].num_groups == 8 and conv_stage(3, 4)[1].num_groups == 4


def test_an_object_block_head_ends_in_the_scaled_object_features():
    torch.manual_seed(0)
    rest, obj = nn.Linear(5, 3), nn.Linear(5, 2)
    head = ObjectBlockHead(rest, obj, scale=(10.0, 0.5))
    h = torch.randn(4, 5)
    torch.testing.assert_close(head(h), torch.cat([rest(h), obj(h) * torch.tensor([10.0, 0.5])], -1))
    assert "scale" not in head.state_dict()  # the scale is the config's, not a checkpoint's weight
    assert head.to(torch.bfloat16)(h.bfloat16()).dtype == torch.bfloat16


def test_an_object_token_is_zeros_then_the_scaled_object_block():
    torch.manual_seed(0)
    mlp = nn.Linear(5, 2)
    token = ObjectToken(mlp, visual_dim=6, scale=3.0)
    h = torch.randn(4, 5)
    out = token(h)
    assert out.shape == (4, 1, 6) and "scale" not in token.state_dict()
    assert (out[:, 0, :4] == 0).all()
    torch.testing.assert_close(out[:, 0, 4:], 3.0 * mlp(h))


def test_object_dynamics_adds_the_scaled_change_to_the_block():
    torch.manual_seed(0)
    dyn = ObjectDynamics(object_dims=2, context_dims=3, width=8, scale=(4.0, 2.0))
    assert [m.out_features for m in dyn.net if isinstance(m, nn.Linear)] == [8, 8, 8, 2]
    assert sum(isinstance(m, nn.GELU) for m in dyn.net) == 3 and "scale" not in dyn.state_dict()
    obj, ctx = torch.randn(5, 2), torch.randn(5, 3)
    scale = torch.tensor([4.0, 2.0])
    torch.testing.assert_close(dyn(obj, ctx), obj + scale * dyn.net(torch.cat([obj / scale, ctx], -1)))


@pytest.mark.parametrize("object_dims", [0, 4])
def test_the_image_encoder_normalises_frames_and_ends_in_its_head(object_dims):
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny", object_dims=object_dims, object_scale=5.0)
    enc = ImageEncoder(cfg).eval()
    frames = torch.randint(0, 256, (2, 3, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8)
    x, _ = image_batch(frames, cfg.image_size)
    h = enc.backbone(x * 2 - 1).flatten(1)
    z = enc(frames)
    assert z.shape == (2, 3, cfg.visual_dim)
    torch.testing.assert_close(z.reshape(6, -1), enc.head(h))
    rest = z[..., : cfg.visual_dim - object_dims]
    torch.testing.assert_close(rest.mean(-1), torch.zeros(2, 3), atol=1e-5, rtol=0)  # LayerNorm on the rest alone
    if object_dims:
        assert isinstance(enc.head, ObjectBlockHead) and enc.head.rest[-1].normalized_shape == (cfg.visual_dim - 4,)
        assert enc.head.object[0].out_features == cfg.head_hidden and enc.head.object[-1].out_features == 4
        assert float(enc.head.scale) == 5.0
    else:
        assert [type(m) for m in enc.head] == [nn.Linear, nn.GELU, nn.Linear, nn.LayerNorm]
        assert enc.head[0].in_features == cfg.encoder_channels[-1] * cfg.encoder_grid**2
    with pytest.raises(ValueError, match=r"^encoder 'patch' gives patch tokens: build a sandwich_rl.PatchWorldModel$"):
        ImageEncoder(config_with(cfg, encoder="patch"))


def test_a_vector_encoder_standardises_projects_and_normalises():
    torch.manual_seed(0)
    enc = VectorEncoder((2, 3), 10, "action")
    enc.mean.copy_(torch.arange(6.0))
    enc.std.copy_(torch.arange(1.0, 7.0))
    x = torch.randn(4, 5, 2, 3)
    torch.testing.assert_close(enc(x), enc.norm(enc.proj((x.reshape(4, 5, 6) - enc.mean) / enc.std)))
    assert enc(x.double()).dtype == torch.float32
    with pytest.raises(ValueError, match=r"^action must have trailing shape \(2, 3\), got tensor of shape \(4, 6\)$"):
        enc(torch.zeros(4, 6))


def test_a_vector_encoder_is_inverted_exactly_and_keeps_its_function_under_new_units():
    torch.manual_seed(0)
    enc = VectorEncoder((3,), 8, "proprio")
    with torch.no_grad():
        enc.norm.weight.uniform_(0.5, 1.5)
        enc.norm.bias.normal_()
    enc.mean.copy_(torch.tensor([1.0, -2.0, 3.0]))
    enc.std.copy_(torch.tensor([2.0, 0.5, 4.0]))
    x = torch.randn(2, 7, 3) * 3
    torch.testing.assert_close(enc.invert(enc(x)), x, rtol=1e-3, atol=1e-3)
    before = enc(x)
    enc.restandardise(torch.tensor([0.5, 0.5, 0.5]), torch.tensor([1.0, 3.0, 0.25]))
    torch.testing.assert_close(enc(x), before, rtol=1e-4, atol=1e-5)
    assert enc.mean.tolist() == [0.5, 0.5, 0.5] and enc.std.tolist() == [1.0, 3.0, 0.25]
    torch.testing.assert_close(enc.invert(enc(x)), x, rtol=1e-3, atol=1e-3)
    for mean, std in ((torch.zeros(3), torch.tensor([1.0, 0.0, 1.0])), (torch.tensor([0.0, float("nan"), 0.0]), torch.ones(3)),
                      (torch.zeros(3), torch.tensor([1.0, float("inf"), 1.0]))):
        with pytest.raises(ValueError) as refused:
            enc.restandardise(mean, std)
        assert str(refused.value) == f"proprio statistics must be finite with std > 0, got mean {mean}, std {std}"
    assert enc.std.tolist() == [1.0, 3.0, 0.25]  # a refused change changes nothing
    narrow = VectorEncoder((3,), 4, "proprio")
    with pytest.raises(ValueError, match=r"^proprio encoder of width 4 cannot be inverted for 3 inputs \(needs 5\)$"):
        narrow.invert(torch.zeros(4))
    assert VectorEncoder((3,), 5, "proprio").invert(torch.zeros(2, 5)).shape == (2, 3)  # n + 2 is enough


def test_a_predictor_predicts_every_frame_from_the_frames_up_to_it_and_refuses_a_longer_context():
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny")
    predictor = Predictor(cfg).eval()
    z_v, z_p, z_a = (torch.randn(2, cfg.history, d) for d in (cfg.visual_dim, cfg.proprio_dim, cfg.action_dim))
    pred_v, pred_p = predictor(z_v, z_p, z_a)  # by default, one prediction per frame
    assert pred_v.shape == (2, cfg.history, cfg.visual_dim) and pred_p.shape == (2, cfg.history, cfg.proprio_dim)
    later = z_a.clone()
    later[:, -1] += 1.0  # the last frame's action changes only the last frame's prediction
    other_v, other_p = predictor(z_v, z_p, later)
    torch.testing.assert_close(other_v[:, :-1], pred_v[:, :-1])
    torch.testing.assert_close(other_p[:, :-1], pred_p[:, :-1])
    assert not torch.allclose(other_v[:, -1], pred_v[:, -1])
    first_v, first_p = predictor(z_v[:, :2], z_p[:, :2], z_a[:, :2])  # a shorter context: the same first predictions
    torch.testing.assert_close(first_v, pred_v[:, :2], atol=1e-5, rtol=0)
    torch.testing.assert_close(first_p, pred_p[:, :2], atol=1e-5, rtol=0)
    last_v, last_p = predictor(z_v, z_p, z_a, last_only=True)
    assert last_v.shape == (2, 1, cfg.visual_dim)
    torch.testing.assert_close(last_v[:, 0], pred_v[:, -1], atol=1e-5, rtol=0)
    torch.testing.assert_close(last_p[:, 0], pred_p[:, -1], atol=1e-5, rtol=0)
    longer = (torch.cat([z, z[:, :1]], 1) for z in (z_v, z_p, z_a))  # K + 1 = 4 frames
    with pytest.raises(ValueError, match=rf"^predictor context is at most {cfg.history} frames, got {cfg.history + 1}$"):
        predictor(*longer)


def test_an_object_dynamics_readout_without_the_input_tokens_is_refused_word_for_word():
    cfg = WorldModelConfig.preset("tiny", object_dims=4, object_dynamics="mlp", object_dynamics_width=16)
    predictor = Predictor(cfg).eval()
    x = torch.randn(2, 3, 1, cfg.token_dim)
    with pytest.raises(ValueError, match=r"^a predictor with object_dynamics 'mlp' reads the input tokens: pass tok$"):
        predictor.readout(x)
    assert predictor.readout(x, torch.randn(2, 3, 1, cfg.token_dim))[0].shape == (2, 3, cfg.visual_dim)


def test_the_object_blocks_keep_a_bf16_block_in_bf16_under_autocast():
    torch.manual_seed(0)
    head = ObjectBlockHead(nn.Linear(5, 3), nn.Linear(5, 2), scale=(10.0, 0.5))
    token, dyn = ObjectToken(nn.Linear(5, 2), visual_dim=6, scale=(3.0, 2.0)), ObjectDynamics(2, 3, 8, scale=(4.0, 2.0))
    h = torch.randn(4, 5).bfloat16()  # an earlier layer's output under autocast; the weights stay fp32
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert head(h).dtype == token(h).dtype == torch.bfloat16
        assert dyn(torch.randn(4, 2).bfloat16(), torch.randn(4, 3).bfloat16()).dtype == torch.bfloat16


def test_attention_drops_attention_weights_in_train_mode_only():
    from sandwich_rl.networks import Attention

    torch.manual_seed(0)
    attention = Attention(dim=8, heads=2, head_dim=4, dropout=0.5)
    attention.to_out[1].p = 0.0  # the output's own dropout off: only the attention weights' is left
    x = torch.randn(1, 6, 8)
    outs = []
    for mode in (True, False):
        attention.train(mode)
        for seed in (1, 2):
            torch.manual_seed(seed)
            outs.append(attention(x, None)[0])
    assert not torch.allclose(outs[0], outs[1]) and torch.equal(outs[2], outs[3])


def test_the_last_prediction_alone_is_the_last_of_all_with_mlp_object_dynamics():
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny", object_dims=2, object_dynamics="mlp")
    predictor = Predictor(cfg).eval()
    z_v, z_p, z_a = (torch.randn(2, cfg.history, d) for d in (cfg.visual_dim, cfg.proprio_dim, cfg.action_dim))
    all_v, all_p = predictor(z_v, z_p, z_a)
    last_v, last_p = predictor(z_v, z_p, z_a, last_only=True)
    assert last_v.shape == (2, 1, cfg.visual_dim)
    torch.testing.assert_close(last_v[:, 0], all_v[:, -1], atol=1e-5, rtol=0)
    torch.testing.assert_close(last_p[:, 0], all_p[:, -1], atol=1e-5, rtol=0)


def test_a_resnet_encoder_stacks_residual_stages_and_a_conv_encoder_plain_ones():
    cfg = WorldModelConfig.preset("tiny")
    resnet, conv = (ImageEncoder(config_with(cfg, encoder=name)).backbone for name in ("resnet", "conv"))
    assert len(resnet) == len(conv) == len(cfg.encoder_channels)
    assert all(isinstance(stage, ResBlock) for stage in resnet)  # AdaJEPA's residual blocks with BatchNorm
    assert not any(isinstance(m, ResBlock) for m in conv.modules())


def test_a_blocks_mlp_drops_its_output_units_in_train_mode_only():
    from sandwich_rl.networks import Block

    torch.manual_seed(0)
    block = Block(dim=8, heads=2, head_dim=4, mlp_dim=16, dropout=0.5)
    x = torch.randn(1, 500, 8)
    dropped = block.train().mlp(x).eq(0).float().mean()  # the last layer's dropout zeroes outputs, not only hidden units
    assert 0.4 < dropped < 0.6 and not block.eval().mlp(x).eq(0).any()


def test_the_predictors_position_embeddings_start_small_as_vits_do():
    torch.manual_seed(0)
    predictor = Predictor(WorldModelConfig.preset("tiny-cube", object_dims=7))
    for table in (predictor.pos_embedding, predictor.object_pos_embedding):
        table = table.detach()
        assert 0.015 < float(table.std()) < 0.025 and abs(float(table.mean())) < 0.005  # N(0, 0.02²)
