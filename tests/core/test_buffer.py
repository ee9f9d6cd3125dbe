import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer

from sandwich_rl import AdaptationBuffer


def frame(i):
    return TensorDict({"pixels": torch.full((4, 4, 3), i, dtype=torch.uint8), "proprio": torch.full((4,), float(i))}, [])


def fill(buf, steps, episode=0, start=0):
    for i in range(start, start + steps):
        buf.add_transition(frame(i), torch.full((5, 2), float(i)), frame(i + 1), episode=episode, step=i)


def test_is_a_replay_buffer_keeping_the_five_most_recent_transitions():
    buf = AdaptationBuffer(capacity=5, history=3)
    assert isinstance(buf, ReplayBuffer)
    fill(buf, 9)
    assert len(buf) == 5
    data = buf.transitions()
    assert data["step"].tolist() == [4, 5, 6, 7, 8]
    assert data["action"][:, 0, 0].tolist() == [4.0, 5.0, 6.0, 7.0, 8.0]
    assert data["next", "proprio"][:, 0].tolist() == [5.0, 6.0, 7.0, 8.0, 9.0]


def test_windows_are_all_windows_of_up_to_k_transitions():
    buf = AdaptationBuffer(capacity=5, history=3)
    fill(buf, 5)
    frames, windows = buf.windows()
    assert frames["proprio"][:, 0].tolist() == [0, 1, 2, 3, 4, 5]
    assert windows.batch_size == (5, 3)
    assert int(windows["mask"].sum()) == 3 * 3 + 2 + 1
    # Position j of a window is the window of length j + 1: inputs index..., target index + 1.
    idx, mask = windows["index"], windows["mask"]
    pairs = {(int(idx[w, 0]), int(j) + 1) for w in range(5) for j in range(3) if mask[w, j]}
    assert pairs == {(s, n) for s in range(5) for n in range(1, 4) if s + n <= 5}
    assert torch.equal(frames["action"][idx[mask]][:, 0, 0], frames["proprio"][idx[mask]][:, 0])


def test_windows_never_cross_episodes():
    buf = AdaptationBuffer(capacity=5, history=3)
    fill(buf, 2, episode=0)
    fill(buf, 3, episode=1, start=0)
    frames, windows = buf.windows()
    assert frames.shape[0] == 2 + 1 + 3 + 1
    episodes = frames["episode"]
    idx, mask = windows["index"], windows["mask"]
    assert torch.equal(episodes[idx[mask]], episodes[(idx + 1)[mask]])
    assert int(mask.sum()) == (2 + 1) + (3 + 2 + 1)


def test_a_gap_in_the_steps_starts_a_new_run_whose_frames_are_the_observations():
    buf = AdaptationBuffer(capacity=5, history=3)
    fill(buf, 2, start=0)  # steps 0, 1: frames 0, 1, 2
    fill(buf, 3, start=5)  # steps 5, 6, 7: frames 5, 6, 7, 8
    frames, windows = buf.windows()
    # each run's last frame is the next observation of its last transition, action zeros, step + 1
    assert frames["proprio"][:, 0].tolist() == [0, 1, 2, 5, 6, 7, 8]
    assert frames["pixels"][:, 0, 0, 0].tolist() == [0, 1, 2, 5, 6, 7, 8]
    assert frames["step"].tolist() == [0, 1, 2, 5, 6, 7, 8]
    assert frames["episode"].dtype == torch.int64 and frames["step"].dtype == torch.int64
    assert frames["action"][:, 0, 0].tolist() == [0, 1, 0, 5, 6, 7, 0]
    assert windows["mask"].dtype == torch.bool and int(windows["mask"].sum()) == (2 + 1) + (3 + 2 + 1)
    idx, mask = windows["index"], windows["mask"]
    assert torch.equal(frames["step"][(idx + 1)[mask]], frames["step"][idx[mask]] + 1)  # no window crosses the gap


def test_defaults_are_the_papers_and_bad_sizes_are_named():
    import pytest

    buf = AdaptationBuffer()
    assert (buf.capacity, buf.history) == (5, 3)
    with pytest.raises(ValueError, match="capacity must be at least 1, got 0"):
        AdaptationBuffer(capacity=0)
    with pytest.raises(ValueError, match="history must be at least 1, got 0"):
        AdaptationBuffer(history=0)
    with pytest.raises(RuntimeError, match="the adaptation buffer is empty"):
        buf.transitions()
    fill(buf, 1)
    assert len(buf.transitions()) == 1  # one transition is not empty
