"""The done flags every simulator here returns from ``_reset`` and ``_step``, and the shared ``_step``.

One place for them, so the three simulators agree: success is reported every step, and it ends an
episode (``terminated``) only when the env was built with ``terminate_on_success``. TorchRL forbids
``done`` right after a reset, so a start already inside the goal radius terminates at step 1.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase


def reset_output(obs: dict, device: torch.device | str | None = None) -> TensorDict:
    """``obs`` with ``done`` / ``terminated`` / ``truncated`` all false."""
    false = torch.zeros(1, dtype=torch.bool, device=device)
    return TensorDict({**obs, "done": false, "terminated": false.clone(), "truncated": false.clone()},
                      batch_size=[], device=device)


def step_output(obs: dict, terminate_on_success: bool, device: torch.device | str | None = None) -> TensorDict:
    """``obs`` (which holds ``success``) with its reward (= success) and done flags."""
    success = obs["success"]
    terminated = success.clone() if terminate_on_success else torch.zeros_like(success)
    return TensorDict({**obs, "reward": success.float(), "done": terminated.clone(), "terminated": terminated,
                       "truncated": torch.zeros_like(success)}, batch_size=[], device=device)


def play_block(env, tensordict: TensorDictBase, device: torch.device | str | None = None) -> TensorDict:
    """The ``_step`` of every simulator here: play ``tensordict["action"]`` (``(frameskip, d)``, or
    the same flattened) one low-level step per row through ``env.step_low_level``, then report
    ``env._observation()``."""
    actions = tensordict["action"].detach().cpu().double().numpy()
    for action in actions.reshape(-1, env.action_spec.shape[-1]):
        env.step_low_level(action)
    return step_output(env._observation(), env.terminate_on_success, device)
