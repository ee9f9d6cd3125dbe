"""Adaptation arms: which parameters test-time adaptation may change, and at what learning rate.

=====================  ==========================================================  ===========
arm                    trainable parameters                                         lr
=====================  ==========================================================  ===========
``frozen``             none                                                         —
``predlast``           last predictor block + final LayerNorm; encoder proj. head   5e-4; 1e-5
``predfirst``          first predictor block; encoder projection head               5e-4; 1e-5
``lora``               rank-8 adapters on every ``nn.Linear`` of predictor and head 1e-3
``sandwich``           Sandwich-Residuals (99,520 with proprio, 99,310 without)     1e-2 / 5e-4
``sandwich-no-action`` Sandwich without ``r_a``                                     1e-2 / 5e-4
``sandwich-no-out``    Sandwich without ``r_v_out``, ``r_p_out``                    1e-2 / 5e-4
``sandwich-no-in``     Sandwich without ``r_a``, ``r_v_in``                         1e-2 / 5e-4
``sandwich-adajepa``   Sandwich, stepped in AdaJEPA's loop (below)                  1e-2 / 5e-4
``sandwich-init1e-2``  Sandwich, MLP residuals' last layer at std 1e-2 (not 1e-4)   1e-2 / 5e-4
=====================  ==========================================================  ===========

AdaJEPA's arms (``predlast``, ``predfirst``, ``lora``) are, as in AdaJEPA's code, stepped with the
predictor in train mode (dropout on) and a fresh Adam each call; they change pretrained weights,
so :func:`make_arm` gives them a deep copy and the caller's model is never modified. Sandwich arms
step with the frozen model in eval mode and keep their Adam state through an episode
(``sandwich-adajepa``: the same residuals in AdaJEPA's loop, the paper's reading of "the same
update schedule"). :data:`ARM_SPECS` holds all of this per arm. LoRA's
rank and learning rate are not given by the paper: rank 8 (alpha 16) and 1e-3 are our choice.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field

import torch
from torch import nn

from sandwich_rl.residuals import SandwichResiduals
from sandwich_rl.world_model import JEPAWorldModel

__all__ = ["Arm", "ArmSpec", "ARM_SPECS", "ARMS", "BATCHABLE_ARMS", "LoRALinear", "make_arm"]

PRED_LR, HEAD_LR = 5e-4, 1e-5
LINEAR_LR, MLP_LR = 1e-2, 5e-4
LORA_LR, LORA_RANK, LORA_ALPHA = 1e-3, 8, 16.0


@dataclass(frozen=True)
class ArmSpec:
    """What an arm adapts and how: one entry of :data:`ARM_SPECS`, read by :func:`make_arm`, the
    episode batcher and the report instead of tests on the arm's name.

    Attributes:
        name: the arm's name (``--arms`` on the command line, ``record["arm"]``).
        label: its column in the report's tables.
        kind: ``"frozen"`` (nothing), ``"sandwich"`` (residuals around the frozen model),
            ``"block"`` (a predictor block and the encoder's head, AdaJEPA) or ``"lora"``.
        adapts: what changes at test time, in words.
        lrs: Adam learning rate of each parameter group.
        fresh_optimizer: a new Adam for every step (AdaJEPA's schedule) rather than one per episode.
        train_mode: the predictor is in train mode (dropout on) during an adaptation step, as in
            AdaJEPA's loop; otherwise the frozen model stays in eval mode.
        batchable: the arm's episodes can share one predictor batch (the pretrained weights stay
            the same in every episode: :func:`sandwich_rl.batched.play_episodes`).
        ablation: a Sandwich ablation (the report's ablation table, not the main ones).
        follows_schedule: the arm's update schedule is set by :func:`make_arm`'s
            ``update_schedule`` (the Sandwich family; an AdaJEPA arm and ``sandwich-adajepa``
            always step in AdaJEPA's loop).
        options: the builder's arguments (``block``: ``"first"``/``"last"``; Sandwich: which
            residuals are kept, as :class:`~sandwich_rl.SandwichResiduals` flags).

    Examples:
        >>> from sandwich_rl import ARM_SPECS
        >>> ARM_SPECS["predfirst"].fresh_optimizer, ARM_SPECS["sandwich"].fresh_optimizer
        (True, False)
        >>> [name for name, spec in ARM_SPECS.items() if spec.batchable][:2]
        ['frozen', 'sandwich']
    """

    name: str
    label: str
    kind: str
    adapts: str
    lrs: tuple[float, ...] = ()
    fresh_optimizer: bool = False
    train_mode: bool = False
    batchable: bool = False
    ablation: bool = False
    options: tuple[tuple[str, object], ...] = ()
    follows_schedule: bool = False


UPDATE_SCHEDULES = ("adajepa", "episode")
"""How a Sandwich arm steps: ``"adajepa"``, AdaJEPA's loop (a fresh Adam every step, the predictor
in train mode: the paper's, whose Sandwich arm was added to AdaJEPA's code), or ``"episode"``, one
Adam per episode with the frozen model in eval mode."""


def _sandwich(name: str, label: str, adapts: str, **flags) -> ArmSpec:
    return ArmSpec(name, label, "sandwich", adapts, (LINEAR_LR, MLP_LR), batchable=True,
                   ablation=bool(flags), options=tuple(sorted(flags.items())), follows_schedule=True)


_ADAJEPA = dict(fresh_optimizer=True, train_mode=True)  # AdaJEPA's update loop (the module docstring)


_SPECS = (
    ArmSpec("frozen", "Frozen", "frozen", "nothing", batchable=True),
    ArmSpec("predlast", "pl", "block", "last predictor block + final LayerNorm; encoder projection head",
            (PRED_LR, HEAD_LR), options=(("block", "last"),), **_ADAJEPA),
    ArmSpec("predfirst", "pf", "block", "first predictor block; encoder projection head",
            (PRED_LR, HEAD_LR), options=(("block", "first"),), **_ADAJEPA),
    ArmSpec("lora", "LoRA", "lora", f"rank-{LORA_RANK} adapters on every nn.Linear of predictor and head",
            (LORA_LR,), **_ADAJEPA),
    _sandwich("sandwich", "Ours", "Sandwich-Residuals r_a, r_v_in, r_v_out, r_p_out"),
    ArmSpec("sandwich-adajepa", "Ours†", "sandwich", "Sandwich-Residuals, stepped in AdaJEPA's loop",
            (LINEAR_LR, MLP_LR), **_ADAJEPA),
    # The paper's N(0, 1e-4) for the MLP residuals' last layer read as a variance (std 1e-2), not a std.
    ArmSpec("sandwich-init1e-2", "Ours (σ=1e-2)", "sandwich", "Sandwich-Residuals, MLP last layers at std 1e-2",
            (LINEAR_LR, MLP_LR), batchable=True, options=(("init_std", 1e-2),), follows_schedule=True),
    _sandwich("sandwich-no-action", "−r_a", "Sandwich without r_a", action=False),
    _sandwich("sandwich-no-out", "−r_out", "Sandwich without r_v_out, r_p_out", outputs=False),
    _sandwich("sandwich-no-in", "−r_in", "Sandwich without r_a, r_v_in", inputs=False),
)
ARM_SPECS: dict[str, ArmSpec] = {spec.name: spec for spec in _SPECS}
"""Every arm, in the order the report's tables show them."""
ARMS = tuple(ARM_SPECS)
BATCHABLE_ARMS = tuple(name for name, spec in ARM_SPECS.items() if spec.batchable)


@dataclass
class Arm:
    """A world model ready for adaptation and the parameters adaptation may change.

    Attributes:
        name: the arm's name (see :data:`ARMS`).
        model: the model the planner and the adapter use (the caller's model for ``frozen`` and
            Sandwich arms, with residuals attached for the latter; a private copy otherwise).
        param_groups: Adam parameter groups ``{"params": [...], "lr": float}``.
        fresh_optimizer: build a new Adam for every step (AdaJEPA) instead of once per episode.
        train_modules: modules switched to train mode during an adaptation step.

    Examples:
        >>> import torch
        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig, make_arm
        >>> arm = make_arm("sandwich", JEPAWorldModel(WorldModelConfig.preset("tiny")))
        >>> arm.num_trainable, [group["lr"] for group in arm.param_groups]
        (99520, [0.01, 0.0005])
        >>> with torch.no_grad():
        ...     _ = arm.parameters()[0].add_(1.0)
        >>> arm.reset()  # back to the values it was built with, bitwise
        >>> make_arm("frozen", arm.model).adapts
        False
    """

    name: str
    model: JEPAWorldModel
    param_groups: list[dict] = field(default_factory=list)
    fresh_optimizer: bool = False
    train_modules: tuple[nn.Module, ...] = ()

    def __post_init__(self):
        self._initial = [p.detach().clone() for p in self.parameters()]

    def parameters(self) -> list[nn.Parameter]:
        return [p for group in self.param_groups for p in group["params"]]

    @property
    def num_trainable(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def adapts(self) -> bool:
        return bool(self.param_groups)

    @property
    def update_schedule(self) -> str | None:
        """``"adajepa"`` (a fresh Adam every step, the predictor in train mode), ``"episode"``
        (one Adam per episode, eval mode), or ``None`` for an arm that adapts nothing."""
        if not self.adapts:
            return None
        return "adajepa" if self.fresh_optimizer else "episode"

    def reset(self) -> None:
        """Restores every trainable parameter to its value when the arm was built (bitwise)."""
        with torch.no_grad():
            for p, init in zip(self.parameters(), self._initial):
                p.copy_(init)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The arm's trainable parameters, keyed by their name inside ``model``."""
        ids = {id(p) for p in self.parameters()}
        return {n: p.detach().clone() for n, p in self.model.named_parameters() if id(p) in ids}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        own = dict(self.state_dict())
        if set(own) != set(state):
            raise ValueError(
                f"arm {self.name!r} parameters do not match: missing {sorted(set(own) - set(state))}, "
                f"unexpected {sorted(set(state) - set(own))}"
            )
        params = dict(self.model.named_parameters())
        with torch.no_grad():
            for name, value in state.items():
                if params[name].shape != value.shape:
                    raise ValueError(f"{name}: expected shape {tuple(params[name].shape)}, got {tuple(value.shape)}")
                params[name].copy_(value)

    def set_initial_state(self) -> None:
        """Makes the current parameter values the ones :meth:`reset` restores."""
        self._initial = [p.detach().clone() for p in self.parameters()]


class LoRALinear(nn.Module):
    """A frozen ``nn.Linear`` plus a trainable low-rank update ``(alpha / r) · B A x`` (B = 0 at init).

    Examples:
        >>> import torch
        >>> layer = LoRALinear(torch.nn.Linear(8, 4), rank=2)
        >>> [name for name, p in layer.named_parameters() if p.requires_grad]
        ['lora_a', 'lora_b']
        >>> x = torch.randn(3, 8)
        >>> torch.equal(layer(x), layer.base(x))  # B = 0: the identity until it is trained
        True
    """

    def __init__(self, base: nn.Linear, rank: int = LORA_RANK, alpha: float = LORA_ALPHA):
        super().__init__()
        self.base = base.requires_grad_(False)
        self.scale = alpha / rank
        self.lora_a = nn.Parameter(torch.empty(rank, base.in_features))
        self.lora_b = nn.Parameter(torch.zeros(base.out_features, rank))
        nn.init.kaiming_uniform_(self.lora_a, a=math.sqrt(5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.base(x) + self.scale * ((x @ self.lora_a.t()) @ self.lora_b.t())


def _inject_lora(module: nn.Module) -> list[nn.Parameter]:
    params = []
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear):
            lora = LoRALinear(child)
            setattr(module, name, lora)
            params += [lora.lora_a, lora.lora_b]
        else:
            params += _inject_lora(child)
    return params


def make_arm(name: str, world_model: JEPAWorldModel, *, init_seed: int = 0, update_schedule: str | None = None,
             **residual_kwargs) -> Arm:
    """Builds an adaptation arm around a pretrained world model.

    The world model's own parameters are frozen (``requires_grad_(False)``).

    Args:
        name: one of :data:`ARMS` (see :data:`ARM_SPECS`).
        world_model: the pretrained model.
        init_seed: seed of the new parameters' random init (residual MLPs, LoRA ``A``), drawn
            without touching the global RNG, so an arm is the same whatever ran before it.
        update_schedule: one of :data:`UPDATE_SCHEDULES` for the arms that follow one
            (:attr:`ArmSpec.follows_schedule`); ``None``: the spec's own (``"episode"`` for the
            Sandwich family). The benchmark's recipes play ``"adajepa"``, the paper's.
        **residual_kwargs: extra :class:`SandwichResiduals` arguments for Sandwich arms.

    Examples:
        >>> from sandwich_rl import JEPAWorldModel, WorldModelConfig
        >>> wm = JEPAWorldModel(WorldModelConfig.preset("tiny"))
        >>> make_arm("sandwich", wm).num_trainable
        99520
        >>> make_arm("frozen", wm).num_trainable
        0
        >>> arm = make_arm("sandwich", wm, update_schedule="adajepa")
        >>> arm.fresh_optimizer, arm.update_schedule
        (True, 'adajepa')
    """
    if name not in ARMS:
        raise ValueError(f"unknown arm {name!r}; choose from {list(ARMS)}")
    if update_schedule is not None and update_schedule not in UPDATE_SCHEDULES:
        raise ValueError(f"update_schedule must be one of {UPDATE_SCHEDULES}, got {update_schedule!r}")
    spec = ARM_SPECS[name]
    if spec.follows_schedule and update_schedule is not None:
        adajepa = update_schedule == "adajepa"
        spec = dataclasses.replace(spec, fresh_optimizer=adajepa, train_mode=adajepa)
    world_model.requires_grad_(False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(init_seed)
        return _build_arm(spec, world_model, residual_kwargs)


def _build_arm(spec: ArmSpec, world_model: JEPAWorldModel, residual_kwargs: dict) -> Arm:
    name = spec.name
    options = dict(spec.options)
    if spec.kind == "frozen":
        return Arm(name, world_model)
    if spec.kind == "sandwich":
        cfg = world_model.config
        residuals = SandwichResiduals(
            cfg.visual_dim, cfg.proprio_dim if cfg.has_proprio else 0, cfg.action_dim, **{**options, **residual_kwargs}
        )
        linear_lr, mlp_lr = spec.lrs
        groups = [
            {"params": residuals.linear_parameters(), "lr": linear_lr},
            {"params": residuals.mlp_parameters(), "lr": mlp_lr},
        ]
        model = world_model.with_residuals(residuals)
        return Arm(name, model, [g for g in groups if g["params"]], fresh_optimizer=spec.fresh_optimizer,
                   train_modules=(model.predictor,) if spec.train_mode else ())

    model = copy.deepcopy(world_model)
    model.checkpoint_hash = world_model.checkpoint_hash
    predictor = model.predictor
    head = getattr(model.image_encoder, "head", None)
    if spec.kind == "lora":
        params = _inject_lora(predictor) + (_inject_lora(head) if head is not None else [])
        groups = [{"params": params, "lr": spec.lrs[0]}]
    else:
        last = options["block"] == "last"
        pred_params = list((predictor.blocks[-1] if last else predictor.blocks[0]).parameters())
        if last:  # the predictor's output stage: its last block, final norm and an object-dynamics MLP
            pred_params += list(predictor.norm.parameters())
            pred_params += list(getattr(predictor, "object_dynamics", nn.Identity()).parameters())
            pred_params += list(getattr(predictor, "proprio_dynamics", nn.Identity()).parameters())
        pred_lr, head_lr = spec.lrs
        groups = [{"params": pred_params, "lr": pred_lr}]
        if head is not None:
            groups.append({"params": list(head.parameters()), "lr": head_lr})
    for group in groups:
        for p in group["params"]:
            p.requires_grad_(True)
    return Arm(name, model, groups, fresh_optimizer=spec.fresh_optimizer,
               train_modules=(predictor,) if spec.train_mode else ())
