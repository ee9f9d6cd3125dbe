"""Simulators, test-time shifts and the registry of benchmark tasks and evaluation conditions.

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
    Task,
    get_condition,
    get_task,
    list_conditions,
    list_tasks,
    make_env,
    parse_condition,
    register_condition,
    register_task,
)

__all__ = [
    "Condition",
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
