"""docs/extending.md's worked example runs as written, on a copy of the registry."""
import re
from pathlib import Path

import pytest

from envs import registry

DOC = Path(__file__).resolve().parents[2] / "docs" / "extending.md"


def test_the_worked_example_registers_a_task_and_a_shift_that_build(monkeypatch):
    for name in ("_TASKS", "_CONDITIONS"):
        monkeypatch.setattr(registry, name, dict(getattr(registry, name)))
    code = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(code) == 1
    exec(compile(code[0], str(DOC), "exec"), {"__name__": "extending_example"})
    assert registry.list_conditions("pushl/*") == ["pushl/none", "pushl/kv2x", "pushl/contrast0.5"]
    assert registry.get_condition("pushl/kv2x").kind == "dynamics"
    assert registry.get_condition("pushl/none").base_kwargs == {"shape": "L"}
    assert not registry.get_task("pushl").table_group
    with pytest.raises(ValueError, match="already registered"):
        registry.register_task(registry.Task("pushl", "envs.push:PushEnv"))


def test_every_registered_task_names_what_the_recipes_need():
    for name in registry.list_tasks():
        task = registry.get_task(name)
        assert callable(registry.resolve(task.explorer)), name
        assert task.goal_source is None or callable(registry.resolve(task.goal_source)), name
        assert set(task.planning) >= {"cost", "proprio_weight"}, name
