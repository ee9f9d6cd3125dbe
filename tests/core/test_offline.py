import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

from sandwich_rl import JEPAWorldModel, TestTimeAdapter, make_arm
from sandwich_rl.adapter import latent_prediction_errors
from sandwich_rl.arms import Arm
from sandwich_rl.data import load_buffer, window_frames
from envs.benchmark import run_cell
from sandwich_rl.evaluation import EVAL_PRESETS, RecordStore
from sandwich_rl.offline import (
    fit_arm,
    load_arm_parameters,
    read_provenance,
    save_arm_parameters,
    score_arm,
    split_trajectories,
)
from sandwich_rl.pretraining import pretraining_loss

ROOT = Path(__file__).resolve().parents[2]
NOMINAL_GAIN = 1.5


def trajectories(n_traj: int, rows: int, gain: float, seed: int) -> TensorDict:
    """A blob on a 16 px frame moved by ``gain`` x the mean of each action block: the rows of
    ``n_traj`` trajectories in the collection format, flattened ``(n_traj * rows,)``."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(n_traj, 2, generator=g) * 8 + 4  # (N, 2) pixels
    actions = torch.rand(n_traj, rows, 5, 2, generator=g) * 2 - 1  # (N, T, 5, 2)
    pixels = torch.zeros(n_traj, rows, 16, 16, 3, dtype=torch.uint8)
    proprio = torch.zeros(n_traj, rows, 4)
    yy, xx = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    for t in range(rows):
        d2 = (yy - pos[:, None, None, 0]) ** 2 + (xx - pos[:, None, None, 1]) ** 2  # (N, 16, 16)
        pixels[:, t] = (255 * torch.exp(-d2 / 4)).to(torch.uint8)[..., None].expand(-1, -1, -1, 3)
        velocity = gain * actions[:, t].mean(1)
        proprio[:, t] = torch.cat([pos / 16, velocity], -1)
        pos = (pos + velocity).clamp(1, 14)
    td = TensorDict(
        pixels=pixels, proprio=proprio, action=actions,
        episode=torch.arange(n_traj)[:, None].expand(-1, rows), step=torch.arange(rows).expand(n_traj, -1),
        batch_size=[n_traj, rows],
    )
    return td.reshape(-1)


def in_memory(rows: TensorDict) -> ReplayBuffer:
    rb = ReplayBuffer(storage=LazyTensorStorage(len(rows)))
    rb.extend(rows)
    return rb


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """The tiny model pretrained (seconds) on the nominal dynamics, saved as a checkpoint."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny")
    data = trajectories(64, 8, NOMINAL_GAIN, seed=0).reshape(64, 8)
    opt = torch.optim.AdamW(wm.parameters(), 3e-3)
    for _ in range(200):
        i, s = torch.randint(0, 64, (32,)), torch.randint(0, 8 - 3, (32,))
        windows = data[i[:, None], s[:, None] + torch.arange(4)]  # (32, K + 1)
        loss, _ = pretraining_loss(wm, windows.select("pixels", "proprio", "action"))
        opt.zero_grad()
        loss.backward()
        opt.step()
    path = tmp_path_factory.mktemp("ckpt") / "medium_maze"
    wm.eval().save(path)
    return path


def frozen_error(wm, rows: TensorDict) -> float:
    """Mean error over every window of 4 frames of 8-row trajectories."""
    traj = rows.reshape(-1, 8).select("pixels", "proprio", "action")
    windows = torch.cat([traj[:, s : s + 4] for s in range(8 - 3)])  # (5 N, 4)
    frames, index = window_frames(windows, 3)
    with torch.no_grad():
        return float(latent_prediction_errors(wm, frames, index).mean())


def test_split_is_by_trajectory_deterministic_and_keeps_validation_fixed():
    episodes = torch.arange(20).repeat_interleave(5)[torch.randperm(100)]  # rows in any order
    a = split_trajectories(episodes, val_fraction=0.25, seed=3)
    assert a == split_trajectories(episodes, val_fraction=0.25, seed=3)
    assert a != split_trajectories(episodes, val_fraction=0.25, seed=4)
    assert len(a.val_episodes) == 5 and set(a.fit_episodes).isdisjoint(a.val_episodes)
    assert (a.fit_transitions, a.val_transitions) == (15 * 4, 5 * 4)
    small = split_trajectories(episodes, val_fraction=0.25, seed=3, max_transitions=10)
    assert small.val_episodes == a.val_episodes
    assert small.fit_transitions == 8 and set(small.fit_episodes) < set(a.fit_episodes)


def test_windows_never_cross_trajectories(pretrained):
    rows = trajectories(6, 6, NOMINAL_GAIN, seed=5)
    rows["step"][(rows["episode"] == 2) & (rows["step"] >= 3)] += 100  # a gap: two runs of 3 rows
    rows = rows[torch.randperm(len(rows))]
    result = fit_arm(make_arm("sandwich", JEPAWorldModel.from_checkpoint(pretrained)), in_memory(rows),
                     epochs=1, batch_size=4, val_fraction=0.34, progress=False)
    # A 6-row trajectory holds 3 windows of K + 1 = 4 frames; runs of 3 rows hold none.
    assert result.num_fit_windows + result.num_val_windows == 5 * 3
    assert len(result.val_errors) == 2 and len(result.train_losses) == 1


def test_offline_fit_lowers_validation_error_on_a_shifted_buffer(pretrained):
    torch.set_num_threads(1)
    wm = JEPAWorldModel.from_checkpoint(pretrained)
    shifted = trajectories(60, 8, 2 * NOMINAL_GAIN, seed=2)  # actions move the blob twice as far
    # The shift is real: the pretrained model predicts shifted transitions much worse.
    assert frozen_error(wm, shifted) > 1.5 * frozen_error(wm, trajectories(60, 8, NOMINAL_GAIN, seed=2))
    arm = make_arm("sandwich", wm)
    result = fit_arm(arm, in_memory(shifted), epochs=6, batch_size=32, val_fraction=0.25, patience=2, seed=0,
                     progress=False)
    assert result.frozen_val_error == pytest.approx(frozen_error(wm, shifted[torch.isin(
        shifted["episode"], torch.tensor(result.split.val_episodes))]), rel=1e-3)
    assert result.final_val_error < 0.96 * result.frozen_val_error  # 0.202 -> 0.190 on this data
    assert result.final_val_error == min(result.val_errors)
    # The arm holds the best epoch's parameters: measuring again gives that error.
    again = fit_arm(arm, in_memory(shifted), epochs=0, val_fraction=0.25, seed=0, progress=False)
    assert again.val_errors == [pytest.approx(result.final_val_error, rel=1e-5)]
    assert wm.residuals is None  # the pretrained model itself is untouched


class Shrunk(torch.nn.Module):
    """A world model whose latent is ``scale`` x another's: encoders scaled, predictor fed the
    unscaled latent and its output scaled, so its predictions are exactly as good."""

    def __init__(self, wm, scale: float):
        super().__init__()
        self.wm, self.scale, self.config, self.checkpoint_hash = wm, scale, wm.config, wm.checkpoint_hash

    def encode_obs(self, pixels, proprio=None):
        z_v, z_p = self.wm.encode_obs(pixels, proprio)
        return self.scale * z_v, self.scale * z_p

    def encode_action_raw(self, action):
        return self.wm.encode_action_raw(action)

    def correct_action(self, z_a, z_p):
        return z_a

    def predict(self, z_v, z_p, z_a, last_only=False):
        pred_v, pred_p = self.wm.predict(z_v / self.scale, z_p / self.scale, z_a, last_only=last_only)
        return self.scale * pred_v, self.scale * pred_p


def test_relative_error_sees_through_a_shrunken_latent(pretrained):
    wm = JEPAWorldModel.from_checkpoint(pretrained)
    rb = in_memory(trajectories(6, 8, 2 * NOMINAL_GAIN, seed=4))
    base = score_arm(make_arm("frozen", wm), rb, range(6))
    shrunk = score_arm(Arm("frozen", Shrunk(wm, 0.25)), rb, range(6))
    assert shrunk["error"] == pytest.approx(base["error"] / 16, rel=1e-4)  # the raw MSE is fooled
    assert shrunk["relative_error"] == pytest.approx(base["relative_error"], rel=1e-4)  # the ratio is not
    assert shrunk["effective_dims"] == pytest.approx(base["effective_dims"], rel=1e-4)
    assert base["error"] == pytest.approx(frozen_error(wm, trajectories(6, 8, 2 * NOMINAL_GAIN, seed=4)), rel=1e-4)
    # fit_arm records the same measures for its validation trajectories.
    result = fit_arm(make_arm("sandwich", wm), rb, epochs=1, batch_size=8, val_fraction=0.34, progress=False)
    at_start = score_arm(make_arm("frozen", wm), rb, result.split.val_episodes)
    assert result.frozen_target_variance == pytest.approx(at_start["target_variance"], rel=1e-3)
    summary = result.summary()
    assert summary["final_relative_error"] == pytest.approx(result.final_val_error / result.final_target_variance)


def test_effective_dims_count_the_directions_the_variance_spreads_over():
    from sandwich_rl.offline import _effective_dims

    g = torch.Generator().manual_seed(0)
    iso = torch.randn(4000, 8, generator=g, dtype=torch.float64)
    assert _effective_dims(iso) == pytest.approx(8, rel=0.05)
    assert _effective_dims(iso[:, :1] * torch.arange(1.0, 9, dtype=torch.float64)) == pytest.approx(1)
    two = torch.cat([iso[:, :2], torch.zeros(4000, 30, dtype=torch.float64)], 1)
    assert _effective_dims(two) == pytest.approx(2, rel=0.05)
    few = two[:10] - two[:10].mean(0)  # F < D: the Gram path gives the covariance's ratio
    eig = torch.linalg.eigvalsh(few.T @ few).clamp(min=0)
    assert _effective_dims(two[:10]) == pytest.approx(float(eig.sum() ** 2 / eig.pow(2).sum()), rel=1e-9)


SNIPPET = """
import sys, torch
torch.set_num_threads(1)
from sandwich_rl import JEPAWorldModel, make_arm
from sandwich_rl.data import load_buffer
from sandwich_rl.offline import fit_arm, save_arm_parameters
ckpt, buffer, out, arm_name = sys.argv[1:]
arm = make_arm(arm_name, JEPAWorldModel.from_checkpoint(ckpt))
result = fit_arm(arm, load_buffer(buffer), epochs=2, batch_size=8, val_fraction=0.25, seed=7, progress=False)
save_arm_parameters(arm, out, {"buffer": buffer, **result.summary()})
"""


@pytest.mark.parametrize("arm_name", ["sandwich", "predlast"])
def test_a_buffer_saved_and_refitted_in_a_fresh_process_gives_the_same_parameters(pretrained, tmp_path, arm_name):
    torch.set_num_threads(1)
    rows = trajectories(8, 6, 2 * NOMINAL_GAIN, seed=4)
    rows = rows[torch.randperm(len(rows))]  # storage order must not matter
    disk = ReplayBuffer(storage=LazyMemmapStorage(len(rows), scratch_dir=tmp_path / "buf" / "storage", existsok=True))
    disk.extend(rows)
    disk.dumps(tmp_path / "buf")  # the collection recipe's format
    load_buffer(tmp_path / "buf")  # readable as a collected buffer
    subprocess.run([sys.executable, "-c", SNIPPET, str(pretrained), str(tmp_path / "buf"), str(tmp_path / "fit"),
                    arm_name], cwd=ROOT, check=True, capture_output=True)

    arm = make_arm(arm_name, JEPAWorldModel.from_checkpoint(pretrained))
    result = fit_arm(arm, in_memory(rows), epochs=2, batch_size=8, val_fraction=0.25, seed=7, progress=False)
    fresh = make_arm(arm_name, JEPAWorldModel.from_checkpoint(pretrained))
    provenance = load_arm_parameters(fresh, tmp_path / "fit")
    mine, theirs = arm.state_dict(), fresh.state_dict()
    assert mine.keys() == theirs.keys()
    assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert provenance["val_errors"] == result.val_errors
    assert any(not torch.equal(v, make_arm(arm_name, JEPAWorldModel.from_checkpoint(pretrained)).state_dict()[k])
               for k, v in mine.items())


def test_saved_parameters_hold_only_the_arm_and_its_provenance(pretrained, tmp_path):
    arm = make_arm("sandwich", JEPAWorldModel.from_checkpoint(pretrained))
    save_arm_parameters(arm, tmp_path, {"buffer": "data/x", "transitions": 12})
    from safetensors.torch import load_file

    assert sum(v.numel() for v in load_file(str(tmp_path / "arm.safetensors")).values()) == arm.num_trainable
    prov = read_provenance(tmp_path)
    assert prov["arm"] == "sandwich" and prov["checkpoint_hash"] == arm.model.checkpoint_hash
    assert prov["buffer"] == "data/x" and prov["transitions"] == 12 and "code_version" in prov
    assert json.loads((tmp_path / "arm.json").read_text()) == prov


def test_saved_parameters_make_their_directory_and_write_arm_json_sorted_and_indented(pretrained, tmp_path):
    arm = make_arm("sandwich", JEPAWorldModel.from_checkpoint(pretrained))
    nested = tmp_path / "new" / "fits" / "sandwich"  # parents that do not exist yet
    save_arm_parameters(arm, nested, {"zeta": 1, "buffer": "data/x"})
    text = (nested / "arm.json").read_text()
    record = json.loads(text)
    assert list(record) == sorted(record)  # provenance's own order was zeta, buffer, then the arm's keys
    assert text == json.dumps(record, indent=2, sort_keys=True)  # diffable: one key a line, two spaces


def test_the_best_epoch_is_the_lowest_validation_error_and_patience_counts_from_it(monkeypatch):
    import sandwich_rl.offline as offline

    # epoch 0 (frozen) 1.0, epoch 1 0.5, then 0.7 / 0.9 / 0.95: worse than epoch 1 but better than epoch 0
    scripted = iter([1.0, 0.5, 0.7, 0.9, 0.95, 0.1, 0.1])
    monkeypatch.setattr(offline, "_validation_error", lambda *args, **kwargs: next(scripted))
    wm, rb = _fit_settings()
    result = fit_arm(make_arm("sandwich", wm), rb, epochs=6, batch_size=4, patience=3, progress=False)
    assert result.best_epoch == 1 and result.final_val_error == 0.5
    assert result.val_errors == [1.0, 0.5, 0.7, 0.9, 0.95]  # three epochs without a lower error, then stop
    assert result.epochs_run == 4


def test_saved_parameters_refuse_another_checkpoint_or_arm(pretrained, tmp_path):
    wm = JEPAWorldModel.from_checkpoint(pretrained)
    save_arm_parameters(make_arm("sandwich", wm), tmp_path / "fit")
    other = JEPAWorldModel("tiny").eval()
    other.save(tmp_path / "other")
    with pytest.raises(ValueError) as refused:
        load_arm_parameters(make_arm("sandwich", other), tmp_path / "fit")
    assert str(refused.value) == (f"{tmp_path / 'fit'} holds parameters of an arm on world model {wm.checkpoint_hash}, but this arm's "
                                  f"world model has checkpoint hash {other.checkpoint_hash}: fit the arm again on this "
                                  "checkpoint")
    with pytest.raises(ValueError) as refused:
        load_arm_parameters(make_arm("predlast", wm), tmp_path / "fit")
    assert str(refused.value) == f"{tmp_path / 'fit'} holds parameters of arm 'sandwich', not of arm 'predlast'"
    with pytest.raises(ValueError) as refused:
        save_arm_parameters(make_arm("sandwich", JEPAWorldModel("tiny")), tmp_path / "unsaved")
    assert str(refused.value) == ("the arm's world model has no checkpoint_hash: load it with "
                                  "JEPAWorldModel.from_checkpoint (or save it) first, so the saved parameters name "
                                  "the model they belong to")
    assert not (tmp_path / "unsaved").exists()  # refused before anything is written


def test_a_fixed_correction_measures_but_never_steps(pretrained):
    arm = make_arm("predlast", JEPAWorldModel.from_checkpoint(pretrained))
    before = arm.state_dict()
    adapter = TestTimeAdapter(arm, update=False)
    rows = trajectories(1, 4, NOMINAL_GAIN, seed=0)
    obs = lambda i: rows[i].select("pixels", "proprio")  # noqa: E731
    for i in range(3):
        adapter.observe(obs(i), rows[i]["action"], obs(i + 1))
        assert adapter.step() > 0
    assert adapter.steps == 0 and adapter.optimizer is None
    assert all(torch.equal(v, arm.state_dict()[k]) for k, v in before.items())


def test_run_cell_starts_every_episode_from_the_loaded_parameters(pretrained, tmp_path, monkeypatch):
    import envs.benchmark as evaluation

    wm = JEPAWorldModel.from_checkpoint(pretrained)
    fitted = make_arm("sandwich", wm)
    fit_arm(fitted, in_memory(trajectories(8, 6, 2 * NOMINAL_GAIN, seed=1)), epochs=1, batch_size=8, progress=False)
    save_arm_parameters(fitted, tmp_path / "fit")
    saved = fitted.state_dict()
    built = []
    monkeypatch.setattr(evaluation, "make_arm", lambda *a, **k: built.append(make_arm(*a, **k)) or built[-1])
    smoke = EVAL_PRESETS["smoke"]
    checkpoints = pretrained.parent

    fixed = replace(smoke, init_params=str(tmp_path / "fit"), online=False)
    with monkeypatch.context() as m:  # a fixed correction never builds an optimiser
        m.setattr(TestTimeAdapter, "_optimizer", lambda self: pytest.fail("an adaptation step was taken"))
        run_cell("medium_maze/damping50x", "sandwich", 0, fixed, checkpoints, tmp_path / "fixed")
    assert all(torch.equal(saved[k], v) for k, v in built[-1].state_dict().items())

    online = replace(smoke, init_params=str(tmp_path / "fit"))
    run_cell("medium_maze/damping50x", "sandwich", 0, online, checkpoints, tmp_path / "online")
    arm = built[-1]
    assert any(not torch.equal(saved[k], v) for k, v in arm.state_dict().items())  # adapted...
    arm.reset()
    assert all(torch.equal(saved[k], v) for k, v in arm.state_dict().items())  # ...from the loaded values
    records = RecordStore(tmp_path / "fixed").load()
    assert len(records) == smoke.episodes and all(r["num_trainable"] == arm.num_trainable for r in records)
    # The frozen arm ignores init_params (the baseline of the same grid).
    run_cell("medium_maze/damping50x", "frozen", 0, fixed, checkpoints, tmp_path / "frozen")


def test_default_settings_serialise_as_before():
    keys = set(EVAL_PRESETS["cpu"].to_dict())
    assert "init_params" not in keys and "online" not in keys
    fixed = replace(EVAL_PRESETS["cpu"], init_params="runs/fit", online=False).to_dict()
    assert fixed["init_params"] == "runs/fit" and fixed["online"] is False


def test_a_split_needs_two_trajectories_and_a_fraction_strictly_between_0_and_1():
    with pytest.raises(ValueError) as refused:
        split_trajectories(torch.zeros(5, dtype=torch.long), val_fraction=0.2, seed=0)
    assert str(refused.value) == "need at least 2 trajectories to split into fit and validation sets, got 1"
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError) as refused:
            split_trajectories(torch.arange(4), val_fraction=bad, seed=0)
        assert str(refused.value) == f"val_fraction must be in (0, 1), got {bad}"
    three = torch.arange(3).repeat_interleave(5)
    assert len(split_trajectories(three, val_fraction=0.99, seed=0).val_episodes) == 2  # one always fits
    assert len(split_trajectories(three, val_fraction=0.01, seed=0).val_episodes) == 1  # one always validates
    assert len(split_trajectories(torch.arange(10).repeat_interleave(2), val_fraction=0.25, seed=0).val_episodes) == 2


def test_a_transition_budget_keeps_whole_trajectories_in_permuted_order_and_at_least_one():
    lengths = [3, 5, 4, 6, 2, 7]  # rows: 2, 4, 3, 5, 1, 6 transitions
    episodes = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    full = split_trajectories(episodes, val_fraction=0.34, seed=1)
    order = torch.randperm(6, generator=torch.Generator().manual_seed(1))
    assert full.val_episodes == tuple(sorted(order[:2].tolist()))
    fit_order = order[2:].tolist()
    assert full.fit_transitions == sum(lengths[e] - 1 for e in fit_order)
    assert full.val_transitions == sum(lengths[e] - 1 for e in full.val_episodes)
    first_two = sum(lengths[e] - 1 for e in fit_order[:2])
    budget = split_trajectories(episodes, val_fraction=0.34, seed=1, max_transitions=first_two)
    assert budget.fit_episodes == tuple(sorted(fit_order[:2])) and budget.fit_transitions == first_two
    assert budget.val_episodes == full.val_episodes  # the same held-out trajectories at any budget
    tiny = split_trajectories(episodes, val_fraction=0.34, seed=1, max_transitions=0)
    assert tiny.fit_episodes == (fit_order[0],)


def test_windows_follow_steps_within_a_trajectory_whatever_the_row_order():
    from sandwich_rl.offline import _windows_of

    rows = trajectories(2, 6, NOMINAL_GAIN, seed=0)
    keep = torch.tensor([i for i in range(12) if i != 3])  # trajectory 0 misses step 3
    shuffled = keep[torch.randperm(len(keep), generator=torch.Generator().manual_seed(0))]
    rb = in_memory(rows[shuffled])
    meta = rb.storage.get(torch.arange(len(rb))).select("episode", "step")
    frames, starts = _windows_of(rb, torch.arange(len(rb)), meta, ["pixels", "step", "episode"], history=2)
    assert frames["episode"].tolist() == [0] * 5 + [1] * 6 and frames["step"].tolist() == [0, 1, 2, 4, 5] + list(range(6))
    assert starts.tolist() == [0, 5, 6, 7, 8]  # steps 0-2, then none across the gap; trajectory 1: four of 3
    few = _windows_of(rb, torch.arange(2), meta, ["pixels"], history=2)[1]
    assert few.dtype == torch.long and few.numel() == 0


def test_a_buffer_without_the_keys_or_rows_a_fit_reads_is_refused_word_for_word():
    arm = make_arm("sandwich", JEPAWorldModel("tiny").eval())
    with pytest.raises(ValueError, match="^the buffer is empty$"):
        fit_arm(arm, ReplayBuffer(storage=LazyTensorStorage(4)), progress=False)
    rb = in_memory(trajectories(2, 4, NOMINAL_GAIN, seed=0).exclude("proprio"))
    for reader, call in (("fit_arm", lambda: fit_arm(arm, rb, progress=False)), ("score_arm", lambda: score_arm(arm, rb, [0]))):
        with pytest.raises(KeyError) as refused:  # each names itself: the function the user called
            call()
        assert refused.value.args[0] == (f"the buffer lacks ['proprio']: {reader} reads ['pixels', 'action', 'proprio', "
                                         "'episode', 'step'] (see sandwich_rl.offline)")


def test_a_fit_refuses_what_it_cannot_fit_and_what_has_no_windows():
    wm = JEPAWorldModel("tiny").eval()
    rb = in_memory(trajectories(4, 6, NOMINAL_GAIN, seed=0))
    with pytest.raises(ValueError, match=r"^arm 'frozen' has no parameters to fit$"):
        fit_arm(make_arm("frozen", wm), rb, progress=False)
    for history in (0, 4):
        with pytest.raises(ValueError, match=rf"^history must be in 1..3 \(the predictor's context\), got {history}$"):
            fit_arm(make_arm("sandwich", wm), rb, history=history, progress=False)
    short = in_memory(trajectories(4, 3, NOMINAL_GAIN, seed=0))
    with pytest.raises(ValueError, match=r"^no window of 4 consecutive frames in the fit or validation trajectories$"):
        fit_arm(make_arm("sandwich", wm), short, progress=False)
    with pytest.raises(ValueError, match=r"^no window of 4 consecutive frames in episodes \[0, 1\]$"):
        score_arm(make_arm("frozen", wm), short, [0, 1])


def test_a_fit_that_never_improves_stops_after_its_patience_and_keeps_the_initial_parameters():
    torch.manual_seed(0)
    wm = JEPAWorldModel("tiny").train()  # the caller's modes are given back
    arm = make_arm("sandwich", wm)
    for group in arm.param_groups:
        group["lr"] = 0.0  # Adam moves nothing: no epoch is better than the start
    before = {k: v.clone() for k, v in arm.state_dict().items()}
    rng = torch.random.get_rng_state()
    result = fit_arm(arm, in_memory(trajectories(6, 6, NOMINAL_GAIN, seed=0)), epochs=10, batch_size=4,
                     patience=2, progress=False)
    assert torch.equal(torch.random.get_rng_state(), rng)  # the global RNG untouched
    assert result.epochs_run == 2 and result.best_epoch == 0 and len(result.train_losses) == 2
    assert result.final_val_error == result.frozen_val_error == result.val_errors[0]
    assert all(torch.equal(v, arm.state_dict()[k]) for k, v in before.items())
    assert all(m.training for m in wm.modules())
    summary = result.summary()
    assert summary["epochs"] == 2 and summary["best_epoch"] == 0 and summary["skipped_steps"] == 0
    assert summary["final_relative_error"] == result.final_val_error / result.final_target_variance
    assert summary["frozen_relative_error"] == result.frozen_val_error / result.frozen_target_variance
    assert summary["settings"] == {"history": 3, "epochs": 10, "batch_size": 4, "val_fraction": 0.2, "patience": 2,
                                   "seed": 0, "max_transitions": None}
    assert summary["fit_episodes"] == list(result.split.fit_episodes) and summary["num_val_windows"] == result.num_val_windows
    assert json.loads(json.dumps(summary)) == summary
    # every figure under the name the recipes and the offline study read it by
    split = result.split
    assert {k: v for k, v in summary.items() if k not in ("epochs", "best_epoch", "skipped_steps", "settings",
                                                          "final_relative_error", "frozen_relative_error")} == {
        "transitions": split.fit_transitions, "val_transitions": split.val_transitions,
        "frozen_val_error": result.frozen_val_error, "final_val_error": result.final_val_error,
        "frozen_target_variance": result.frozen_target_variance, "final_target_variance": result.final_target_variance,
        "val_errors": list(result.val_errors), "train_losses": list(result.train_losses),
        "num_fit_windows": result.num_fit_windows, "num_val_windows": result.num_val_windows,
        "fit_episodes": list(split.fit_episodes), "val_episodes": list(split.val_episodes)}
    assert split.fit_transitions > 0 and split.val_transitions > 0 and result.num_fit_windows > 0


def test_saved_parameters_are_found_or_refused_with_what_is_missing(tmp_path):
    wm = JEPAWorldModel("tiny")
    wm.save(tmp_path / "ckpt")
    with pytest.raises(ValueError, match=r"^arm 'frozen' has no parameters to save$"):
        save_arm_parameters(make_arm("frozen", wm), tmp_path / "f")
    save_arm_parameters(make_arm("sandwich", wm), tmp_path / "fit")
    (tmp_path / "fit" / "arm.safetensors").unlink()
    with pytest.raises(FileNotFoundError) as missing:
        read_provenance(tmp_path / "fit")
    assert str(missing.value) == f"{tmp_path / 'fit'} holds no saved arm parameters (expected arm.safetensors and arm.json)"
    assert read_provenance(tmp_path / "fit", require_params=False)["arm"] == "sandwich"  # a fit's record
    with pytest.raises(FileNotFoundError):
        read_provenance(tmp_path / "nothing", require_params=False)
    prov = json.loads((tmp_path / "fit" / "arm.json").read_text())
    assert prov["num_parameters"] == make_arm("sandwich", wm).num_trainable and prov["checkpoint_hash"] == wm.checkpoint_hash


def test_a_fit_logs_its_sizes_and_every_epoch_and_stops_after_3_epochs_without_improvement_by_default(caplog):
    """The defaults: up to 20 epochs of 64-window batches, 20 % of the trajectories held out,
    seed 0, the model's context, stopping after 3 epochs without a lower validation error."""
    import logging

    caplog.set_level(logging.INFO, logger="sandwich_rl.offline")
    arm = make_arm("sandwich", JEPAWorldModel("tiny").eval())
    for group in arm.param_groups:
        group["lr"] = 0.0  # nothing moves: no epoch improves on the start
    rb = in_memory(trajectories(10, 5, NOMINAL_GAIN, seed=0))
    result = fit_arm(arm, rb, progress=False)
    assert result.settings == {"history": 3, "epochs": 20, "batch_size": 64, "val_fraction": 0.2, "patience": 3,
                               "seed": 0, "max_transitions": None}
    assert result.epochs_run == 3 and result.best_epoch == 0 and result.skipped_steps == 0
    assert result.split == split_trajectories(rb.storage.get(torch.arange(50))["episode"], val_fraction=0.2, seed=0)
    assert (result.num_fit_windows, result.split.fit_transitions, result.num_val_windows) == (16, 32, 4)
    messages = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "sandwich_rl.offline"]
    assert messages == [("INFO", f"fit sandwich on 16 windows (32 transitions), validate on 4; frozen val error "
                                 f"{result.frozen_val_error:.5f}")] + [
        ("INFO", f"epoch {e}: train {result.train_losses[e - 1]:.5f}, val {result.val_errors[e]:.5f}") for e in (1, 2, 3)]


def test_steps_on_a_non_finite_loss_are_skipped_counted_and_warned_of_word_for_word(caplog):
    """A fitting trajectory with NaN proprio (a corrupt recording) gives no step, and the fit says so."""
    import logging

    rows = trajectories(6, 6, NOMINAL_GAIN, seed=0)
    split = split_trajectories(rows["episode"], val_fraction=0.2, seed=0)
    rows["proprio"][torch.isin(rows["episode"], torch.tensor(split.fit_episodes))] = float("nan")
    arm = make_arm("sandwich", JEPAWorldModel("tiny").eval())
    before = {k: v.clone() for k, v in arm.state_dict().items()}
    caplog.set_level(logging.INFO, logger="sandwich_rl.offline")
    result = fit_arm(arm, in_memory(rows), epochs=1, batch_size=4, progress=False)
    assert result.num_fit_windows == 15 and result.skipped_steps == 4 == result.summary()["skipped_steps"]
    assert math.isnan(result.train_losses[0]) and math.isfinite(result.val_errors[1])
    assert all(torch.equal(v, arm.state_dict()[k]) for k, v in before.items())
    messages = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "sandwich_rl.offline"]
    assert messages[-2:] == [("INFO", f"epoch 1: train nan, val {result.val_errors[1]:.5f}"),
                             ("WARNING", "4 offline steps skipped for a non-finite loss or gradient")]


def test_two_trajectories_split_into_one_to_fit_and_one_to_validate():
    split = split_trajectories(torch.tensor([4, 4, 4, 9, 9]), val_fraction=0.5, seed=0)
    assert sorted(split.fit_episodes + split.val_episodes) == [4, 9] and len(split.val_episodes) == 1


def test_exactly_one_window_of_history_plus_one_rows_is_found():
    from sandwich_rl.offline import _windows_of

    rb = in_memory(trajectories(1, 3, NOMINAL_GAIN, seed=0))
    meta = rb.storage.get(torch.arange(3)).select("episode", "step")
    assert _windows_of(rb, torch.arange(3), meta, ["pixels"], history=2)[1].tolist() == [0]


def test_the_target_variance_is_each_features_population_variance_averaged():
    from sandwich_rl.offline import _mean_variance

    features = torch.tensor([[0.0, 10.0, 5.0], [2.0, 16.0, 5.0]], dtype=torch.float64)  # per feature: 1, 9, 0
    assert _mean_variance(features) == pytest.approx(10 / 3)


def _fit_settings():
    wm = JEPAWorldModel("tiny").eval()
    return wm, in_memory(trajectories(6, 6, NOMINAL_GAIN, seed=0))


def test_a_fit_takes_a_context_of_one_frame_a_transition_budget_and_a_model_without_proprio():
    from sandwich_rl import WorldModelConfig

    wm, rb = _fit_settings()
    one = fit_arm(make_arm("sandwich", wm), rb, history=1, epochs=1, batch_size=4, progress=False)
    assert one.settings["history"] == 1 and one.num_fit_windows == 5 * len(one.split.fit_episodes)
    budget = fit_arm(make_arm("sandwich", wm), rb, epochs=1, batch_size=4, max_transitions=5, progress=False)
    episodes = rb.storage.get(torch.arange(len(rb)))["episode"]
    assert budget.split == split_trajectories(episodes, val_fraction=0.2, seed=0, max_transitions=5)
    assert budget.split.fit_transitions == 5 and budget.num_fit_windows == 3
    assert budget.settings["max_transitions"] == 5 and budget.summary()["settings"]["max_transitions"] == 5
    blind = JEPAWorldModel(WorldModelConfig.preset("tiny", proprio_in=0)).eval()
    pixels_only = in_memory(trajectories(6, 6, NOMINAL_GAIN, seed=0).exclude("proprio"))
    assert fit_arm(make_arm("sandwich", blind), pixels_only, epochs=1, batch_size=4, progress=False).epochs_run == 1


def test_a_fit_needs_windows_on_both_sides_and_one_each_is_enough():
    wm, _ = _fit_settings()
    rows = trajectories(6, 6, NOMINAL_GAIN, seed=0)
    split = split_trajectories(rows["episode"], val_fraction=0.2, seed=0)
    val = torch.isin(rows["episode"], torch.tensor(split.val_episodes))
    short_val = rows[~val | (rows["step"] < 3)]  # validation trajectories of 3 rows: no window of 4
    with pytest.raises(ValueError, match=r"^no window of 4 consecutive frames in the fit or validation trajectories$"):
        fit_arm(make_arm("sandwich", wm), in_memory(short_val), epochs=1, progress=False)
    one_each = rows[rows["step"] < 4]  # 4 rows a trajectory: one window each
    tight = fit_arm(make_arm("sandwich", wm), in_memory(one_each), val_fraction=0.5, epochs=1, max_transitions=0,
                    progress=False)
    assert (tight.num_fit_windows, tight.num_val_windows) == (1, 3)
    one_val = rows[val & (rows["step"] < 4) | ~val]
    assert fit_arm(make_arm("sandwich", wm), in_memory(one_val), epochs=1, progress=False).num_val_windows == 1


def test_a_fit_draws_its_batches_from_its_seed_alone():
    wm, rb = _fit_settings()
    fitted = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        arm = make_arm("sandwich", wm)
        fit_arm(arm, rb, epochs=2, batch_size=4, progress=False)
        fitted.append({k: v.clone() for k, v in arm.state_dict().items()})
    assert all(torch.equal(fitted[0][k], fitted[1][k]) for k in fitted[0])


def test_a_fit_shows_a_progress_bar_named_after_its_arm_with_its_last_losses_by_default(capsys, caplog):
    import logging
    import re

    caplog.set_level(logging.INFO, logger="sandwich_rl.offline")
    wm, rb = _fit_settings()
    result = fit_arm(make_arm("sandwich", wm), rb, epochs=2, batch_size=4, patience=5)
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("fit sandwich: 100%") and " 2/2 [" in last and re.search(r"(epoch/s|s/epoch)", last)
    assert last.endswith(f"train={result.train_losses[-1]:.4g}, val={result.val_errors[-1]:.4g}]")
    assert result.val_errors[2] != result.val_errors[1]
    assert caplog.messages[-1] == f"epoch 2: train {result.train_losses[1]:.5f}, val {result.val_errors[2]:.5f}"
    fit_arm(make_arm("sandwich", wm), rb, epochs=1, batch_size=4, progress=False)
    assert capsys.readouterr().err == ""


def test_an_epochs_train_loss_is_the_mean_of_its_steps_over_every_fit_window():
    wm = JEPAWorldModel("tiny").eval()
    rb = in_memory(trajectories(5, 6, NOMINAL_GAIN, seed=0))  # 4 trajectories fit: 12 windows, 2 steps of 6
    arm = make_arm("sandwich", wm)
    for group in arm.param_groups:
        group["lr"] = 0.0  # both steps see the same parameters
    result = fit_arm(arm, rb, epochs=1, batch_size=6, progress=False)
    assert result.num_fit_windows == 12
    assert result.train_losses[0] == pytest.approx(score_arm(arm, rb, result.split.fit_episodes)["error"], rel=1e-5)
    rows = trajectories(6, 6, NOMINAL_GAIN, seed=0)
    rows["proprio"][:] = float("nan")  # every step skipped: one a window with batches of one
    assert fit_arm(make_arm("sandwich", wm), in_memory(rows), epochs=1, batch_size=1, progress=False).skipped_steps == 15
