"""Buffers on disk as recipes/collect.py writes them: what training and the references read from them."""
import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler

from sandwich_rl import data
from sandwich_rl.data import (action_statistics, collect_config, collection_differences, load_buffer,
                              proprio_statistics, read_rows, trajectory_arrays, window_frames)


def write_buffer(path, episodes=3, steps=4, config=None):
    """A buffer in recipes/collect.py's layout: rows of ``episodes`` trajectories of ``steps``,
    stored out of step order (the last trajectory first) so that readers must sort."""
    rows = []
    for e in reversed(range(episodes)):
        for s in range(steps):
            rows.append({"episode": e, "step": s, "proprio": [10.0 * e + s, -s], "action": [[e, s], [e + 1, s], [e + 2, s]],
                         "action_valid": s < steps - 1})
    td = TensorDict({
        "episode": torch.tensor([r["episode"] for r in rows]), "step": torch.tensor([r["step"] for r in rows]),
        "proprio": torch.tensor([r["proprio"] for r in rows]),
        "action": torch.tensor([r["action"] for r in rows], dtype=torch.float32),
        "action_valid": torch.tensor([r["action_valid"] for r in rows]),
    }, [len(rows)])
    rb = ReplayBuffer(storage=LazyMemmapStorage(len(rows), scratch_dir=path / "storage", existsok=True),
                      sampler=RandomSampler())
    rb.extend(td)
    rb.dumps(path)
    if config is not None:
        (path / "collect_progress.json").write_text(json.dumps({"config": config, "completed": episodes}))
    return td


def test_a_buffer_opens_memory_mapped_with_its_sampler_and_batch_size(tmp_path):
    td = write_buffer(tmp_path / "b")
    rb = load_buffer(tmp_path / "b", SliceSampler(slice_len=2, traj_key="episode"), batch_size=4)
    assert len(rb) == 12 and isinstance(rb.sampler, SliceSampler)
    batch = rb.sample()
    assert batch.shape == (4,) and (batch["episode"][0::2] == batch["episode"][1::2]).all()  # windows in one trajectory
    torch.testing.assert_close(rb.storage.get(slice(0, 12))["proprio"], td["proprio"])
    mapped = rb.storage._storage["proprio"]  # memory-mapped on the buffer's own files, not read into RAM
    assert Path(mapped.filename).resolve().is_relative_to((tmp_path / "b" / "storage").resolve())
    assert isinstance(load_buffer(tmp_path / "b").sampler, RandomSampler)
    with pytest.raises(FileNotFoundError, match=r"^nowhere holds no buffer written by recipes/collect.py "
                                                r"\(no nowhere/storage/storage_metadata.json\)$"):
        load_buffer("nowhere")


def test_a_collections_config_is_read_beside_it_or_its_parent(tmp_path):
    write_buffer(tmp_path / "b", config={"task": "pusht", "condition": "none", "image_size": 64})
    write_buffer(tmp_path / "b" / "heldout")
    assert collect_config(tmp_path / "b")["task"] == "pusht"
    assert collect_config(tmp_path / "b" / "heldout") == collect_config(tmp_path / "b")  # the parent's
    write_buffer(tmp_path / "c", config={"task": "pusht", "condition": "kv2x", "image_size": 32})
    assert collection_differences(tmp_path / "b", tmp_path / "c") == ["condition 'kv2x', not 'none'",
                                                                     "image_size 32, not 64"]
    assert collection_differences(tmp_path / "b", tmp_path / "b" / "heldout") == []
    assert collection_differences(tmp_path / "b", tmp_path / "c", keys=("task",)) == []
    (tmp_path / "c" / "collect_progress.json").write_text(json.dumps({"completed": 3}))  # no config recorded
    assert collect_config(tmp_path / "c") == {}


@pytest.mark.parametrize("chunk", [1, 5, 4096])
def test_rows_are_read_in_chunks_in_the_order_asked(tmp_path, monkeypatch, chunk):
    monkeypatch.setattr(data, "_READ_CHUNK", chunk)
    td = write_buffer(tmp_path / "b")
    rb = load_buffer(tmp_path / "b")
    every = read_rows(rb, ["proprio", "step"])
    assert set(every.keys()) == {"proprio", "step"}
    torch.testing.assert_close(every["proprio"], td["proprio"])
    index = torch.tensor([7, 0, 11, 3, 3, 5])
    some = read_rows(rb, ["proprio"], index)
    torch.testing.assert_close(some["proprio"], td["proprio"][index])


def test_trajectories_come_back_in_step_order_by_id(tmp_path, monkeypatch):
    monkeypatch.setattr(data, "_READ_CHUNK", 5)
    write_buffer(tmp_path / "b", episodes=3, steps=4)
    arrays = trajectory_arrays(load_buffer(tmp_path / "b"), ["proprio", "step"])
    assert set(arrays) == {"proprio", "step"} and arrays["proprio"].shape == (3, 4, 2)
    assert arrays["step"].tolist() == [[0, 1, 2, 3]] * 3
    assert arrays["proprio"][:, :, 0].tolist() == [[0, 1, 2, 3], [10, 11, 12, 13], [20, 21, 22, 23]]


def test_statistics_are_those_of_the_rows_and_the_executed_blocks(tmp_path):
    td = write_buffer(tmp_path / "b")
    rb = load_buffer(tmp_path / "b")
    mean, std = proprio_statistics(rb)
    torch.testing.assert_close(mean, td["proprio"].mean(0))
    torch.testing.assert_close(std, td["proprio"].std(0))
    some = torch.linspace(0, 11, 3).long()  # evenly spaced rows, first and last included
    torch.testing.assert_close(proprio_statistics(rb, max_rows=3)[0], td["proprio"][some].mean(0))
    a_mean, a_std = action_statistics(rb)
    valid = td["action"][td["action_valid"]].reshape(-1, 2)  # every low-level step (3 a block) of the executed blocks
    torch.testing.assert_close(a_mean, valid.mean(0))
    torch.testing.assert_close(a_std, valid.std(0))
    write_buffer(tmp_path / "two", episodes=2, steps=2)  # two blocks whose second action dimension is 0
    two = load_buffer(tmp_path / "two")
    assert action_statistics(two)[1][1].item() == pytest.approx(1e-6)  # floored, not 0
    torch.testing.assert_close(proprio_statistics(two)[1], torch.tensor([[0.0, 0], [1, -1], [10, 0], [11, -1]]).std(0))
    write_buffer(tmp_path / "still", episodes=1, steps=1)
    with pytest.raises(ValueError, match=r"^0 executed action blocks: too few to fit action statistics$"):
        action_statistics(load_buffer(tmp_path / "still"))


def test_window_frames_index_each_position_of_each_window():
    windows = TensorDict({"x": torch.arange(2 * 4).reshape(2, 4)}, [2, 4])
    frames, layout = window_frames(windows, history=3)
    assert frames.shape == (8,) and frames["x"].tolist() == list(range(8))
    assert layout.shape == (2, 3) and layout["index"].tolist() == [[0, 1, 2], [4, 5, 6]]
    assert layout["mask"].dtype == torch.bool and layout["mask"].all()
    with pytest.raises(ValueError, match=r"^windows must hold K \+ 1 = 3 frames, got 4$"):
        window_frames(windows, history=2)


def test_statistics_of_a_large_buffer_read_100_000_evenly_spaced_rows(tmp_path):
    n = 100_001
    proprio = torch.arange(n, dtype=torch.float32)[:, None] ** 2 / n
    action = torch.stack([proprio.expand(n, 2)] * 3, 1)  # (n, frameskip 3, 2)
    td = TensorDict({"proprio": proprio, "action": action, "action_valid": torch.ones(n, dtype=torch.bool)}, [n])
    rb = ReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=tmp_path / "big" / "storage", existsok=True))
    rb.extend(td)
    rb.dumps(tmp_path / "big")
    big = load_buffer(tmp_path / "big")
    some = torch.linspace(0, n - 1, 100_000).long()
    torch.testing.assert_close(proprio_statistics(big)[0], proprio[some].mean(0))
    torch.testing.assert_close(action_statistics(big)[0], proprio[some].mean(0).expand(2))
    assert proprio_statistics(big)[0].item() != pytest.approx(proprio.mean().item(), rel=1e-7)


def test_trajectories_of_any_length_come_back_in_step_order(tmp_path):
    steps = torch.tensor([30_000, 0, 15_000, 15_000, 30_000, 0])  # long trajectories' steps, out of order
    episode = torch.tensor([0, 0, 0, 1, 1, 1])
    td = TensorDict({"episode": episode, "step": steps, "proprio": (episode * 100 + steps // 15_000)[:, None].float()},
                    [6])
    rb = ReplayBuffer(storage=LazyMemmapStorage(6, scratch_dir=tmp_path / "b" / "storage", existsok=True))
    rb.extend(td)
    rb.dumps(tmp_path / "b")
    arrays = trajectory_arrays(load_buffer(tmp_path / "b"), ["proprio"])
    assert arrays["proprio"][..., 0].tolist() == [[0, 1, 2], [100, 101, 102]]
