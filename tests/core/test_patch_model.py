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
from tests.core.configs import config_with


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


def test_a_file_that_is_not_a_plain_state_dict_is_refused_naming_why(tmp_path, vit_state):
    from sandwich_rl.patch_model import _read_state_dict

    (tmp_path / "w.npz").write_bytes(b"x")
    with pytest.raises(CheckpointError, match=r"w.npz: expected a .pth, .pt, .bin or .safetensors file$"):
        _read_state_dict(tmp_path / "w.npz")
    torch.save({"model": {"a": torch.zeros(1)}, "epoch": 3}, tmp_path / "wrapped.pt")  # a training checkpoint
    assert set(_read_state_dict(tmp_path / "wrapped.pt")) == {"a"}
    for wrapper in ("state_dict", "teacher"):
        torch.save({wrapper: {"b": torch.ones(1)}}, tmp_path / f"{wrapper}.pt")
        assert set(_read_state_dict(tmp_path / f"{wrapper}.pt")) == {"b"}
    torch.save({"model": {"a": torch.zeros(1)}, "1": 1, "2": 2, "3": 3}, tmp_path / "big.pt")  # not a wrapper
    with pytest.raises(CheckpointError, match=r"big.pt does not hold a state dict of tensors$"):
        _read_state_dict(tmp_path / "big.pt")
    torch.save([torch.zeros(1)], tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="does not hold a state dict of tensors"):
        _read_state_dict(tmp_path / "list.pt")
    (tmp_path / "junk.pth").write_bytes(b"not a pickle")
    with pytest.raises(CheckpointError, match=r"junk.pth is not a plain torch state dict: "):
        _read_state_dict(tmp_path / "junk.pth")


def test_a_vit_state_is_checked_for_width_names_counts_and_shapes_word_for_word(vit_state):
    from sandwich_rl.patch_model import _check_vit_state

    own = DINOv2ViT(depth=12).state_dict()
    state = {k: v for k, v in vit_state.items()}
    _check_vit_state(state, own, "f")  # the mask token is ignored
    with pytest.raises(CheckpointError) as refused:
        _check_vit_state({**state, "patch_embed.proj.weight": torch.zeros(1024, 3, 14, 14)}, own, "f")
    assert str(refused.value) == "f is a ViT-L (patch_embed.proj.weight (1024, 3, 14, 14)), not the ViT-S/14 (width 384) this encoder is"
    with pytest.raises(CheckpointError, match=r"^f is a width 100 \(patch_embed"):
        _check_vit_state({**state, "patch_embed.proj.weight": torch.zeros(100, 3, 14, 14)}, own, "f")
    gone = sorted(own)[:6]
    extra = {f"extra.{i}": torch.zeros(1) for i in range(2)}
    with pytest.raises(CheckpointError) as refused:
        _check_vit_state({**{k: v for k, v in state.items() if k not in gone}, **extra}, own, "f")
    assert str(refused.value) == ("f is not a DINOv2 ViT-S/14 state dict (torch-hub or Hugging Face Dinov2Model names, "
                                  f"no registers): missing {gone[:5]}... (6), unexpected ['extra.0', 'extra.1'] (2)")
    with pytest.raises(CheckpointError) as refused:
        _check_vit_state({**state, "norm.bias": torch.zeros(3)}, own, "f")
    assert str(refused.value) == "f: wrong shapes (key, file, expected): [('norm.bias', (3,), (384,))] (1)"


def test_hugging_face_names_become_torch_hub_names_and_an_incomplete_qkv_is_left_to_the_check():
    from sandwich_rl.patch_model import _hf_to_hub

    q, k, v = (torch.full((2, 4), float(i)) for i in range(3))
    out = _hf_to_hub({"dinov2.encoder.layer.3.attention.attention.query.weight": q,
                      "encoder.layer.3.attention.attention.key.weight": k,
                      "encoder.layer.3.attention.attention.value.weight": v,
                      "encoder.layer.0.attention.attention.query.bias": q[0],  # its key and value missing
                      "encoder.layer.1.norm1.weight": q[0], "encoder.layer.1.layer_scale2.lambda1": k[0],
                      "encoder.layer.2.mlp.fc1.bias": v[0], "encoder.layer.2.something.else": v[0],
                      "embeddings.position_embeddings": q, "layernorm.bias": k[0], "pooler.dense.weight": v})
    assert torch.equal(out["blocks.3.attn.qkv.weight"], torch.cat([q, k, v]))
    assert "encoder.layer.0.attention.attention.query.bias" in out and "blocks.0.attn.qkv.bias" not in out
    assert torch.equal(out["blocks.1.norm1.weight"], q[0]) and torch.equal(out["blocks.1.ls2.gamma"], k[0])
    assert torch.equal(out["blocks.2.mlp.fc1.bias"], v[0]) and "encoder.layer.2.something.else" in out
    assert torch.equal(out["pos_embed"], q) and torch.equal(out["norm.bias"], k[0]) and "pooler.dense.weight" in out


def test_the_vit_resizes_its_position_embedding_and_runs_pre_norm_blocks_with_layer_scale():
    import torch.nn.functional as F

    torch.manual_seed(0)
    vit = DINOv2ViT(depth=1, pos_grid=4).eval()
    assert vit.position_embedding(4, 4) is vit.pos_embed
    resized = vit.position_embedding(2, 3)
    assert resized.shape == (1, 1 + 6, 384) and torch.equal(resized[:, :1], vit.pos_embed[:, :1])
    grid = vit.pos_embed[:, 1:].reshape(1, 4, 4, 384).permute(0, 3, 1, 2)
    want = F.interpolate(grid, size=(2, 3), mode="bicubic", align_corners=False).permute(0, 2, 3, 1).reshape(1, 6, 384)
    torch.testing.assert_close(resized[:, 1:], want)
    block = vit.blocks[0]
    with torch.no_grad():
        block.ls1.gamma.fill_(0.5)
        block.ls2.gamma.fill_(2.0)
    x = torch.randn(2, 5, 384)
    h = x + 0.5 * block.attn(block.norm1(x))
    torch.testing.assert_close(block(x), h + 2.0 * block.mlp(block.norm2(h)))
    assert block.norm1.eps == 1e-6 and vit.norm.eps == 1e-6 and block.mlp.fc1.out_features == 4 * 384
    assert torch.allclose(DINOv2ViT(depth=1).blocks[0].ls1.gamma, torch.full((384,), 1e-5))
    q, k, v = block.attn.qkv(x).reshape(2, 5, 3, 6, 64).permute(2, 0, 3, 1, 4)
    attn = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(2, 5, 384)
    torch.testing.assert_close(block.attn(x), block.attn.proj(attn))
    pixels = torch.randn(1, 3, 28, 42)
    tok = vit.patch_embed(pixels)
    assert tok.shape == (1, 6, 384)
    torch.testing.assert_close(tok[0, 4], vit.patch_embed.proj(pixels)[0, :, 1, 1])  # row-major cells
    seq = torch.cat([vit.cls_token, tok], 1) + vit.position_embedding(2, 3)
    torch.testing.assert_close(vit(pixels), vit.norm(vit.blocks[0](seq))[:, 1:])


def test_the_patch_encoders_normalise_their_frames_as_their_weights_were_trained():
    from sandwich_rl.patch_model import IMAGENET_MEAN, IMAGENET_STD, ConvPatchEncoder, DINOv2Encoder

    torch.manual_seed(0)
    cfg = WorldModelConfig.preset("paper-cube", depth=1)
    enc = DINOv2Encoder(cfg)
    assert "mean" not in enc.state_dict() and not any(p.requires_grad for p in enc.parameters())
    frames = torch.randint(0, 256, (2, 28, 28, 3), dtype=torch.uint8)
    enc.image_size = 28
    x = frames.float().permute(0, 3, 1, 2) / 255
    want = enc.vit((x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
    torch.testing.assert_close(enc(frames), want)
    with pytest.raises(ValueError, match=r"^DINOv2 ViT-S/14 tokens are 384-d, config.visual_dim is 64$"):
        DINOv2Encoder(config_with(cfg, visual_dim=64))
    small = WorldModelConfig.preset("tiny-cube")
    conv = ConvPatchEncoder(small).eval()
    frames = torch.randint(0, 256, (3, 2, 16, 16, 3), dtype=torch.uint8)
    x = frames.reshape(6, 16, 16, 3).float().permute(0, 3, 1, 2) / 255
    h = conv.backbone(x * 2 - 1)
    want = conv.norm(conv.proj(h.flatten(2).transpose(1, 2)))
    torch.testing.assert_close(conv(frames), want.reshape(3, 2, 16, 384))
    assert conv.object_token is None


def test_a_patch_model_refuses_proprio_other_encoders_and_dinov2_weights_it_cannot_hold(tmp_path):
    with pytest.raises(ValueError, match=r"^a patch-token world model has no proprio input: set proprio_in=0$"):
        PatchWorldModel._build_parts(config_with(WorldModelConfig.preset("tiny-cube"), proprio_in=4))
    with pytest.raises(ValueError, match=r"^PatchWorldModel needs encoder 'dinov2' or 'patch', got 'resnet'$"):
        PatchWorldModel._build_parts(config_with(WorldModelConfig.preset("tiny-cube"), encoder="resnet"))
    with pytest.raises(ValueError, match=r"^this model's encoder is 'patch', not 'dinov2'$"):
        PatchWorldModel("tiny-cube").load_dinov2(tmp_path / "x.pth")


def test_both_layer_norms_of_a_vit_block_use_dinov2s_eps_on_small_features():
    import torch.nn.functional as F

    block = DINOv2ViT(depth=1).blocks[0].eval()
    with torch.no_grad():
        block.ls2.gamma.fill_(1.0)  # ls1 keeps its 1e-5: the MLP's input stays the small x
    x = 1e-3 * torch.randn(2, 5, 384)  # variance 1e-6, where eps 1e-6 and 1e-5 normalise differently
    ln = lambda norm, t: F.layer_norm(t, (384,), norm.weight, norm.bias, eps=1e-6)  # noqa: E731
    h = x + block.ls1(block.attn(ln(block.norm1, x)))
    torch.testing.assert_close(block(x), h + block.mlp(ln(block.norm2, h)))


def test_an_unloaded_vit_starts_at_dinov2s_init_scales():
    vit = DINOv2ViT(depth=1)
    assert 0.5e-6 < vit.cls_token.std() < 2e-6 and 0.015 < vit.pos_embed.std() < 0.025


def test_keys_the_hugging_face_renaming_does_not_know_keep_their_values():
    from sandwich_rl.patch_model import _hf_to_hub

    pooler, other = torch.full((2, 2), 3.0), torch.arange(3.0)
    out = _hf_to_hub({"encoder.layer.0.norm1.weight": torch.ones(4), "pooler.dense.weight": pooler,
                      "encoder.layer.2.something.else": other})
    assert torch.equal(out["pooler.dense.weight"], pooler) and torch.equal(out["encoder.layer.2.something.else"], other)


def test_a_state_dict_saved_on_a_gpu_loads_onto_the_cpu(tmp_path, monkeypatch):
    import torch.serialization as ser
    from sandwich_rl.patch_model import _read_state_dict

    with monkeypatch.context() as m:  # tag every storage as CUDA's, as torch.save does on a GPU
        m.setattr(ser, "_package_registry", [(0, lambda storage: "cuda:0", lambda storage, location: None),
                                             *ser._package_registry])
        torch.save({"a": torch.arange(3.0)}, tmp_path / "gpu.pt")
    state = _read_state_dict(tmp_path / "gpu.pt")
    assert state["a"].device.type == "cpu" and torch.equal(state["a"], torch.arange(3.0))


class _MakesADirectory:
    """Unpickles by calling ``os.makedirs(path)``: the code a full pickle load would run."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        import os

        return os.makedirs, (self.path,)


@pytest.mark.parametrize("force_no_weights_only", [False, True])
def test_a_file_whose_pickle_would_run_code_is_refused_without_running_it(tmp_path, monkeypatch, force_no_weights_only):
    from sandwich_rl.patch_model import _read_state_dict

    if force_no_weights_only:  # torch's switch for loads that do not ask for weights_only themselves
        monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    torch.save({"a": torch.zeros(1), "b": _MakesADirectory(tmp_path / "ran")}, tmp_path / "code.pth")
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(tmp_path / 'code.pth'))} is not a plain torch state dict: "):
        _read_state_dict(tmp_path / "code.pth")
    assert not (tmp_path / "ran").exists()


def test_a_training_checkpoint_of_three_entries_is_unwrapped(tmp_path):
    from sandwich_rl.patch_model import _read_state_dict

    torch.save({"model": {"a": torch.zeros(1)}, "epoch": 3, "optimizer": {"lr": 0.1}}, tmp_path / "ckpt.pt")
    assert set(_read_state_dict(tmp_path / "ckpt.pt")) == {"a"}


NOT_A_VIT_S = "is not a DINOv2 ViT-S/14 state dict (torch-hub or Hugging Face Dinov2Model names, no registers): missing"


def refusal(state: dict, path) -> str:
    """The message ``load_dinov2`` refuses ``state``, saved at ``path``, with (into a one-block ViT)."""
    torch.save(state, path)
    with pytest.raises(CheckpointError) as refused:
        load_dinov2(path, DINOv2ViT(depth=1))
    return str(refused.value)


def test_dinov2s_own_teacher_checkpoint_loads_its_backbone_and_drops_its_heads(tmp_path):
    torch.manual_seed(2)
    state = DINOv2ViT(depth=1).state_dict()
    teacher = {**{f"backbone.{k}": v for k, v in state.items()}, "backbone.mask_token": torch.zeros(1, 384),
               "dino_head.mlp.0.weight": torch.ones(8, 384), "ibot_head.last_layer.weight_g": torch.ones(8, 1)}
    torch.save({"teacher": teacher}, tmp_path / "teacher_checkpoint.pth")
    vit = load_dinov2(tmp_path / "teacher_checkpoint.pth", DINOv2ViT(depth=1))
    for key, value in vit.state_dict().items():
        assert torch.equal(value, state[key]), key
    path = tmp_path / "half.pth"  # a backbone prefix on some names only is not a training checkpoint
    assert refusal({**state, "backbone.extra": torch.zeros(1)}, path) == (
        f"{path} {NOT_A_VIT_S} [] (0), unexpected ['backbone.extra'] (1)")


def test_a_vit_s_with_registers_or_without_its_last_norm_is_refused_naming_the_file(tmp_path):
    state = DINOv2ViT(depth=1).state_dict()
    path = tmp_path / "dinov2_vits14_reg.pth"
    assert refusal({**state, "register_tokens": torch.zeros(1, 4, 384)}, path) == (
        f"{path} {NOT_A_VIT_S} [] (0), unexpected ['register_tokens'] (1)")
    path = tmp_path / "no_norm.pth"
    assert refusal({k: v for k, v in state.items() if not k.startswith("norm.")}, path) == (
        f"{path} {NOT_A_VIT_S} ['norm.bias', 'norm.weight'] (2), unexpected [] (0)")


def test_a_refusal_lists_five_keys_and_marks_more_with_an_ellipsis():
    from sandwich_rl.patch_model import _check_vit_state

    own = DINOv2ViT(depth=1).state_dict()
    first = "['blocks.0.attn.proj.bias', 'blocks.0.attn.proj.weight', 'blocks.0.attn.qkv.bias', 'blocks.0.attn.qkv.weight', 'blocks.0.ls1.gamma']"
    extras = "['extra.0', 'extra.1', 'extra.2', 'extra.3', 'extra.4']"
    for n, more in ((5, ""), (6, "...")):
        gone = sorted(own)[:n]
        state = {**{k: v for k, v in own.items() if k not in gone}, **{f"extra.{i}": torch.zeros(1) for i in range(n)}}
        with pytest.raises(CheckpointError) as refused:
            _check_vit_state(state, own, "f")
        assert str(refused.value) == ("f is not a DINOv2 ViT-S/14 state dict (torch-hub or Hugging Face Dinov2Model "
                                      f"names, no registers): missing {first}{more} ({n}), unexpected {extras}{more} ({n})")
    with pytest.raises(CheckpointError) as refused:  # an MLP of ratio 2: 3 wrong shapes a block
        _check_vit_state(DINOv2ViT(depth=2, mlp_ratio=2).state_dict(), DINOv2ViT(depth=2).state_dict(), "f")
    assert str(refused.value) == (
        "f: wrong shapes (key, file, expected): [('blocks.0.mlp.fc1.weight', (768, 384), (1536, 384)), "
        "('blocks.0.mlp.fc1.bias', (768,), (1536,)), ('blocks.0.mlp.fc2.weight', (384, 768), (384, 1536)), "
        "('blocks.1.mlp.fc1.weight', (768, 384), (1536, 384)), ('blocks.1.mlp.fc1.bias', (768,), (1536,))]... (6)")
    own = DINOv2ViT(depth=1).state_dict()
    five = sorted(own)[:5]  # exactly five wrong: all listed, no ellipsis
    with pytest.raises(CheckpointError) as refused:
        _check_vit_state({k: torch.zeros(7) if k in five else v for k, v in own.items()}, own, "f")
    assert str(refused.value).endswith("] (5)") and "..." not in str(refused.value)


def test_hugging_face_weights_under_a_dinov2_prefix_load(tmp_path):
    torch.manual_seed(1)
    state = DINOv2ViT(depth=1).state_dict()
    torch.save({f"dinov2.{k}": v for k, v in hf_names(state).items()}, tmp_path / "classifier.bin")
    vit = load_dinov2(tmp_path / "classifier.bin", DINOv2ViT(depth=1))
    for key, value in vit.state_dict().items():
        assert torch.equal(value, state[key]), key


def test_a_partial_hugging_face_file_is_refused_in_torch_hub_names(tmp_path):
    hf = hf_names(DINOv2ViT(depth=1).state_dict())
    path = tmp_path / "embeddings.pth"
    assert refusal({k: v for k, v in hf.items() if not k.startswith("encoder.layer.")}, path) == (
        f"{path} {NOT_A_VIT_S} ['blocks.0.attn.proj.bias', 'blocks.0.attn.proj.weight', 'blocks.0.attn.qkv.bias', "
        "'blocks.0.attn.qkv.weight', 'blocks.0.ls1.gamma']... (14), unexpected [] (0)")
    path = tmp_path / "layers.pth"
    assert refusal({k: v for k, v in hf.items() if not k.startswith("embeddings.")}, path) == (
        f"{path} {NOT_A_VIT_S} ['cls_token', 'patch_embed.proj.bias', 'patch_embed.proj.weight', 'pos_embed'] (4), "
        "unexpected [] (0)")


def test_weights_load_into_the_vit_given_and_into_a_patch_models_encoder(tmp_path, vit_state):
    shifted = {k: v + 1 for k, v in vit_state.items()}  # unlike any seeded random init
    torch.save(shifted, tmp_path / "dinov2.pth")
    vit = DINOv2ViT()
    assert load_dinov2(tmp_path / "dinov2.pth", vit) is vit
    wm = PatchWorldModel(WorldModelConfig.preset("paper-cube", depth=1))
    assert wm.load_dinov2(tmp_path / "dinov2.pth") is wm
    for model in (vit, wm.image_encoder.vit):
        for key, value in model.state_dict().items():
            assert torch.equal(value, shifted[key]), key


def test_a_dinov2_encoder_saves_the_vit_weights_only():
    from sandwich_rl.patch_model import DINOv2Encoder

    enc = DINOv2Encoder(WorldModelConfig.preset("paper-cube"))
    assert set(enc.state_dict()) == {f"vit.{k}" for k in DINOv2ViT(depth=12).state_dict()}  # no ImageNet mean or std


def test_the_cpu_default_conv_encoder_widens_its_stages_and_heads_the_object_token_with_a_gelu_mlp():
    import torch.nn.functional as F
    from sandwich_rl.patch_model import ConvPatchEncoder

    cfg = WorldModelConfig.preset("cpu-cube", object_dims=10, object_scale=3.0)
    assert cfg.encoder_channels == (32, 64, 128, 256)
    enc = ConvPatchEncoder(cfg).eval()
    frames = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    with torch.no_grad():
        tokens = enc(frames)
        h = enc.backbone(frames.permute(0, 3, 1, 2).float() / 255 * 2 - 1)  # (2, 256, 4, 4)
        first, last = (m for m in enc.object_token.mlp if isinstance(m, nn.Linear))
        obj = 3.0 * last(F.gelu(first(h.flatten(1))))
    assert tokens.shape == (2, 17, 384)
    torch.testing.assert_close(tokens[:, :16], enc.norm(enc.proj(h.flatten(2).transpose(1, 2))))
    torch.testing.assert_close(tokens[:, 16, -10:], obj)


def test_a_wrong_action_shape_is_refused_naming_the_action(wm):
    with pytest.raises(ValueError, match=r"^action must have trailing shape \(5, 5\), got tensor of shape \(2, 3, 5, 4\)$"):
        wm.encode_action_raw(torch.zeros(2, 3, 5, 4))
