import json
from pathlib import Path

import pytest
import torch

from sandwich_rl import JEPAWorldModel, WorldModelConfig
from sandwich_rl.networks import Predictor
from sandwich_rl.pretraining import mlp_dynamics_loss

from tests.recipes.test_pretrain import TINY, data, killed_after_first_checkpoint, run  # noqa: F401  (data: the fixture)

GROUNDED = json.dumps({**json.loads(TINY), "object_dims": 4, "object_scale": 5.0, "object_dynamics": "mlp"})


@pytest.fixture(scope="module")
def source(tmp_path_factory, data):  # noqa: F811
    out = tmp_path_factory.mktemp("source")
    mp = pytest.MonkeyPatch()
    run(mp, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", GROUNDED, "--object-weight", "10",
        "--steps", "2", "--batch-size", "4", "--val-windows", "4", "--threads", "1", "--autocast", "none",
        "--run-dir", out / "run", "--out", out / "ckpt")
    mp.undo()
    return out / "ckpt"


def fit(monkeypatch, source, data, run_dir, out, *extra, steps=40):  # noqa: F811
    run(monkeypatch, "fit_dynamics.py", "--checkpoint", source, "--data", data, "--steps", steps, "--batch-size", "64",
        "--val-every", "10", "--ckpt-every", "10", "--run-dir", run_dir, "--out", out, *extra)


def test_the_loss_is_what_the_predictor_rolls_out():
    cfg = WorldModelConfig.preset("tiny", object_dims=3, object_scale=4.0, object_dynamics="mlp+proprio")
    pred = Predictor(cfg).eval()
    z_v, z_p, z_a = torch.randn(5, 1, cfg.visual_dim), torch.randn(5, 1, cfg.proprio_dim), torch.randn(5, 1, cfg.action_dim)
    with torch.no_grad():
        next_v, next_p = pred(z_v, z_p, z_a)
        obj = z_v[:, 0, -3:]
        exact, _ = mlp_dynamics_loss(pred, obj, z_p[:, 0], z_a[:, 0], next_v[:, 0, -3:], next_p[:, 0])
        off, parts = mlp_dynamics_loss(pred, obj, z_p[:, 0], z_a[:, 0], next_v[:, 0, -3:] + 4.0, next_p[:, 0] + 1.0)
    assert exact.item() < 1e-10  # the readout's own predictions cost nothing
    assert parts == pytest.approx({"object": 1.0, "proprio": 1.0})  # the block's error in its grounded units
    with pytest.raises(ValueError, match="no MLP dynamics to fit"):
        mlp_dynamics_loss(Predictor(WorldModelConfig.preset("tiny")), obj, z_p[:, 0], z_a[:, 0], obj, z_p[:, 0])


def test_fitting_changes_the_mlps_alone_and_lowers_their_loss(monkeypatch, tmp_path, source, data):  # noqa: F811
    fit(monkeypatch, source, data, tmp_path / "run", tmp_path / "out", "--proprio")
    before, after = JEPAWorldModel.from_checkpoint(source), JEPAWorldModel.from_checkpoint(tmp_path / "out")
    assert after.config.object_dynamics == "mlp+proprio"
    for name in ("image_encoder", "proprio_encoder", "action_encoder"):
        for (key, a), b in zip(getattr(before, name).state_dict().items(), getattr(after, name).state_dict().values()):
            assert torch.equal(a, b), (name, key)
    old, new = before.predictor.state_dict(), after.predictor.state_dict()
    assert all(torch.equal(v, new[k]) for k, v in old.items() if "dynamics" not in k)  # the transformer, unchanged
    assert not torch.equal(old["object_dynamics.net.0.weight"], new["object_dynamics.net.0.weight"])
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    val = [r for r in rows if "val_object" in r]  # every --val-every steps, on the held-out split
    assert [r["step"] for r in val] == [10, 20, 30, 40]
    assert val[-1]["val_object"] < val[0]["val_object"] and val[-1]["val_proprio"] < val[0]["val_proprio"]
    meta = json.loads((tmp_path / "out" / "config.json").read_text())["metadata"]["dynamics_fit"]
    assert meta["source_hash"] == before.checkpoint_hash and meta["fresh"] == ["proprio_dynamics"]
    assert meta["recipe"].startswith("recipes/fit_dynamics.py --checkpoint")
    assert (tmp_path / "out" / "goal_trajectories.npz").is_file()


def test_a_killed_fit_resumes_to_the_uninterrupted_result(monkeypatch, tmp_path, source, data):  # noqa: F811
    fit(monkeypatch, source, data, tmp_path / "whole", tmp_path / "a", steps=20)
    killed_after_first_checkpoint(monkeypatch, lambda: fit(monkeypatch, source, data, tmp_path / "part",
                                                           tmp_path / "b", steps=20))
    fit(monkeypatch, source, data, tmp_path / "part", tmp_path / "b", steps=20)
    a, b = (JEPAWorldModel.from_checkpoint(tmp_path / d) for d in ("a", "b"))
    assert a.checkpoint_hash == b.checkpoint_hash


def test_bad_input_is_refused_naming_it(monkeypatch, tmp_path, source, data):  # noqa: F811
    plain = tmp_path / "plain"
    run(monkeypatch, "pretrain.py", "--data", data, "--preset", "cpu-push", "--config-override", TINY, "--steps", "1",
        "--batch-size", "4", "--val-windows", "4", "--threads", "1", "--run-dir", tmp_path / "r", "--out", plain)
    with pytest.raises(SystemExit, match="no object block"):
        fit(monkeypatch, plain, data, tmp_path / "run0", tmp_path / "o0")
    with pytest.raises(SystemExit, match="not a checkpoint"):
        fit(monkeypatch, data, data, tmp_path / "run1", tmp_path / "o1")
    with pytest.raises(SystemExit, match="no such collection"):
        fit(monkeypatch, source, tmp_path / "nowhere", tmp_path / "run2", tmp_path / "o2")
    fit(monkeypatch, source, data, tmp_path / "run3", tmp_path / "o3", steps=10)
    with pytest.raises(SystemExit, match=r"other arguments .*--steps 10 \(now 11\)"):
        fit(monkeypatch, source, data, tmp_path / "run3", tmp_path / "o3", steps=11)
    maze = Path(tmp_path / "maze")
    maze.mkdir()
    (maze / "collect_progress.json").write_text(json.dumps({"config": {"task": "medium_maze", "image_size": 16}}))
    with pytest.raises(SystemExit, match="task 'medium_maze', not 'pusht'"):
        run(monkeypatch, "fit_dynamics.py", "--checkpoint", source, "--data", data, maze, "--run-dir", tmp_path / "run4",
            "--out", tmp_path / "o4")


def test_an_object_target_fits_the_mlp_on_the_state_features_not_the_readings(monkeypatch, tmp_path, source, data):  # noqa: F811
    import importlib

    from envs.push import object_features
    from sandwich_rl.data import load_buffer, read_rows

    fit_dynamics = importlib.import_module("recipes.fit_dynamics")
    model = JEPAWorldModel.from_checkpoint(source)
    rows = read_rows(load_buffer(data), ["state", "action_valid", "episode"])
    exact = fit_dynamics.encode_transitions(model, data, target=object_features)
    ok = rows["action_valid"][:-1].reshape(-1) & (rows["episode"][:-1] == rows["episode"][1:]).reshape(-1)
    features = object_features(rows["state"]).float() * 5.0  # the block as z_v holds it: times its scale
    torch.testing.assert_close(exact["obj"], features[:-1][ok])
    torch.testing.assert_close(exact["next_obj"], features[1:][ok])
    read = fit_dynamics.encode_transitions(model, data)  # the encoder's readings of the same rows
    assert read["obj"].shape == exact["obj"].shape and not torch.allclose(read["obj"], exact["obj"])
    torch.testing.assert_close(read["z_a"], exact["z_a"])

    fit(monkeypatch, source, data, tmp_path / "run", tmp_path / "out", "--object-target", "envs.push:object_features")
    meta = json.loads((tmp_path / "out" / "config.json").read_text())["metadata"]["dynamics_fit"]
    assert meta["object_target"] == "envs.push:object_features"
    assert sorted(p.name for p in (tmp_path / "run" / "latents").iterdir()) == sorted(  # apart from the readings'
        f"{model.checkpoint_hash}_{str(d).strip('/').replace('/', '_')}_state_envs.push.object_features.pt"
        for d in (data, data / "heldout"))
    with pytest.raises(SystemExit, match="--object-target 'envs.push:nothing'"):
        fit(monkeypatch, source, data, tmp_path / "run2", tmp_path / "o2", "--object-target", "envs.push:nothing")
