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
    "SHIFT_TYPES",
    "ShiftSpec",
    "Task",
    "get_condition",
    "get_task",
    "list_conditions",
    "list_tasks",
    "make_env",
    "parse_condition",
    "register_condition",
    "register_task",
]

KINDS = ("none", "dynamics", "appearance", "task", "compound")
SHIFT_TYPES = {  # the paper's reading of Table III: its primary conditions by the kind of shift
    "dynamics": ("dynamics",),
    "appearance, shape and unshifted": ("appearance", "task", "none"),
}


@dataclass(frozen=True)
class ShiftSpec:
    """A shift transform to build fresh for each env: ``transform(*args)``.

    Args:
        transform (str or callable): a class of ``envs.shifts``, ``"module:Class"`` for one
            defined elsewhere, or the class itself.
        args (tuple): its positional arguments.
        kind (str): ``"appearance"`` or ``"dynamics"``, the condition kind it makes. Defaults to
            ``"appearance"``.

    Examples:
        >>> ShiftSpec("DynamicsShift", ("damping", 50.0)).build()
        DynamicsShift(name='damping', factor=50.0)
    """

    transform: str | Callable
    args: tuple = ()
    kind: str = "appearance"

    def build(self):
        if callable(self.transform):
            return self.transform(*self.args)
        module, _, name = self.transform.rpartition(":")
        return getattr(importlib.import_module(module or "envs.shifts"), name)(*self.args)

    def __repr__(self) -> str:
        name = getattr(self.transform, "__name__", self.transform)
        return f"{name}({', '.join(map(repr, self.args))})"


@dataclass(frozen=True)
class Condition:
    """One evaluation condition: which env to build, with which shifts, scored by which model.

    Args:
        name (str): stable name, e.g. ``"pusht/blur2+kv2x"``.
        task (str): the env family (``medium_maze``, ``diverse_maze``, ``pusht``, ``pushobj``).
        model (str): the checkpoint evaluated on it.
        table (str): the paper table it belongs to (``"I"`` primary, ``"II"`` compound), or
            ``"extra"``: a condition outside the paper's tables, registered on demand from its
            tokens the first time it is named (e.g. ``medium_maze/blur0.57``).
        group (str): the row group of that table: the task, or ``"compound"`` (the paper's tables
            as numbers: ``docs/paper_tables.csv``).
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


@dataclass(frozen=True)
class Task:
    """One benchmark family: what collection, evaluation, the report and the scripts know of it.

    Adding a family is one :func:`register_task` call (``docs/extending.md`` has a worked example).

    Args:
        name (str): the conditions' prefix, e.g. ``"pusht"``.
        env (str or callable): the env class as ``"module:Class"`` (imported only when an env is
            built) or a callable returning an ``EnvBase``; called with ``env_kwargs``, the
            variant's kwargs and ``image_size``.
        model (str): the checkpoint evaluated on it (``CHECKPOINTS/<model>``). Defaults to ``name``.
        env_kwargs (Mapping): keyword arguments of every env of the family.
        variants (Mapping): condition tokens that pick a task variant, e.g.
            ``{"unseen_layouts": {"layout": "diverse_test"}}``: their env keyword arguments.
        train_variants (tuple): the variants the training data covers (collection draws an env of
            one of them per trajectory; empty: the default env). Any other variant a condition
            names is a task shift (kind ``"task"``).
        explorer (str): ``"module:function"``, the collection policy
            ``explorer(envs, rng, num_blocks) -> (env, start_state, next_block)``.
        planning (Mapping): :class:`~sandwich_rl.LatentCEMPlanner` cost options (paper §IV-A).
        goal_source (str or None): ``"module:function"`` giving start/goal pairs,
            ``f(condition, checkpoint_dir) -> env kwargs``; ``None``: the env draws its own.
        simulator (str): tasks sharing a simulator and state layout (``"maze"``, ``"push"``,
            ``"cube"``): scripts that read states (``scripts/diagnostics/push_motion.py``) select by it.
        table_group (bool): the family is a row group of Tables I-II (the report's groups, in
            registration order).
        success (str): ``"module:function"``, the benchmark's success test on states,
            ``f(states, goal_state) -> bool array``, where records must be re-scored with it
            (the push tasks, whose test changed: :func:`envs.benchmark.scored`); empty: none.
        success_tests (Mapping): other success tests every record keeps beside the benchmark's,
            ``{name: "module:function"}``, each ``f(states, goal_state) -> bool array`` (the push
            tasks: ``"block"``, the block-only test); see :func:`envs.benchmark.scored`.
        object_features (str): ``"module:function"`` mapping simulator states ``(..., S)`` to the
            object features a world model's object block is grounded in
            (``recipes/pretrain.py --object-weight``); empty: the task has none.

    Examples:
        >>> from envs import get_task
        >>> task = get_task("pushobj")
        >>> task.train_variants, task.planning["cost"]
        (('T', 'L', 'Z', 'plus'), 'staged')
        >>> task.variant_kwargs("square")
        {'shape': 'square'}
    """

    name: str
    env: str | Callable
    model: str = ""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    variants: Mapping[str, Mapping[str, Any]] = field(default_factory=dict, hash=False)
    train_variants: tuple[str, ...] = ()
    explorer: str = ""
    planning: Mapping[str, Any] = field(default_factory=dict, hash=False)
    goal_source: str | None = None
    simulator: str = ""
    table_group: bool = True
    success: str = ""
    success_tests: Mapping[str, str] = field(default_factory=dict, hash=False)
    object_features: str = ""

    def __post_init__(self):
        if not self.model:
            object.__setattr__(self, "model", self.name)
        unknown = [v for v in self.train_variants if v not in self.variants]
        if unknown:
            raise ValueError(f"task {self.name!r}: train_variants {unknown} are not among its variants {list(self.variants)}")

    def variant_kwargs(self, token: str) -> dict[str, Any]:
        """The env keyword arguments of variant ``token`` (``KeyError`` if it is none)."""
        return dict(self.variants[token])

    def make_env(self, variant: str | None = None, **env_kwargs):
        """One env of the family (no shift), e.g. for collection: ``env_kwargs`` over its own."""
        cls = resolve(self.env)
        return cls(**{**self.env_kwargs, **(self.variants[variant] if variant else {}), **env_kwargs})

    def training_envs(self, image_size: int) -> list:
        """The envs the training data is collected in: one per training variant (or the default env)."""
        return [self.make_env(v, image_size=image_size) for v in self.train_variants or (None,)]


def resolve(target: str | Callable) -> Callable:
    """``"module:attr"`` imported (the registry's lazy references), a callable as it is."""
    if not isinstance(target, str):
        return target
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


_TASKS: dict[str, Task] = {}
_CONDITIONS: dict[str, Condition] = {}

PUSH_SHAPES = ("T", "L", "Z", "plus", "I", "small_T", "square")
TRAIN_SHAPES = ("T", "L", "Z", "plus")  # the PushObj training shapes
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
        table (str): ``"I"``, ``"II"`` or ``"extra"``. Table II conditions are of kind
            ``compound``, and so is an extra one whose shifts are of several kinds.

    Examples:
        >>> parse_condition("medium_maze/damping50x").shifts
        (DynamicsShift('damping', 50.0),)
    """
    task_name, sep, rest = name.partition("/")
    if not sep or task_name not in _TASKS:
        raise ValueError(f"{name!r}: expected '<task>/<tokens>' with a task in {sorted(_TASKS)}.")
    task = _TASKS[task_name]
    base_kwargs = dict(task.env_kwargs)
    shifts, task_tokens = [], []
    for token in rest.split("+"):
        if token == "none":
            continue
        if token in task.variants:
            base_kwargs.update(task.variants[token])
            if token not in task.train_variants:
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
    if table == "II" or (table == "extra" and len(kinds) > 1):
        kind = "compound"
    elif len(kinds) > 1:
        raise ValueError(f"{name!r} mixes {sorted(kinds)}: register it in table II.")
    else:
        kind = kinds.pop() if kinds else "none"
    group = "compound" if kind == "compound" else task_name
    return Condition(name, task_name, task.model, table, group, kind, base_kwargs, tuple(shifts))


def register_task(task: Task, overwrite: bool = False) -> Task:
    """Declares a benchmark family that conditions can name (see :class:`Task`).

    Examples:
        >>> register_task(Task("cube", "envs.cube:CubeEnv"), overwrite=True)  # doctest: +SKIP
    """
    if task.name in _TASKS and not overwrite and _TASKS[task.name] != task:
        raise ValueError(f"task {task.name!r} is already registered (as {_TASKS[task.name]})")
    _TASKS[task.name] = task
    return task


def get_task(name: str) -> Task:
    """The registered :class:`Task` called ``name``.

    Examples:
        >>> get_task("medium_maze").model
        'medium_maze'
    """
    try:
        return _TASKS[name]
    except KeyError:
        raise KeyError(f"unknown task {name!r}; registered: {list(_TASKS)}") from None


def list_tasks() -> list[str]:
    """Names of the registered tasks, in registration order (the report's group order).

    Examples:
        >>> list_tasks()[:4]
        ['medium_maze', 'diverse_maze', 'pushobj', 'pusht']
    """
    return list(_TASKS)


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
    if target is None and name not in _CONDITIONS and family in _TASKS and not any(c in name for c in "*?["):
        try:  # a name of the registry's tokens outside the paper's tables, e.g. "medium_maze/blur0.57"
            _CONDITIONS[name] = parse_condition(name, table="extra")
        except ValueError:
            pass  # not a condition: get_condition names the close matches
        return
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


def make_env(condition: Condition | str, seed: int | None = None, **env_kwargs):
    """Builds the env of a condition: the task's env wrapped in its shifts.

    Args:
        condition (Condition or str): a condition (as :func:`get_condition` gave it), or a
            registered condition name.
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
    if isinstance(condition, str):
        condition = get_condition(condition)
    from torchrl.envs.transforms import Compose

    from envs.shifts import ShiftedEnv

    base = resolve(_TASKS[condition.task].env)(**{**condition.base_kwargs, **env_kwargs})
    env = ShiftedEnv(base, Compose(*(s.build() for s in condition.shifts)))
    if seed is not None:
        env.set_seed(seed)
    return env


_PUSH_PLANNING = {"cost": "staged", "proprio_weight": 1.0}  # the paper gives PushObj's; PushT uses the same
_PUSH_TESTS = {"block": "envs.push:block_success"}  # the benchmark's own is AdaJEPA's joint agent + block test
for _task in (
    Task("medium_maze", "envs.maze:PointMazeEnv", env_kwargs={"layout": "medium"},
         explorer="envs.maze:maze_explorer", planning={"cost": "all", "proprio_weight": 0.0}, simulator="maze"),
    Task("diverse_maze", "envs.maze:PointMazeEnv", env_kwargs={"layout": "diverse_train"},
         variants={"unseen_layouts": {"layout": "diverse_test"}}, explorer="envs.maze:maze_explorer",
         planning={"cost": "all", "proprio_weight": 1.0}, simulator="maze"),
    Task("pushobj", "envs.push:PushEnv", env_kwargs={"shape": "T"},
         variants={shape: {"shape": shape} for shape in PUSH_SHAPES}, train_variants=TRAIN_SHAPES,
         explorer="envs.push_explorer:push_explorer", planning=_PUSH_PLANNING,
         goal_source="envs.benchmark:push_goals", simulator="push",
         success="envs.push:push_success", success_tests=_PUSH_TESTS,
         object_features="envs.push:object_features"),
    Task("pusht", "envs.push:PushEnv", env_kwargs={"shape": "T"}, explorer="envs.push_explorer:push_explorer",
         planning=_PUSH_PLANNING, goal_source="envs.benchmark:push_goals", simulator="push",
         success="envs.push:push_success", success_tests=_PUSH_TESTS, object_features="envs.push:object_features"),
    # OGBench-Cube (Table IV): DINO-WM's objective, the last predicted frame. Its conditions are
    # registered on demand (below), so that "all" stays Tables I and II.
    Task("cube", "envs.cube:CubeEnv", explorer="envs.cube:cube_explorer",
         planning={"cost": "terminal", "proprio_weight": 0.0}, goal_source="envs.benchmark:cube_goals",
         simulator="cube", table_group=False),
):
    register_task(_task)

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
