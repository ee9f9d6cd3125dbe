import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory):
    """A checkpoint directory holding untrained ``tiny`` ``medium_maze`` and ``pusht`` models (read
    only: tests write their runs elsewhere)."""
    from sandwich_rl import JEPAWorldModel

    root = tmp_path_factory.mktemp("ckpt")
    for name in ("medium_maze", "pusht"):
        JEPAWorldModel("tiny").save(root / name)
    return root
