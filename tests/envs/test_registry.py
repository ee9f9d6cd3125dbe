import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import envs
from envs import registry
from envs.registry import Condition, ShiftSpec

PRIMARY = [
    "medium_maze/none", "medium_maze/damping50x", "medium_maze/density0.2x", "medium_maze/density10x",
    "medium_maze/blur2", "diverse_maze/unseen_layouts", "pushobj/T", "pushobj/L", "pushobj/Z",
    "pushobj/plus", "pushobj/I", "pushobj/small_T", "pushobj/square", "pusht/none", "pusht/blur2",
    "pusht/snp0.01", "pusht/brightness0.9", "pusht/red_agent", "pusht/red_block", "pusht/red_anchor",
    "pusht/kv2x",
]  # fmt: skip
COMPOUND = [
    "medium_maze/blur2+damping50x", "medium_maze/blur2+density10x", "pusht/blur2+kv2x",
    "pusht/red_anchor+kv2x", "pusht/blur2+red_anchor+kv2x", "pushobj/T+blur2+kv2x",
    "pushobj/square+blur2+kv2x",
]  # fmt: skip
MODULES = {
    "medium_maze": "envs.maze", "diverse_maze": "envs.maze", "pusht": "envs.push", "pushobj": "envs.push"
}  # fmt: skip
STATE_DIM = {"medium_maze": 4, "diverse_maze": 4, "pusht": 7, "pushobj": 7}
SIZE = 32


def needs_env(name):
    module = MODULES[envs.get_condition(name).task]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"{module} is not written yet")


def rollout(env, seed=0, steps=2):
    env.set_seed(seed)
    tds = [env.reset()]
    action = torch.linspace(-1, 1, 10).view(5, 2)
    for _ in range(steps):
        tds.append(env.step(tds[-1].clone().set("action", action))["next"])
    return tds


def make_plain(name, **kwargs):
    """The env of condition ``name`` without its shifts (same task, layout, shape)."""
    condition = envs.get_condition(name)
    names = envs.list_conditions(condition.task + "/*")
    unshifted = next(n for n in names if not envs.get_condition(n).shifts)
    return envs.make_env(unshifted, **{**condition.base_kwargs, "image_size": SIZE, **kwargs})


def test_the_28_conditions_of_tables_i_and_ii():
    assert envs.list_conditions("primary") == PRIMARY
    assert envs.list_conditions("compound") == COMPOUND
    assert envs.list_conditions() == envs.list_conditions("all") == PRIMARY + COMPOUND
    for name in PRIMARY + COMPOUND:
        c = envs.get_condition(name)
        assert (c.name, c.table) == (name, "I" if name in PRIMARY else "II")
        assert c.model == c.task and name.startswith(c.task + "/")
        assert c.group == ("compound" if c.table == "II" else c.task)


DAMPING50 = ShiftSpec("DynamicsShift", ("damping", 50.0), "dynamics")
KV2 = ShiftSpec("DynamicsShift", ("k_v", 2.0), "dynamics")
BLUR2 = ShiftSpec("GaussianBlur", (2.0, 13))


@pytest.mark.parametrize(
    "name, kind, base_kwargs, shifts",
    [
        ("medium_maze/none", "none", {"layout": "medium"}, ()),
        ("medium_maze/damping50x", "dynamics", {"layout": "medium"}, (DAMPING50,)),
        ("medium_maze/density0.2x", "dynamics", {"layout": "medium"},
         (ShiftSpec("DynamicsShift", ("density", 0.2), "dynamics"),)),
        ("medium_maze/blur2", "appearance", {"layout": "medium"}, (BLUR2,)),
        ("diverse_maze/unseen_layouts", "task", {"layout": "diverse_test"}, ()),
        ("pushobj/plus", "none", {"shape": "plus"}, ()),
        ("pushobj/small_T", "task", {"shape": "small_T"}, ()),
        ("pusht/snp0.01", "appearance", {"shape": "T"}, (ShiftSpec("SaltAndPepper", (0.01,)),)),
        ("pusht/brightness0.9", "appearance", {"shape": "T"}, (ShiftSpec("Brightness", (0.9,)),)),
        ("pusht/red_block", "appearance", {"shape": "T"}, (ShiftSpec("Recolor", ("block", (255, 0, 0))),)),
        ("pusht/kv2x", "dynamics", {"shape": "T"}, (KV2,)),
        ("pushobj/square+blur2+kv2x", "compound", {"shape": "square"}, (BLUR2, KV2)),
    ],
)  # fmt: skip
def test_names_parse_to_their_shifts(name, kind, base_kwargs, shifts):
    c = envs.get_condition(name)
    assert (c.kind, dict(c.base_kwargs), c.shifts) == (kind, base_kwargs, shifts)


def test_list_conditions_patterns():
    assert len(envs.list_conditions("pusht/*")) == 11
    assert envs.list_conditions("medium_maze/blur2*") == [
        "medium_maze/blur2", "medium_maze/blur2+damping50x", "medium_maze/blur2+density10x"
    ]  # fmt: skip
    with pytest.raises(KeyError):
        envs.list_conditions("nosuch/*")


def test_cube_conditions_are_registered_when_first_named():
    # a fresh interpreter: registration is process-wide
    code = (
        "import sys, envs\n"
        "assert len(envs.list_conditions('all')) == 28 and 'mujoco' not in sys.modules\n"
        "print(envs.list_conditions('cube/*'), envs.get_condition('cube/armgain0.5').kind)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(envs.__file__).parents[1]).stdout
    assert out.strip() == "['cube/none', 'cube/light0.3', 'cube/camera10', 'cube/armgain0.5'] dynamics"


def test_unknown_name_lists_close_matches():
    with pytest.raises(KeyError, match="pusht/kv2x"):
        envs.get_condition("pusht/kv2")
    with pytest.raises(KeyError, match="medium_maze/damping50x"):
        envs.make_env("medium_maze/damping5Ox")


def test_register_condition(monkeypatch):
    monkeypatch.setattr(registry, "_ON_DEMAND", {})
    monkeypatch.setattr(registry, "_CONDITIONS", dict(registry._CONDITIONS))
    monkeypatch.setattr(registry, "_TASKS", dict(registry._TASKS))
    envs.register_task(envs.Task("cube", "envs.cube:CubeEnv", env_kwargs={"env_id": "cube-single"}), overwrite=True)
    light = ShiftSpec("envs.shifts:Brightness", (0.3,))
    cube = Condition("cube/light0.3", "cube", "cube", "IV", "cube", "appearance", {}, (light,))
    envs.register_condition(cube)
    assert envs.list_conditions("cube/*") == ["cube/light0.3"]
    assert envs.get_condition("cube/light0.3").shifts[0].build().factor == 0.3
    assert envs.register_condition("pusht/brightness0.5").shifts == (ShiftSpec("Brightness", (0.5,)),)
    with pytest.raises(ValueError, match="already registered"):
        envs.register_condition("pusht/brightness0.5")
    with pytest.raises(ValueError, match="unknown token"):
        envs.register_condition("pusht/fog3")
    with pytest.raises(ValueError, match="table II"):
        envs.register_condition("pusht/blur2+kv3x")


def test_import_is_cheap():
    heavy = ("torchrl", "mujoco", "pymunk", "envs.maze", "envs.push")
    code = f"import envs, sys; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("name", PRIMARY + COMPOUND)
def test_every_condition_builds_resets_and_steps(name):
    needs_env(name)
    task = envs.get_condition(name).task
    first = rollout(envs.make_env(name, image_size=SIZE))
    again = rollout(envs.make_env(envs.get_condition(name), image_size=SIZE))  # the Condition itself
    shapes = {
        "pixels": ((SIZE, SIZE, 3), torch.uint8), "goal_pixels": ((SIZE, SIZE, 3), torch.uint8),
        "proprio": ((4,), torch.float32), "goal_proprio": ((4,), torch.float32),
        "state": ((STATE_DIM[task],), torch.float32), "goal_state": ((STATE_DIM[task],), torch.float32),
        "success": ((1,), torch.bool), "distance": ((1,), torch.float32),
        "done": ((1,), torch.bool), "terminated": ((1,), torch.bool), "truncated": ((1,), torch.bool),
    }  # fmt: skip
    for i, td in enumerate(first):
        expected = shapes if i == 0 else {**shapes, "reward": ((1,), torch.float32)}
        assert {k: (tuple(td[k].shape), td[k].dtype) for k in expected} == expected
    for a, b in zip(first, again):  # same seed, same observations, through the transforms, by name or Condition
        assert (a.exclude("action") == b.exclude("action")).all()


@pytest.mark.parametrize("name", [n for n in PRIMARY + COMPOUND if envs.get_condition(n).shifts])
def test_shift_changes_only_what_it_names(name):
    needs_env(name)
    condition = envs.get_condition(name)
    reference = rollout(make_plain(name))
    shifted_env, plain_env = envs.make_env(name, image_size=SIZE), make_plain(name)
    shifted, plain = rollout(shifted_env), rollout(plain_env)
    for s, p, r in zip(shifted, plain, reference):  # the unshifted env is untouched by the shifted one
        assert (p == r).all()
    kinds = {s.kind for s in condition.shifts}
    assert torch.equal(shifted[0]["state"], plain[0]["state"])  # same start/goal pairs
    assert torch.equal(shifted[0]["goal_state"], plain[0]["goal_state"])
    moved = not torch.equal(shifted[-1]["state"], plain[-1]["state"])
    assert moved == ("dynamics" in kinds)
    if "appearance" in kinds:
        for key in ("pixels", "goal_pixels"):
            for s, p in zip(shifted, plain):
                assert not torch.equal(s[key], p[key])


@pytest.mark.parametrize(
    "name", ["medium_maze/damping50x", "medium_maze/density10x", "pusht/kv2x", "medium_maze/blur2+density10x"]
)
def test_dynamics_shift_exact_over_resets(name):
    needs_env(name)
    (spec,) = [s for s in envs.get_condition(name).shifts if s.kind == "dynamics"]
    param, factor = spec.args
    nominal = np.asarray(make_plain(name).base_env.dynamics_value(param))
    env = envs.make_env(name, seed=0, image_size=SIZE)
    for _ in range(3):
        env.reset()
        np.testing.assert_allclose(env.base_env.dynamics_value(param), nominal * factor, rtol=1e-12)


@pytest.mark.parametrize("obj", ["agent", "block", "anchor"])
def test_recolour_changes_only_that_object(obj):
    needs_env("pusht/none")
    shifted_env = envs.make_env(f"pusht/red_{obj}", image_size=SIZE)
    (shifted,) = rollout(shifted_env, steps=0)
    (plain,) = rollout(envs.make_env("pusht/none", image_size=SIZE), steps=0)
    nominal = envs.make_env("pusht/none").base_env.render_colors
    assert shifted_env.base_env.render_colors == {**nominal, obj: (255, 0, 0)}
    for key in ("pixels", "goal_pixels"):
        changed = (shifted[key] != plain[key]).any(-1)
        assert changed.any()
        for other, rgb in nominal.items():  # pixels drawn purely in another object's colour stay
            if other != obj:
                assert not changed[(plain[key] == torch.tensor(rgb, dtype=torch.uint8)).all(-1)].any()


@pytest.mark.parametrize("name", ["medium_maze/blur2+damping50x", "pusht/snp0.01"])
def test_reset_to_given_states_through_the_shifts(name):
    needs_env(name)
    env = envs.make_env(name, seed=0, image_size=SIZE)
    start, goal = env.reset()["state"], env.reset()["goal_state"]
    td = env.reset(TensorDict(start_state=start, goal_state=goal))
    assert torch.allclose(td["state"], start) and torch.allclose(td["goal_state"], goal)


def test_a_family_that_fails_to_register_is_tried_again(monkeypatch):
    monkeypatch.setattr(registry, "_ON_DEMAND", {"fake": "envs.no_such_module:register"})
    for _ in range(2):  # the same clear error every time, not "unknown condition" the second time
        with pytest.raises(ModuleNotFoundError, match="no_such_module"):
            registry.get_condition("fake/none")
    assert registry._ON_DEMAND == {"fake": "envs.no_such_module:register"}


def test_a_name_of_known_tokens_outside_the_tables_is_registered_on_demand():
    from envs import get_condition, list_conditions

    blur = get_condition("medium_maze/blur0.57")  # the paper's 2 px at 224 px, on 64 px frames
    assert (blur.table, blur.kind, blur.shifts[0].args) == ("extra", "appearance", (0.57, 5))
    both = get_condition("medium_maze/blur0.57+damping50x")
    assert (both.kind, both.group) == ("compound", "compound")
    assert list_conditions("medium_maze/blur0.57") == ["medium_maze/blur0.57"]
    assert len(list_conditions("primary")) == 21 and len(list_conditions("compound")) == 7  # the tables unchanged
    with pytest.raises(KeyError, match="Did you mean 'medium_maze/blur2'"):
        get_condition("medium_maze/blurr2")  # a typo is not a condition
