"""A tiny point-mass TorchRL env with the task keys, for policy and collector tests."""
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase


class MockGoalEnv(EnvBase):
    """A point moved by the mean of each action block, drawn as a bright pixel on a 16 px frame."""

    def __init__(self, size: int = 16):
        super().__init__(batch_size=torch.Size([]))
        self.size = size
        image = (size, size, 3)
        self.observation_spec = Composite(
            pixels=Unbounded(image, dtype=torch.uint8),
            proprio=Unbounded((4,)),
            goal_pixels=Unbounded(image, dtype=torch.uint8),
            goal_proprio=Unbounded((4,)),
        )
        self.action_spec = Bounded(-1.0, 1.0, (5, 2))
        self.reward_spec = Unbounded((1,))
        self.pos = torch.zeros(2)
        self.goal = torch.tensor([0.5, -0.5])
        self.gen = torch.Generator().manual_seed(0)

    def _frame(self, pos):
        img = torch.zeros(self.size, self.size, 3, dtype=torch.uint8)
        ij = ((pos.clamp(-1, 1) + 1) / 2 * (self.size - 1)).round().long()
        img[ij[1], ij[0]] = 255
        return img

    def _obs(self):
        return {
            "pixels": self._frame(self.pos),
            "proprio": torch.cat([self.pos, torch.zeros(2)]),
            "goal_pixels": self._frame(self.goal),
            "goal_proprio": torch.cat([self.goal, torch.zeros(2)]),
        }

    def _reset(self, tensordict=None):
        self.pos = torch.rand(2, generator=self.gen) * 2 - 1
        return TensorDict({**self._obs(), "done": torch.zeros(1, dtype=torch.bool),
                           "terminated": torch.zeros(1, dtype=torch.bool)}, [])

    def _step(self, tensordict):
        self.pos = (self.pos + 0.2 * tensordict["action"].mean(0)).clamp(-1, 1)
        reward = -(self.pos - self.goal).norm().reshape(1)
        return TensorDict({**self._obs(), "reward": reward, "done": torch.zeros(1, dtype=torch.bool),
                           "terminated": torch.zeros(1, dtype=torch.bool)}, [])

    def _set_seed(self, seed):
        self.gen.manual_seed(seed if seed is not None else 0)
        return seed
