import math
import re

import pytest
import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from torch import nn

from sandwich_rl import ARMS, JEPAWorldModel, LatentCEMPlanner, PatchWorldModel, WorldModelConfig, load_dinov2, make_arm
from sandwich_rl.patch_model import DINOv2ViT
from sandwich_rl.world_model import CheckpointError


@pytest.fixture(scope="module")
def vit_state():
    torch.manual_seed(0)
    return {k: v.clone() for k, v in DINOv2ViT().state_dict().items()} | {"mask_token": torch.zeros(1, 384)}


def hf_names(state):
    """The Hugging Face ``Dinov2Model`` layout of a torch-hub ViT-S/14 state dict."""
    out = {}
    for key, value in state.items():
        m = re.fullmatch(r"blocks\.(\d+)\.(.+)", key)
        if m is None:
            out[{"cls_token": "embeddings.cls_token", "mask_token": "embeddings.mask_token",
                 "pos_embed": "embeddings.position_embeddings",
                 "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
                 "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
                 "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias"}[key]] = value
            continue
        i, rest = m.groups()
        prefix = f"encoder.layer.{i}."
        if rest.startswith("attn.qkv."):
            leaf = rest.rsplit(".", 1)[1]
            for name, part in zip(("query", "key", "value"), value.chunk(3)):
                out[f"{prefix}attention.attention.{name}.{leaf}"] = part.clone()
            continue
        rest = (rest.replace("attn.proj", "attention.output.dense")
                .replace("ls1.gamma", "layer_scale1.lambda1").replace("ls2.gamma", "layer_scale2.lambda1"))
        out[prefix + rest] = value
    return out


@pytest.mark.parametrize("layout, suffix", [("hub", ".pth"), ("hub", ".safetensors"), ("hf", ".bin"), ("hf", ".safetensors")])
def test_dinov2_weights_load_in_both_layouts_and_give_256_tokens_at_224px(tmp_path, vit_state, layout, suffix):
    state = vit_state if layout == "hub" else hf_names(vit_state)
    path = tmp_path / f"dinov2{suffix}"
    save_file(state, str(path)) if suffix == ".safetensors" else torch.save(state, path)
    wm = PatchWorldModel(WorldModelConfig.preset("paper-cube", depth=1)).load_dinov2(path)
    vit = wm.image_encoder.vit
    for key, value in vit.state_dict().items():
        assert torch.equal(value, vit_state[key]), key
    pixels = torch.randint(0, 256, (2, 224, 224, 3), dtype=torch.uint8)
    with torch.no_grad():
        tokens = wm.image_encoder(pixels)
    assert tokens.shape == (2, 256, 384)
    assert not any(p.requires_grad for p in wm.image_encoder.parameters())


def test_a_resnet_or_a_vit_b_file_is_refused_with_a_clear_message(tmp_path, vit_state):
    resnet = tmp_path / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.weight": torch.zeros(1000, 512)}, resnet)
    with pytest.raises(CheckpointError, match=r"not a DINOv2 ViT-S/14 state dict.*missing.*unexpected \['conv1.weight'"):
        load_dinov2(resnet)
    vit_b = dict(vit_state, **{"patch_embed.proj.weight": torch.zeros(768, 3, 14, 14)})
    torch.save(vit_b, tmp_path / "vitb.pth")
    with pytest.raises(CheckpointError, match="is a ViT-B"):
        load_dinov2(tmp_path / "vitb.pth")
    wrong = dict(vit_state, pos_embed=torch.zeros(1, 257, 384))
    save_file(wrong, str(tmp_path / "wrong.safetensors"))
    with pytest.raises(CheckpointError, match=r"pos_embed.*\(1, 257, 384\).*\(1, 1370, 384\)"):
        load_dinov2(tmp_path / "wrong.safetensors")
    with pytest.raises(CheckpointError, match="no such file"):
        load_dinov2(tmp_path / "missing.pth")


@pytest.fixture
def wm():
    return PatchWorldModel("tiny-cube").eval()


def batch(cfg, b=3, t=3):
    s = cfg.image_size
    return TensorDict({"pixels": torch.randint(0, 256, (b, t, s, s, 3), dtype=torch.uint8),
                       "action": torch.rand(b, t, 5, 5) * 2 - 1}, [b, t])


def test_patch_tokens_flow_through_the_predictor_and_the_rollout(wm):
    cfg = wm.config
    assert (cfg.num_patches, cfg.token_dim, cfg.has_proprio) == (16, 394, False)
    out = wm(batch(cfg))
    assert out["z_v"].shape == out["pred_z_v"].shape == (3, 3, 16, 384)
    assert out["z_a"].shape == (3, 3, 10)
    with torch.no_grad():
        z_v, z_p = wm.encode_obs(out["pixels"][:1])
        pred, pred_p = wm.rollout(z_v, z_p, wm.encode_action_raw(torch.rand(4, 2 + 5, 5, 5)), horizon=5)
    assert z_p is None and pred_p is None and pred.shape == (4, 5, 16, 384)


def test_sandwich_at_init_equals_the_frozen_patch_model(wm):
    arm = make_arm("sandwich", wm)
    assert arm.num_trainable == 99_310
    td = batch(wm.config)
    ref, out = wm(td.clone()), arm.model(td.clone())
    assert (ref["pred_z_v"] - out["pred_z_v"]).pow(2).mean().sqrt() < 1e-3
    with torch.no_grad():
        za = wm.encode_action_raw(torch.rand(4, 7, 5, 5))
        rv, _ = wm.rollout(wm.encode_obs(td["pixels"][:1])[0], None, za, horizon=5)
        av, _ = arm.model.rollout(arm.model.encode_obs(td["pixels"][:1])[0], None, za, horizon=5)
    assert (rv - av).pow(2).mean().sqrt() < 1e-3


def test_no_projection_head_so_adajepa_arms_change_predictor_weights_only(wm):
    p = wm.predictor
    count = lambda m: sum(x.numel() for x in m.parameters())  # noqa: E731
    assert make_arm("predlast", wm).num_trainable == count(p.blocks[-1]) + count(p.norm)
    assert make_arm("predfirst", wm).num_trainable == count(p.blocks[0])


@pytest.mark.parametrize("arm_name", ARMS)
def test_the_patch_model_plans_one_cycle_with_every_arm(wm, arm_name):
    from sandwich_rl import TestTimeAdapter

    arm = make_arm(arm_name, wm)
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=2)
    frame = lambda: torch.randint(0, 256, (16, 16, 3), dtype=torch.uint8)  # noqa: E731
    td = TensorDict({"pixels": frame(), "goal_pixels": frame()}, [])
    action = planner(td)["action"]
    assert action.shape == (5, 5) and action.abs().max() <= 1
    adapter = TestTimeAdapter(arm)
    adapter.observe(TensorDict(pixels=frame()), action, TensorDict(pixels=frame()))
    assert math.isfinite(adapter.step())


def test_checkpoint_round_trip_through_the_jepa_loader(tmp_path, wm):
    wm.save(tmp_path / "ckpt")
    loaded = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")
    assert isinstance(loaded, PatchWorldModel) and loaded.config == wm.config
    td = batch(wm.config)
    torch.testing.assert_close(loaded(td.clone())["pred_z_v"], wm(td.clone())["pred_z_v"])


def test_configs_check_the_patch_count():
    with pytest.raises(ValueError, match="gives 16 patches, but num_patches is 4"):
        WorldModelConfig.preset("tiny-cube", num_patches=4)
    with pytest.raises(ValueError, match="PatchWorldModel"):
        JEPAWorldModel("tiny-cube")
    with pytest.raises(ValueError, match="no proprio"):
        PatchWorldModel(WorldModelConfig.preset("tiny-cube", proprio_in=4))
    assert WorldModelConfig.preset("paper-cube").num_patches == 256
    assert isinstance(PatchWorldModel("tiny-cube").image_encoder, nn.Module)


@pytest.mark.parametrize("dynamics", ["transformer", "mlp"])
def test_an_object_token_follows_the_cells_and_the_rollout_carries_it(dynamics):
    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("tiny-cube", object_dims=10, object_scale=3.0, object_dynamics=dynamics,
                                  object_dynamics_width=16)
    wm = PatchWorldModel(cfg).eval()
    assert cfg.frame_tokens == 17
    with torch.no_grad():
        out = wm(batch(cfg))
        assert out["z_v"].shape == out["pred_z_v"].shape == (3, 3, 17, 384)
        for z in (out["z_v"], out["pred_z_v"]):  # the object token is its block: the rest is zero
            assert (z[..., -1, :-10] == 0).all() and z[..., -1, -10:].abs().sum() > 0
        assert torch.allclose(wm.object_block(out["z_v"]), out["z_v"][..., -1, -10:] / 3.0)
        # the cached rollout is the predictor applied frame by frame on its own predictions
        z_v, _ = wm.encode_obs(out["pixels"][:1, :1])
        z_a = wm.encode_action_raw(torch.rand(1, 3, 5, 5))
        pred, _ = wm.rollout(z_v, None, z_a, horizon=3)
        frames = z_v
        for t in range(3):
            nxt, _ = wm.predictor(frames, None, z_a[:, : t + 1])
            frames = torch.cat([frames, nxt[:, -1:]], 1)
        torch.testing.assert_close(pred, frames[:, 1:], atol=1e-4, rtol=1e-4)
    if dynamics == "mlp":  # the object token's block comes from the MLP, the cells from the transformer
        with torch.no_grad():
            wm.predictor.object_dynamics.net[-1].weight.zero_()
            wm.predictor.object_dynamics.net[-1].bias.zero_()
            again = wm(batch(cfg))
        torch.testing.assert_close(again["pred_z_v"][..., -1, :], again["z_v"][..., -1, :])


def test_the_object_token_is_refused_where_it_has_no_encoder_head():
    with pytest.raises(ValueError, match="the 'patch' encoder"):
        WorldModelConfig.preset("paper-cube", object_dims=10)  # DINOv2 has no trained head to ground
    assert not WorldModelConfig.preset("tiny-cube").object_token
    assert WorldModelConfig.preset("tiny-cube").frame_tokens == 16


@pytest.mark.parametrize("arm_name", ["frozen", "sandwich", "predlast"])
def test_a_model_with_an_object_token_plans_and_adapts(arm_name):
    from sandwich_rl import TestTimeAdapter

    cfg = WorldModelConfig.preset("tiny-cube", object_dims=7, object_scale=5.0, object_dynamics="mlp",
                                  object_dynamics_width=8)
    arm = make_arm(arm_name, PatchWorldModel(cfg))
    planner = LatentCEMPlanner(arm.model, num_candidates=8, top_k=2, optim_steps=2)
    frame = lambda: torch.randint(0, 256, (16, 16, 3), dtype=torch.uint8)  # noqa: E731
    action = planner(TensorDict({"pixels": frame(), "goal_pixels": frame()}, []))["action"]
    assert action.shape == (5, 5) and action.abs().max() <= 1
    if arm_name != "frozen":
        adapter = TestTimeAdapter(arm)
        adapter.observe(TensorDict(pixels=frame()), action, TensorDict(pixels=frame()))
        assert math.isfinite(adapter.step())
