"""Simulators, test-time shifts and the registry of evaluation conditions.

``import envs`` is cheap: the simulators (``envs.maze``, ``envs.push``) and TorchRL are imported
only when an env is built.

Examples:
    >>> import envs
    >>> envs.list_conditions("pusht/red_*")
    ['pusht/red_agent', 'pusht/red_block', 'pusht/red_anchor', 'pusht/red_anchor+kv2x']
    >>> env = envs.make_env("medium_maze/damping50x", seed=0, image_size=32)
"""

from envs.registry import (
    Condition,
    ShiftSpec,
    get_condition,
    list_conditions,
    make_env,
    parse_condition,
    register_condition,
    register_task,
)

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
