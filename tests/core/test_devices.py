"""Tensors follow the model's device: a model on another device plans and adapts there.

There is no GPU here, so the device is PyTorch's ``meta`` (shapes without data): anything the
planner or the adapter made on the CPU next to a meta model would raise "Tensor on device cpu is
not on the expected device meta".
"""
import torch
from tensordict import TensorDict
from torch import nn

from sandwich_rl import AdaptationBuffer, JEPAWorldModel, LatentCEMPlanner
from sandwich_rl.adapter import latent_prediction_errors
from sandwich_rl.world_model import device_of


class MetaStandIn(nn.Module):
    """The planner's rollout interface without data-dependent branches (which meta cannot run)."""

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.scale = nn.Parameter(torch.ones(1, device="meta"))
        self.action_statistics = (torch.zeros(config.frameskip, config.action_in, device="meta"),
                                  torch.ones(config.frameskip, config.action_in, device="meta"))

    def encode_action_raw(self, blocks):
        return blocks.flatten(-2) * self.scale

    def rollout(self, z_v, z_p, z_a, horizon, groups=1):
        n = z_a.shape[0]
        return z_v[:, -1:].expand(n, horizon, -1) + z_a[:, -horizon:].sum(-1, keepdim=True), None


def test_cem_makes_its_tensors_on_the_models_device():
    """(bf16 autocast has no meta backend; it runs on the model's device type.)"""
    wm = JEPAWorldModel("tiny").eval()
    planner = LatentCEMPlanner(wm, num_candidates=8, top_k=2, optim_steps=2)
    planner.model = MetaStandIn(wm.config)
    z_v = torch.zeros(1, 3, wm.config.visual_dim, device="meta")
    past = torch.zeros(2, wm.config.frameskip, wm.config.action_in, device="meta")
    goal = torch.zeros(1, wm.config.visual_dim, device="meta")
    plan = planner.optimize(z_v, None, past, goal, None)
    assert plan.device.type == "meta" and plan.shape == (planner.horizon, wm.config.frameskip, wm.config.action_in)
    assert planner.optimize(z_v, None, past, goal, None).device.type == "meta"  # the warm start too
    two = planner.cem(z_v.expand(2, -1, -1), None, past.expand(2, -1, -1, -1), goal.expand(2, -1), None,
                      planner.initial_means(torch.stack([plan, plan]), 2, "meta"), [torch.Generator(), torch.Generator()])
    assert two.device.type == "meta" and two.shape == (2, *plan.shape)  # several episodes at once


def test_observations_from_the_env_go_to_the_models_device():
    wm = JEPAWorldModel("tiny").eval().to("meta")
    assert device_of(wm).type == "meta"
    frame = torch.zeros(16, 16, 3, dtype=torch.uint8)  # the env's, on the CPU
    td = TensorDict(pixels=frame, proprio=torch.zeros(4), goal_pixels=frame, goal_proprio=torch.zeros(4))
    planner = LatentCEMPlanner(wm, num_candidates=8, top_k=2, optim_steps=1)
    assert all(x.device.type == "meta" for x in planner._encode(td) if x is not None)
    buffer = AdaptationBuffer(history=wm.config.history)
    obs = TensorDict(pixels=frame, proprio=torch.zeros(4))
    for step in range(3):
        buffer.add_transition(obs, torch.zeros(5, 2), obs, episode=0, step=step)
    frames, windows = buffer.windows()
    assert latent_prediction_errors(wm, frames, windows).device.type == "meta"
