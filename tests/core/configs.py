"""Configs past their own validation, for the tests of what the models refuse."""
import copy


def config_with(cfg, **changes):
    """``cfg`` with ``changes``, skipping :class:`~sandwich_rl.WorldModelConfig`'s checks (the model
    or encoder built from it is what is tested)."""
    other = copy.copy(cfg)
    for key, value in changes.items():
        object.__setattr__(other, key, value)
    return other
