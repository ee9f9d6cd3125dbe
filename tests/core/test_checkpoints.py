"""The world model beyond its rollout: its stages, its object block and its checkpoint format, byte for byte."""
import hashlib
import json

import pytest
import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict

from sandwich_rl import JEPAWorldModel, WorldModelConfig
from sandwich_rl.world_model import CheckpointError, check_finite, device_of, file_hash


def residuals_for(wm):
    """Sandwich-Residuals sized for ``wm``: the ones ``make_arm("sandwich", wm)`` builds."""
    from sandwich_rl import make_arm

    return make_arm("sandwich", wm).model.residuals


def test_a_module_with_only_buffers_is_on_their_device():
    module = torch.nn.Module()
    module.register_buffer("x", torch.zeros(1, device="meta"))
    assert device_of(module) == torch.device("meta")
    assert device_of(torch.nn.Linear(1, 1).to("meta")) == torch.device("meta")


def test_a_non_finite_input_is_refused_with_its_count_and_shape():
    x = torch.zeros(2, 3)
    x[0, 1], x[1, 2] = float("nan"), float("inf")
    with pytest.raises(ValueError) as refused:
        check_finite("proprio", x)
    assert str(refused.value) == "proprio holds 2 non-finite value(s) (NaN or inf) in a tensor of shape (2, 3)"
    check_finite("pixels", torch.zeros(2, dtype=torch.uint8))
    check_finite("proprio", None)
    check_finite("proprio", torch.full((2,), float("nan"), device="meta"))  # nothing to read


def test_the_stages_are_named_in_data_flow_order_with_and_without_residuals():
    wm = JEPAWorldModel("tiny")
    assert wm.stage_names == ("image_encoder", "proprio_encoder", "action_encoder", "predictor")
    adapted = wm.with_residuals(residuals_for(wm))
    assert adapted.stage_names == ("image_encoder", "r_v_in", "proprio_encoder", "action_encoder", "r_a", "predictor",
                                   "r_v_out", "r_p_out")
    assert adapted.image_encoder is wm.image_encoder and adapted.predictor is wm.predictor
    wm.checkpoint_hash = "abc"
    assert wm.with_residuals(None).checkpoint_hash == "abc"
    blind = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0))
    assert blind.stage_names == ("image_encoder", "action_encoder", "predictor") and blind.proprio_encoder is None
    assert "r_p_out" not in blind.with_residuals(residuals_for(blind)).stage_names


def test_the_stages_encode_with_the_residuals_and_refuse_what_they_lack():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    residuals = residuals_for(wm)
    with torch.no_grad():
        for p in residuals.parameters():
            p.normal_(0, 0.1)
    adapted = wm.with_residuals(residuals)
    pixels, proprio = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8), torch.randn(2, 4)
    z_v, z_p = wm.encode_obs(pixels, proprio)
    z_v2, z_p2 = adapted.encode_obs(None, proprio, z_v=z_v)  # encoded beforehand: pixels not read
    torch.testing.assert_close(z_v2, residuals.visual_in(z_v))
    torch.testing.assert_close(z_p2, z_p)
    block = torch.rand(2, 5, 2)
    torch.testing.assert_close(adapted.encode_action(block, z_p), residuals.action_in(wm.encode_action_raw(block), z_p))
    torch.testing.assert_close(wm.encode_action(block, z_p), wm.encode_action_raw(block))
    torch.testing.assert_close(wm.correct_action(z_p[:, :10], None), z_p[:, :10])
    with pytest.raises(ValueError, match="^this world model needs proprio observations$"):
        wm.encode_obs(pixels)
    blind = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0))
    assert blind.encode_obs(pixels)[1] is None
    with pytest.raises(ValueError, match=r"^this world model has no proprio encoder \(proprio_in = 0\)$"):
        blind.decode_proprio(torch.zeros(10))
    with pytest.raises(ValueError, match=r"^this model's latent has no object block \(its config has object_dims = 0\)$"):
        wm.object_block(z_v)
    assert set(wm.pretrained_modules()) == {"image_encoder", "proprio_encoder", "action_encoder", "predictor"}


def test_a_checkpoint_is_a_flat_state_and_the_config_with_its_metadata(tmp_path):
    wm = JEPAWorldModel("tiny")
    wm.save(tmp_path / "ckpt", metadata={"task": "pusht", "steps": 3})
    weights = tmp_path / "ckpt" / "model.safetensors"
    state = load_file(str(weights))
    own = {f"{name}.{k}" for name, m in wm.pretrained_modules().items() for k in m.state_dict()}
    assert set(state) == own and "action_encoder.mean" in state
    payload = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert payload == {"config": wm.config.to_dict(), "metadata": {"task": "pusht", "steps": 3}}
    assert wm.checkpoint_hash == hashlib.sha256(weights.read_bytes()).hexdigest()[:16] == file_hash(weights)
    wm.save(tmp_path / "bare")
    assert json.loads((tmp_path / "bare" / "config.json").read_text())["metadata"] == {}
    loaded = JEPAWorldModel.from_checkpoint(tmp_path / "ckpt", config=wm.config)
    assert not loaded.training and loaded.checkpoint_hash == wm.checkpoint_hash


def test_a_large_file_is_hashed_whole():
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "big.bin"
    data = bytes(range(256)) * (3 * 4096 + 17)  # over 3 MiB: several chunks
    path.write_bytes(data)
    assert file_hash(path) == hashlib.sha256(data).hexdigest()[:16]


def test_checkpoint_refusals_say_which_file_and_what_differs(tmp_path):
    wm = JEPAWorldModel("tiny")
    wm.save(tmp_path / "ckpt")
    (tmp_path / "half").mkdir()
    save_file({"x": torch.zeros(1)}, str(tmp_path / "half" / "model.safetensors"))
    with pytest.raises(CheckpointError) as refused:
        JEPAWorldModel.from_checkpoint(tmp_path / "half")
    assert str(refused.value) == f"{tmp_path / 'half'} is not a checkpoint: expected model.safetensors and config.json in it"
    (tmp_path / "half" / "config.json").write_text(json.dumps({"settings": {}}))
    with pytest.raises(CheckpointError, match=r"config.json does not hold a valid world-model config: 'config'"):
        JEPAWorldModel.from_checkpoint(tmp_path / "half")
    other = WorldModelConfig.preset("tiny", depth=2)
    with pytest.raises(CheckpointError) as refused:
        JEPAWorldModel.from_checkpoint(tmp_path / "ckpt", config=other)
    assert str(refused.value) == (f"checkpoint {tmp_path / 'ckpt'} was made with another config; (expected, stored): "
                                  f"{{'depth': (2, {wm.config.depth})}}")


def test_weights_that_do_not_fit_are_refused_naming_the_first_five_and_the_shapes():
    wm = JEPAWorldModel("tiny")
    state = {f"{n}.{k}": v.clone() for n, m in wm.pretrained_modules().items() for k, v in m.state_dict().items()}
    missing = sorted(state)[:7]
    partial = {k: v for k, v in state.items() if k not in missing}
    partial.update({"extra.a": torch.zeros(1), "extra.b": torch.zeros(1)})
    with pytest.raises(CheckpointError) as refused:
        wm.load_weights(partial, source="w.safetensors")
    assert str(refused.value) == (f"w.safetensors does not match this world model: missing {missing[:5]}..., "
                                  "unexpected ['extra.a', 'extra.b']")
    key = "action_encoder.mean"
    bad = {**state, key: torch.zeros(3)}
    with pytest.raises(CheckpointError) as refused:
        wm.load_weights(bad)
    assert str(refused.value) == f"state dict: parameter {key} has shape (3,), this model expects (10,)"
    assert torch.equal(wm.action_encoder.mean, state[key])  # refused before anything was copied
    state[key] = torch.full((10,), 0.5)
    wm.load_weights(state)
    assert torch.equal(wm.action_encoder.mean, torch.full((10,), 0.5))


def test_the_tensordict_forward_is_the_stages_composed_with_every_residual():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").eval()
    assert wm.checkpoint_hash is None  # a model not saved nor loaded names no checkpoint
    residuals = residuals_for(wm)
    with torch.no_grad():
        for p in residuals.parameters():
            p.normal_(0, 0.1)
    adapted = wm.with_residuals(residuals)
    td = TensorDict({"pixels": torch.randint(0, 256, (2, 3, 16, 16, 3), dtype=torch.uint8),
                     "proprio": torch.randn(2, 3, 4), "action": torch.rand(2, 3, 5, 2)}, [2, 3])
    with torch.no_grad():
        out = adapted(td.clone())
        z_v, z_p = adapted.encode_obs(td["pixels"], td["proprio"])
        z_a = adapted.encode_action(td["action"], z_p)
        pred_v, pred_p = adapted.predict(z_v, z_p, z_a)
    for key, want in (("z_v", z_v), ("z_p", z_p), ("z_a", z_a), ("pred_z_v", pred_v), ("pred_z_p", pred_p)):
        torch.testing.assert_close(out[key], want, msg=key)
    blind = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).eval()
    blind_res = residuals_for(blind)
    with torch.no_grad():
        for p in blind_res.parameters():
            p.normal_(0, 0.1)
    adapted = blind.with_residuals(blind_res)
    out = adapted(td.exclude("proprio"))
    with torch.no_grad():
        z_v, _ = adapted.encode_obs(td["pixels"])
        pred_v, pred_p = adapted.predict(z_v, None, adapted.encode_action(td["action"]))
    assert "pred_z_p" not in out.keys() and pred_p is None
    torch.testing.assert_close(out["pred_z_v"], pred_v)
    torch.testing.assert_close(blind(td.exclude("proprio"))["pred_z_v"], blind.predict(
        blind.encode_obs(td["pixels"])[0], None, blind.encode_action(td["action"]))[0])


def test_a_checkpoint_goes_into_a_new_nested_directory_with_a_sorted_indented_config(tmp_path):
    wm = JEPAWorldModel("tiny")
    path = wm.save(tmp_path / "a" / "b" / "ckpt", metadata={"z": 1, "a": 2})
    assert path == tmp_path / "a" / "b" / "ckpt"
    text = (path / "config.json").read_text()
    assert text == json.dumps({"config": wm.config.to_dict(), "metadata": {"z": 1, "a": 2}}, indent=2, sort_keys=True)


def test_weights_missing_or_unexpected_alone_are_refused_and_five_names_are_not_cut(tmp_path):
    wm = JEPAWorldModel("tiny")
    state = {f"{n}.{k}": v.clone() for n, m in wm.pretrained_modules().items() for k, v in m.state_dict().items()}
    five = sorted(state)[:5]
    with pytest.raises(CheckpointError) as refused:
        wm.load_weights({k: v for k, v in state.items() if k not in five})
    assert str(refused.value) == f"state dict does not match this world model: missing {five}, unexpected []"
    extra = {f"extra.{i}": torch.zeros(1) for i in range(6)}
    with pytest.raises(CheckpointError) as refused:
        wm.load_weights({**state, **extra})
    assert str(refused.value) == ("state dict does not match this world model: missing [], unexpected "
                                  f"{sorted(extra)[:5]}...")
    wm.save(tmp_path / "ckpt")
    weights = tmp_path / "ckpt" / "model.safetensors"
    bad = load_file(str(weights))
    bad["action_encoder.std"] = torch.ones(3)
    save_file(bad, str(weights))
    with pytest.raises(CheckpointError, match=rf"^{weights}: parameter action_encoder.std has shape \(3,\)"):
        JEPAWorldModel.from_checkpoint(tmp_path / "ckpt")  # the file is named


def test_a_patch_model_is_built_and_loaded_for_its_config_and_reads_its_object_token(tmp_path):
    from sandwich_rl import PatchWorldModel

    cfg = WorldModelConfig.preset("tiny-cube", object_dims=3, object_scale=(2.0, 4.0, 8.0))
    assert type(JEPAWorldModel.for_config(cfg)) is PatchWorldModel
    assert type(PatchWorldModel.for_config(cfg)) is PatchWorldModel
    assert type(JEPAWorldModel.for_config(WorldModelConfig.preset("tiny"))) is JEPAWorldModel
    wm = PatchWorldModel(cfg)
    wm.save(tmp_path / "cube")
    assert type(JEPAWorldModel.from_checkpoint(tmp_path / "cube")) is PatchWorldModel
    z_v = torch.zeros(2, 17, cfg.visual_dim)
    z_v[:, -1, -3:] = torch.tensor([2.0, 4.0, 8.0])  # the object token, last of the frame's tokens
    z_v[:, -2, -3:] = 100.0  # a cell's token: not read
    assert wm.object_block(z_v).tolist() == [[1.0, 1.0, 1.0]] * 2
    flat = JEPAWorldModel(WorldModelConfig.preset("tiny", object_dims=2, object_scale=5.0))
    z = torch.arange(float(flat.config.visual_dim)).expand(3, -1)
    torch.testing.assert_close(flat.object_block(z), z[:, -2:] / 5.0)
    assert flat.object_block(z.bfloat16()).dtype == torch.bfloat16


def test_action_statistics_are_stored_in_float32_whatever_they_are_given_in():
    wm = JEPAWorldModel("tiny")
    wm.set_action_statistics(torch.tensor([0.1, -0.2], dtype=torch.float64), [0.5, 0.25])
    mean, std = wm.action_statistics
    assert mean.dtype == std.dtype == torch.float32 and std[:, 1].tolist() == [0.25] * 5
    with pytest.raises(ValueError, match=r"^action must have trailing shape \(5, 2\)"):
        wm.encode_action_raw(torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"^proprio must have trailing shape \(4,\)"):
        wm.encode_obs(torch.zeros(1, 16, 16, 3, dtype=torch.uint8), torch.zeros(1, 3))


def test_an_object_without_parameters_or_buffers_is_on_the_cpu():
    class Stand:  # a rollout stand-in: no tensors at all
        pass

    assert device_of(Stand()) == torch.device("cpu") and device_of(torch.nn.ReLU()) == torch.device("cpu")


def test_finite_inputs_pass_and_an_unreadable_weights_file_is_named(tmp_path):
    from sandwich_rl.world_model import read_safetensors

    check_finite("proprio", torch.zeros(3))  # finite floats pass
    bad = tmp_path / "model.safetensors"
    bad.write_bytes(b"\x00\x01")
    with pytest.raises(CheckpointError, match=rf"^{bad} is not a readable safetensors file \(truncated, empty or another format\): "):
        read_safetensors(bad)


def test_six_missing_names_are_cut_and_five_unexpected_are_not():
    wm = JEPAWorldModel("tiny")
    state = {f"{n}.{k}": v.clone() for n, m in wm.pretrained_modules().items() for k, v in m.state_dict().items()}
    six = sorted(state)[:6]
    extra = {f"extra.{i}": torch.zeros(1) for i in range(5)}
    with pytest.raises(CheckpointError) as refused:
        wm.load_weights({**{k: v for k, v in state.items() if k not in six}, **extra})
    assert str(refused.value) == (f"state dict does not match this world model: missing {six[:5]}..., "
                                  f"unexpected {sorted(extra)}")
