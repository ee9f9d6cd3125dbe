"""sandwich-rl: TorchRL-native test-time adaptation of latent world models with Sandwich-Residuals."""
from sandwich_rl.adapter import TestTimeAdapter, latent_prediction_errors
from sandwich_rl.arms import ARM_SPECS, ARMS, UPDATE_SCHEDULES, Arm, ArmSpec, LoRALinear, make_arm
from sandwich_rl.batched import play_episodes
from sandwich_rl.stacked import EpisodeAdam, StackedResiduals
from sandwich_rl.buffer import AdaptationBuffer
from sandwich_rl.config import WorldModelConfig
from sandwich_rl.hardware import choose_dtype, default_dtype, native_bf16
from sandwich_rl.patch_model import PatchWorldModel, load_dinov2
from sandwich_rl.planner import LatentCEMPlanner
from sandwich_rl.policy import AdaptivePlanningPolicy
from sandwich_rl.residuals import ResidualMLP, SandwichResiduals
from sandwich_rl.world_model import CheckpointError, JEPAWorldModel

__version__ = "0.1.0"

__all__ = [
    "ARMS",
    "UPDATE_SCHEDULES",
    "ARM_SPECS",
    "AdaptationBuffer",
    "AdaptivePlanningPolicy",
    "Arm",
    "ArmSpec",
    "CheckpointError",
    "EpisodeAdam",
    "JEPAWorldModel",
    "LatentCEMPlanner",
    "LoRALinear",
    "PatchWorldModel",
    "ResidualMLP",
    "SandwichResiduals",
    "StackedResiduals",
    "TestTimeAdapter",
    "WorldModelConfig",
    "choose_dtype",
    "default_dtype",
    "latent_prediction_errors",
    "load_dinov2",
    "make_arm",
    "native_bf16",
    "play_episodes",
]
