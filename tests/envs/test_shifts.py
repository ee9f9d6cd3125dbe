import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose
from torchrl.envs.utils import check_env_specs

from envs.shifts import Brightness, DynamicsShift, GaussianBlur, Recolor, SaltAndPepper, ShiftedEnv


class FakeEnv(EnvBase):
    """The smallest env with the hooks of docs/environments.md: an agent square on a floor."""

    dynamics_params = ("damping", "density")

    def __init__(self, image_size: int = 24):
        super().__init__(batch_size=())
        self.image_size = h = image_size
        frame = Bounded(0, 255, (h, h, 3), dtype=torch.uint8)
        self.observation_spec = Composite(
            pixels=frame,
            goal_pixels=frame.clone(),
            proprio=Unbounded(4),
            state=Unbounded(4),
            goal_state=Unbounded(4),
        )
        self.action_spec = Bounded(-1, 1, (5, 2))
        self.reward_spec = Unbounded(1)
        self._nominal = {"damping": 1.0, "density": np.array([1000.0, 500.0])}
        self._dynamics = {k: np.copy(v) for k, v in self._nominal.items()}
        self.render_colors = {"agent": (65, 105, 225), "wall": (40, 40, 40), "floor": (230, 230, 230)}
        self.rng = np.random.default_rng()

    def scale_dynamics(self, name, factor):
        self._dynamics[name] = self._nominal[name] * factor

    def dynamics_value(self, name):
        return self._dynamics[name]

    def set_color(self, name, rgb):
        self.render_colors[name] = tuple(rgb)

    def _set_seed(self, seed):
        self.rng = np.random.default_rng(seed)

    def render_frame(self, state):
        h = self.image_size
        frame = np.empty((h, h, 3), np.uint8)
        frame[:] = self.render_colors["floor"]
        frame[:, :2] = self.render_colors["wall"]
        i, j = (np.clip(state[:2], 0, 1) * (h - 6)).astype(int) + 2
        frame[i : i + 4, j : j + 4] = self.render_colors["agent"]
        frame[i + 1, j + 1] = (250, 20, 120)  # texture, so that every filter changes the agent
        return torch.from_numpy(frame)

    def _obs(self):
        return TensorDict(
            pixels=self.render_frame(self.state),
            goal_pixels=self.render_frame(self.goal),
            proprio=torch.as_tensor(self.state, dtype=torch.float32),
            state=torch.as_tensor(self.state, dtype=torch.float32),
            goal_state=torch.as_tensor(self.goal, dtype=torch.float32),
        )

    def _reset(self, tensordict=None, **kwargs):
        if tensordict is not None and "start_state" in tensordict.keys():
            self.state = tensordict["start_state"].double().numpy()
            self.goal = tensordict["goal_state"].double().numpy()
        else:
            self.state = np.concatenate([self.rng.uniform(0, 1, 2), np.zeros(2)])
            self.goal = np.concatenate([self.rng.uniform(0, 1, 2), np.zeros(2)])
        return self._obs()

    def _step(self, tensordict):
        for a in tensordict["action"].numpy():
            vel = self.state[2:] * (1 - 0.01 * self._dynamics["damping"]) + 0.05 * a
            self.state = np.concatenate([self.state[:2] + vel, vel])
        out = self._obs()
        out["reward"] = torch.zeros(1)
        out["done"] = torch.zeros(1, dtype=torch.bool)
        out["terminated"] = torch.zeros(1, dtype=torch.bool)
        return out


ACTION = torch.full((5, 2), 0.7)


def frames(*shape, seed=0):
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def run(env, seed=0, steps=2):
    """reset + ``steps`` steps of a fixed action; the root tensordict after each."""
    env.set_seed(seed)
    tds = [env.reset()]
    for _ in range(steps):
        tds.append(env.step(tds[-1].clone().set("action", ACTION))["next"])
    return tds


@pytest.mark.parametrize("sigma, kernel_size", [(2.0, 13), (1.0, 7)])
def test_blur_matches_scipy(sigma, kernel_size):
    x = frames(2, 40, 48, 3)
    out = GaussianBlur(sigma, kernel_size)(TensorDict(pixels=x, goal_pixels=x.flip(0), batch_size=[2]))
    truncate = (kernel_size // 2) / sigma
    ref = np.stack(
        [gaussian_filter(f.double().numpy(), (sigma, sigma, 0), truncate=truncate, mode="mirror") for f in x]
    )
    diff = (out["pixels"].int() - torch.from_numpy(ref.round()).int()).abs()
    assert out["pixels"].dtype == torch.uint8 and out["pixels"].shape == x.shape
    assert diff.max() <= 1
    assert torch.equal(out["goal_pixels"], out["pixels"].flip(0))


def test_blur_kernel_has_13_taps():
    impulse = torch.zeros(1, 41, 3, dtype=torch.uint8)
    impulse[0, 20] = 255
    impulse = impulse.expand(41, 41, 3).contiguous()  # a vertical line: the blur along W is 1-d
    row = GaussianBlur(2.0, 13, in_keys=["pixels"])(TensorDict(pixels=impulse))["pixels"][20, :, 0]
    assert (row > 0).nonzero().squeeze(-1).tolist() == list(range(14, 27))


def test_salt_and_pepper_sets_exactly_one_percent_each():
    x = torch.full((3, 2, 64, 64, 3), 128, dtype=torch.uint8)
    snp = SaltAndPepper(0.01, in_keys=["pixels"], seed=0)
    out = snp(TensorDict(pixels=x, batch_size=[3, 2]))["pixels"]
    n = round(0.01 * 64 * 64)
    salt, pepper = (out == 255).all(-1), (out == 0).all(-1)
    assert (salt.sum((-2, -1)) == n).all() and (pepper.sum((-2, -1)) == n).all()
    assert ((out == 128).all(-1) | salt | pepper).all()  # whole pixels, 2n distinct ones
    flat = salt.flatten(0, 1)
    assert all(not torch.equal(flat[0], f) for f in flat[1:])  # fresh noise per frame
    assert torch.equal(x, torch.full_like(x, 128))  # the input is not modified in place


def test_salt_and_pepper_fresh_per_call_and_seeded():
    x = torch.full((32, 32, 3), 128, dtype=torch.uint8)
    t = SaltAndPepper(0.01, in_keys=["pixels"], seed=4)
    a, b = t(TensorDict(pixels=x))["pixels"], t(TensorDict(pixels=x))["pixels"]
    assert not torch.equal(a, b)
    t._set_seed(4)
    assert torch.equal(t(TensorDict(pixels=x))["pixels"], a)


def test_brightness_is_exact():
    x = torch.arange(256, dtype=torch.uint8).view(16, 16, 1).expand(16, 16, 3)
    out = Brightness(0.9, in_keys=["pixels"])(TensorDict(pixels=x))["pixels"]
    assert out.tolist() == [[[round(v * 0.9)] * 3 for v in row[:, 0].tolist()] for row in x]
    assert Brightness(1.5, in_keys=["pixels"])(TensorDict(pixels=x))["pixels"].max() == 255


@pytest.mark.parametrize(
    "make", [GaussianBlur, lambda: SaltAndPepper(0.05), Brightness], ids=["blur", "snp", "brightness"]
)
def test_filters_apply_at_reset_step_and_to_goal(make):
    shifted, plain = run(ShiftedEnv(FakeEnv(), make())), run(FakeEnv())
    reference = make()  # same seed, same order of calls (pixels, then goal_pixels, each frame)
    if isinstance(reference, SaltAndPepper):
        reference._set_seed(0)
    for s, p in zip(shifted, plain):
        expected = reference(p.select("pixels", "goal_pixels").clone())
        assert not torch.equal(s["pixels"], p["pixels"])
        assert not torch.equal(s["goal_pixels"], p["goal_pixels"])
        assert torch.equal(s["pixels"], expected["pixels"])
        assert torch.equal(s["goal_pixels"], expected["goal_pixels"])
        others = [k for k in p.keys() if k not in ("pixels", "goal_pixels")]
        assert (s.select(*others) == p.select(*others)).all()


def test_specs_are_kept():
    shifts = Compose(
        GaussianBlur(), SaltAndPepper(), Brightness(), Recolor("agent"), DynamicsShift("damping", 50.0)
    )
    env = ShiftedEnv(FakeEnv(), shifts)
    check_env_specs(env, seed=0)
    assert env.observation_spec["pixels"] == FakeEnv().observation_spec["pixels"]
    renamed = ShiftedEnv(FakeEnv(), GaussianBlur(in_keys=["pixels"], out_keys=["pixels_blur"]))
    check_env_specs(renamed, seed=0)
    assert renamed.observation_spec["pixels_blur"].dtype == torch.uint8


@pytest.mark.parametrize("name, factor", [("damping", 50.0), ("density", 0.2)])
def test_dynamics_shift_is_exact_and_never_compounds(name, factor):
    env = ShiftedEnv(FakeEnv(), DynamicsShift(name, factor))
    nominal = np.copy(FakeEnv().dynamics_value(name))
    for _ in range(3):
        env.reset()
        np.testing.assert_array_equal(env.base_env.dynamics_value(name), nominal * factor)


def test_dynamics_shift_changes_the_motion():
    shifted, plain = run(ShiftedEnv(FakeEnv(), DynamicsShift("damping", 50.0))), run(FakeEnv())
    assert torch.equal(shifted[0]["state"], plain[0]["state"])
    assert not torch.allclose(shifted[-1]["state"], plain[-1]["state"])


def test_recolor_changes_only_that_object():
    env = ShiftedEnv(FakeEnv(), Recolor("agent", (255, 0, 0)))
    shifted, plain = run(env), run(FakeEnv())
    agent = torch.tensor(FakeEnv().render_colors["agent"], dtype=torch.uint8)
    for s, p in zip(shifted, plain):
        for key in ("pixels", "goal_pixels"):
            is_agent = (p[key] == agent).all(-1)
            assert is_agent.any()
            assert (s[key][is_agent] == torch.tensor([255, 0, 0], dtype=torch.uint8)).all()
            assert torch.equal(s[key][~is_agent], p[key][~is_agent])
    assert env.base_env.render_colors["wall"] == FakeEnv().render_colors["wall"]


def test_unknown_hook_names_raise():
    with pytest.raises(KeyError, match="damping"):
        ShiftedEnv(FakeEnv(), DynamicsShift("friction", 2.0)).reset()
    with pytest.raises(KeyError, match="agent"):
        ShiftedEnv(FakeEnv(), Recolor("block")).reset()


def test_same_seed_gives_identical_frames():
    def make():
        shifts = Compose(DynamicsShift("damping", 5.0), SaltAndPepper(0.02), GaussianBlur())
        return ShiftedEnv(FakeEnv(), shifts)

    first, again, other = run(make(), seed=3), run(make(), seed=3), run(make(), seed=4)
    env = make()
    twice = run(env, seed=3) + run(env, seed=3)
    for a, b, c, d in zip(first, again, twice[:3], twice[3:]):
        assert (a == b).all() and (a == c).all() and (a == d).all()
    assert not torch.equal(first[0]["pixels"], other[0]["pixels"])


def test_reset_to_given_states_reaches_the_base_env():
    env = ShiftedEnv(FakeEnv(), Compose(GaussianBlur(), DynamicsShift("damping", 50.0)))
    start, goal = torch.tensor([0.2, 0.3, 0.0, 0.0]), torch.tensor([0.7, 0.6, 0.0, 0.0])
    td = env.reset(TensorDict(start_state=start, goal_state=goal))
    assert torch.allclose(td["state"], start) and torch.allclose(td["goal_state"], goal)
    assert env.base_env.dynamics_value("damping") == 50.0
