"""The one registry of evaluation conditions: the 21 rows of Table I and the 7 of Table II.

A condition name is ``<task>/<token>[+<token>...]``; each token is a task variant (a maze layout,
a push shape) or a shift:

========================  ===========================================
token                     meaning
========================  ===========================================
``none``                  no shift
``unseen_layouts``        ``PointMazeEnv(layout="diverse_test")``
``T``, ``L``, ``square``  ``PushEnv(shape=...)`` (pushobj)
``damping50x``            ``DynamicsShift("damping", 50.0)``
``density0.2x``           ``DynamicsShift("density", 0.2)``
``kv2x``                  ``DynamicsShift("k_v", 2.0)``
``blur2``                 ``GaussianBlur(2.0, 13)`` (kernel ``2 * ceil(3 sigma) + 1``)
``snp0.01``               ``SaltAndPepper(0.01)``
``brightness0.9``         ``Brightness(0.9)``
``red_block``             ``Recolor("block", (255, 0, 0))``
========================  ===========================================

Nothing here imports a simulator or TorchRL: ``make_env`` imports the env module it needs.
"""

from __future__ import annotations

import difflib
import fnmatch
import importlib
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Condition",
    "ShiftSpec",
    "get_condition",
    "list_conditions",
    "make_env",
    "parse_condition",
    "register_condition",
    "register_task",
]

KINDS = ("none", "dynamics", "appearance", "task", "compound")


@dataclass(frozen=True)
class ShiftSpec:
    """A shift transform to build fresh for each env: ``transform(*args)``.

    Args:
        transform (str): a class of ``envs.shifts``, or ``"module:Class"`` for one defined
            elsewhere.
        args (tuple): its positional arguments.
        kind (str): ``"appearance"`` or ``"dynamics"``, the condition kind it makes. Defaults to
            ``"appearance"``.

    Examples:
        >>> ShiftSpec("DynamicsShift", ("damping", 50.0)).build()
        DynamicsShift(name='damping', factor=50.0)
    """

    transform: str
    args: tuple = ()
    kind: str = "appearance"

    def build(self):
        module, _, name = self.transform.rpartition(":")
        return getattr(importlib.import_module(module or "envs.shifts"), name)(*self.args)

    def __repr__(self) -> str:
        return f"{self.transform}({', '.join(map(repr, self.args))})"


@dataclass(frozen=True)
class Condition:
    """One evaluation condition: which env to build, with which shifts, scored by which model.

    Args:
        name (str): stable name, e.g. ``"pusht/blur2+kv2x"``.
        task (str): the env family (``medium_maze``, ``diverse_maze``, ``pusht``, ``pushobj``).
        model (str): the checkpoint evaluated on it.
        table (str): the paper table it belongs to (``"I"`` primary, ``"II"`` compound).
        group (str): the row group of that table (``paper/tables.csv``).
        kind (str): ``none``, ``dynamics``, ``appearance``, ``task`` or ``compound``.
        base_kwargs (Mapping): keyword arguments of the task's env class.
        shifts (tuple of ShiftSpec): the transforms, in order.

    Examples:
        >>> from envs import get_condition
        >>> get_condition("pusht/red_anchor+kv2x").shifts
        (Recolor('anchor', (255, 0, 0)), DynamicsShift('k_v', 2.0))
    """

    name: str
    task: str
    model: str
    table: str
    group: str
    kind: str
    base_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    shifts: tuple[ShiftSpec, ...] = ()

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}.")


# task -> (env class as "module:Class", model checkpoint, default env kwargs)
_TASKS: dict[str, tuple[str | Callable, str, dict[str, Any]]] = {
    "medium_maze": ("envs.maze:PointMazeEnv", "medium_maze", {"layout": "medium"}),
    "diverse_maze": ("envs.maze:PointMazeEnv", "diverse_maze", {"layout": "diverse_train"}),
    "pusht": ("envs.push:PushEnv", "pusht", {"shape": "T"}),
    "pushobj": ("envs.push:PushEnv", "pushobj", {"shape": "T"}),
}
_CONDITIONS: dict[str, Condition] = {}

PUSH_SHAPES = ("T", "L", "Z", "plus", "I", "small_T", "square")
TRAIN_SHAPES = ("T", "L", "Z", "plus")
_NUMBER = r"(\d+(?:\.\d+)?)"
RED = (255, 0, 0)


def _dynamics(param: str) -> Callable[[str], ShiftSpec]:
    return lambda factor: ShiftSpec("DynamicsShift", (param, float(factor)), "dynamics")


def _blur(sigma: str) -> ShiftSpec:
    return ShiftSpec("GaussianBlur", (float(sigma), 2 * math.ceil(3 * float(sigma)) + 1))


# (token regex, spec from its groups)
_SHIFT_TOKENS: tuple[tuple[str, Callable[..., ShiftSpec]], ...] = (
    (rf"damping{_NUMBER}x", _dynamics("damping")),
    (rf"density{_NUMBER}x", _dynamics("density")),
    (rf"kv{_NUMBER}x", _dynamics("k_v")),
    (rf"kp{_NUMBER}x", _dynamics("k_p")),
    (rf"blur{_NUMBER}", _blur),
    (rf"snp{_NUMBER}", lambda amount: ShiftSpec("SaltAndPepper", (float(amount),))),
    (rf"brightness{_NUMBER}", lambda factor: ShiftSpec("Brightness", (float(factor),))),
    (r"red_(agent|block|anchor|wall|floor)", lambda obj: ShiftSpec("Recolor", (obj, RED))),
)


def parse_condition(name: str, table: str = "I") -> Condition:
    """Builds the :class:`Condition` a name describes (see the module docstring for the tokens).

    Args:
        name (str): ``<task>/<token>[+<token>...]``.
        table (str): ``"I"`` or ``"II"``. Table II conditions are of kind ``compound``.

    Examples:
        >>> parse_condition("medium_maze/damping50x").shifts
        (DynamicsShift('damping', 50.0),)
    """
    task, sep, rest = name.partition("/")
    if not sep or task not in _TASKS:
        raise ValueError(f"{name!r}: expected '<task>/<tokens>' with a task in {sorted(_TASKS)}.")
    _, model, base_kwargs = _TASKS[task]
    base_kwargs = dict(base_kwargs)
    shifts, task_tokens = [], []
    for token in rest.split("+"):
        if token == "none":
            continue
        if task == "diverse_maze" and token == "unseen_layouts":
            base_kwargs["layout"] = "diverse_test"
            task_tokens.append(token)
            continue
        if task == "pushobj" and token in PUSH_SHAPES:
            base_kwargs["shape"] = token
            if token not in TRAIN_SHAPES:
                task_tokens.append(token)
            continue
        for pattern, spec in _SHIFT_TOKENS:
            match = re.fullmatch(pattern, token)
            if match:
                shifts.append(spec(*match.groups()))
                break
        else:
            raise ValueError(f"{name!r}: unknown token {token!r}.")
    kinds = {s.kind for s in shifts} | ({"task"} if task_tokens else set())
    if table == "II":
        kind = "compound"
    elif len(kinds) > 1:
        raise ValueError(f"{name!r} mixes {sorted(kinds)}: register it in table II.")
    else:
        kind = kinds.pop() if kinds else "none"
    group = "compound" if table == "II" else task
    return Condition(name, task, model, table, group, kind, base_kwargs, tuple(shifts))


def register_task(
    task: str, env: str | Callable, model: str | None = None, **default_kwargs
) -> None:
    """Declares an env family that conditions can name.

    Args:
        task (str): the name prefix, e.g. ``"cube"``.
        env (str or callable): ``"module:Class"`` (imported only by ``make_env``) or a callable
            returning an ``EnvBase``.
        model (str, optional): the checkpoint evaluated on it. Defaults to ``task``.
        **default_kwargs: env keyword arguments of every condition of this task.

    Examples:
        >>> register_task("cube", "envs.cube:CubeEnv")  # doctest: +SKIP
    """
    _TASKS[task] = (env, model or task, dict(default_kwargs))


def register_condition(
    condition: Condition | str, table: str = "I", overwrite: bool = False
) -> Condition:
    """Adds a condition to the registry.

    Args:
        condition (Condition or str): a condition, or a name for :func:`parse_condition`.
        table (str): used when ``condition`` is a name. Defaults to ``"I"``.
        overwrite (bool): replace an existing condition of that name. Defaults to False.

    Examples:
        >>> register_condition("pusht/brightness0.5")  # doctest: +SKIP
        Condition(name='pusht/brightness0.5', task='pusht', ...)
    """
    if isinstance(condition, str):
        condition = parse_condition(condition, table)
    if condition.task not in _TASKS:
        raise KeyError(f"unknown task {condition.task!r}: call register_task first.")
    if condition.name in _CONDITIONS and not overwrite:
        raise ValueError(f"condition {condition.name!r} is already registered.")
    _CONDITIONS[condition.name] = condition
    return condition


# Task families whose conditions are registered the first time one of them is named, so that
# ``import envs`` stays cheap (MuJoCo is imported only then) and ``all`` stays the paper's Tables
# I and II unless a session named such a condition.
_ON_DEMAND = {"cube": "envs.cube:register_cube"}


def _register_on_demand(name: str) -> None:
    family = name.partition("/")[0]
    target = _ON_DEMAND.get(family)
    if target is not None:
        del _ON_DEMAND[family]  # first, since the registering function names its own conditions
        try:
            module, _, function = target.partition(":")
            getattr(importlib.import_module(module), function)()
        except BaseException:
            _ON_DEMAND[family] = target  # not registered: the next call tries again
            raise


def _unknown(name: str) -> KeyError:
    close = difflib.get_close_matches(name, list(_CONDITIONS), n=5, cutoff=0.5)
    hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
    return KeyError(f"unknown condition {name!r}.{hint} See envs.list_conditions().")


def get_condition(name: str) -> Condition:
    """The registered :class:`Condition` called ``name``; ``KeyError`` naming close matches if none.

    Examples:
        >>> get_condition("pusht/kv2x").kind
        'dynamics'
    """
    _register_on_demand(name)
    try:
        return _CONDITIONS[name]
    except KeyError:
        raise _unknown(name) from None


def list_conditions(pattern: str | None = None) -> list[str]:
    """Names of registered conditions, in table order.

    Args:
        pattern (str, optional): ``None`` or ``"all"``: every condition; ``"primary"``: Table I;
            ``"compound"``: Table II; otherwise a glob on names such as ``"pusht/*"`` or
            ``"*blur2*"``. A pattern that matches nothing raises ``KeyError``.

    Examples:
        >>> len(list_conditions("primary")), len(list_conditions("compound"))
        (21, 7)
        >>> list_conditions("medium_maze/d*")
        ['medium_maze/damping50x', 'medium_maze/density0.2x', 'medium_maze/density10x']
    """
    if pattern in (None, "all"):
        return list(_CONDITIONS)
    if pattern == "primary":
        return [n for n, c in _CONDITIONS.items() if c.table == "I"]
    if pattern == "compound":
        return [n for n, c in _CONDITIONS.items() if c.table == "II"]
    _register_on_demand(pattern)
    names = [n for n in _CONDITIONS if fnmatch.fnmatchcase(n, pattern)]
    if not names:
        raise _unknown(pattern)
    return names


def make_env(name: str, seed: int | None = None, **env_kwargs):
    """Builds the env of a condition: the task's env wrapped in its shifts.

    Args:
        name (str): a registered condition name.
        seed (int, optional): passed to ``env.set_seed`` (start/goal sampling and shift noise).
        **env_kwargs: env keyword arguments (e.g. ``image_size=32``), over the condition's own.

    Returns:
        an :class:`envs.shifts.ShiftedEnv` (a ``TransformedEnv``); its transform is a ``Compose``
        of the condition's shifts, empty for ``*/none``.

    Examples:
        >>> env = make_env("pusht/blur2+kv2x", seed=0, image_size=32)
        >>> env.reset()["pixels"].shape
        torch.Size([32, 32, 3])
    """
    condition = get_condition(name)
    from torchrl.envs.transforms import Compose

    from envs.shifts import ShiftedEnv

    env_cls, _, _ = _TASKS[condition.task]
    if isinstance(env_cls, str):
        module, _, attr = env_cls.partition(":")
        env_cls = getattr(importlib.import_module(module), attr)
    base = env_cls(**{**condition.base_kwargs, **env_kwargs})
    env = ShiftedEnv(base, Compose(*(s.build() for s in condition.shifts)))
    if seed is not None:
        env.set_seed(seed)
    return env


PRIMARY = (
    "medium_maze/none",
    "medium_maze/damping50x",
    "medium_maze/density0.2x",
    "medium_maze/density10x",
    "medium_maze/blur2",
    "diverse_maze/unseen_layouts",
    "pushobj/T",
    "pushobj/L",
    "pushobj/Z",
    "pushobj/plus",
    "pushobj/I",
    "pushobj/small_T",
    "pushobj/square",
    "pusht/none",
    "pusht/blur2",
    "pusht/snp0.01",
    "pusht/brightness0.9",
    "pusht/red_agent",
    "pusht/red_block",
    "pusht/red_anchor",
    "pusht/kv2x",
)
COMPOUND = (
    "medium_maze/blur2+damping50x",
    "medium_maze/blur2+density10x",
    "pusht/blur2+kv2x",
    "pusht/red_anchor+kv2x",
    "pusht/blur2+red_anchor+kv2x",
    "pushobj/T+blur2+kv2x",
    "pushobj/square+blur2+kv2x",
)
for _name in PRIMARY:
    register_condition(_name, table="I")
for _name in COMPOUND:
    register_condition(_name, table="II")
