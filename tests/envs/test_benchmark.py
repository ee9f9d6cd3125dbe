import numpy as np
import pytest

from envs.benchmark import scored, success_tests


def _state(agent, block):
    return [*agent, *block, 0.0, 0.0]


GOAL = _state((100.0, 100.0), (300.0, 300.0, 1.0))
BLOCK_THERE_AGENT_NOT = _state((300.0, 100.0), (300.0, 300.0, 1.0))


def test_push_records_keep_the_block_only_test_beside_the_benchmarks():
    assert success_tests("pusht", [GOAL, BLOCK_THERE_AGENT_NOT], GOAL) == {"block": True}
    # sticky over the states after each block; the start state itself does not count
    assert success_tests("pushobj", [GOAL, _state((0, 0), (0, 0, 0))], GOAL) == {"block": False}
    assert success_tests("diverse_maze", [[0.0] * 4], [0.0] * 4) == {}


def test_old_push_records_are_rescored_with_adajepas_test_and_marked():
    old = {"condition": "pusht/kv2x", "success": True, "goal_state": GOAL, "states": [GOAL, BLOCK_THERE_AGENT_NOT]}
    r = scored(old)
    assert (r["success"], r["success_tests"], r["success_rescored"]) == (False, {"block": True}, True)
    reached = scored({**old, "states": [BLOCK_THERE_AGENT_NOT, BLOCK_THERE_AGENT_NOT, GOAL]})
    assert reached["success"] is True
    new = {**old, "success_tests": {"block": True}}
    assert scored(new) is new  # written under the current test: as it is
    maze = {"condition": "medium_maze/none", "success": True, "goal_state": [0.0] * 4, "states": [[1.0] * 4] * 2}
    assert scored(maze) is maze


@pytest.mark.parametrize("condition", ["pusht/none", "pushobj/I"])
def test_every_push_condition_has_both_tests(condition):
    r = scored({"condition": condition, "success": False, "goal_state": GOAL, "states": [GOAL, GOAL]})
    assert r["success"] and r["success_tests"] == {"block": False}
    assert np.asarray(r["states"]).shape == (2, 7)
