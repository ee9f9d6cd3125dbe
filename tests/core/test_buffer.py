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
