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


@pytest.fixture
def cpu_reports(monkeypatch):
    """Makes torch report another kind of CPU to the dtype defaults (``sandwich_rl.hardware``):
    ``cpu_reports("AVX2")``, ``cpu_reports("AVX512", amx=True)``."""

    def report(capability, amx=False, avx512_bf16=False):
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)

    return report
