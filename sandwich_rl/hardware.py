"""Which dtype a device computes fastest: bf16 only where the processor computes it natively.

On a CPU torch computes bf16 matrix products natively with AMX or AVX-512 BF16; elsewhere (AVX2,
AVX-512 without BF16, ARM) it emulates them, and a bf16 matrix product can run 80x slower than the
fp32 one (a CEM cycle ~7x slower), where with AMX a cycle is 1.8x faster than fp32
(docs/results.md, planning cost). :func:`native_bf16` reads what torch reports of the device
(``torch.backends.cpu.get_cpu_capability()``, ``torch.cpu._is_amx_tile_supported()``,
``torch.cpu._is_avx512_bf16_supported()``; ``torch.cuda.is_bf16_supported()`` on a GPU), and
:func:`choose_dtype` turns a request (``"auto"``, ``"float32"``, ``"bfloat16"``) into a dtype with
it: the planner's (``--planning-dtype``, the ``cpu`` preset) and training autocast's
(``--autocast``) defaults both come from here.
"""
from __future__ import annotations

import logging
import platform
import warnings
from pathlib import Path

import torch

__all__ = ["DTYPE_REQUESTS", "choose_dtype", "default_dtype", "describe", "native_bf16"]

log = logging.getLogger(__name__)

DTYPE_REQUESTS = ("auto", "float32", "bfloat16")
EMULATED_BF16_COST = ("expect it several times slower than float32 (on an AVX2 CPU a CEM cycle took ~7x "
                      "its fp32 time and a bf16 matrix product ~80x)")


def native_bf16(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """Whether ``device`` computes bf16 natively, and why, as torch reports it.

    Examples:
        >>> native, reason = native_bf16("cpu")
        >>> reason.startswith("this CPU has " + ("native bf16" if native else "no native bf16"))
        True
        >>> native_bf16("meta")
        (False, 'no native bf16 on meta')
    """
    device = torch.device(device)
    if device.type == "cpu":
        capability = torch.backends.cpu.get_cpu_capability()
        if torch.cpu._is_amx_tile_supported():
            return True, f"this CPU has native bf16 (AMX, {capability})"
        if torch.cpu._is_avx512_bf16_supported():
            return True, f"this CPU has native bf16 (AVX-512 BF16, {capability})"
        return False, f"this CPU has no native bf16 ({capability}, without AVX-512 BF16 or AMX)"
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
        if torch.cuda.is_bf16_supported(including_emulation=False):
            return True, f"{name} has native bf16"
        return False, f"{name} has no native bf16"
    return False, f"no native bf16 on {device.type}"


def default_dtype(device: str | torch.device = "cpu") -> torch.dtype:
    """``torch.bfloat16`` where ``device`` computes it natively (:func:`native_bf16`), else ``torch.float32``."""
    return torch.bfloat16 if native_bf16(device)[0] else torch.float32


def describe(device: str | torch.device = "cpu") -> str:
    """The device's kind in one line, for benchmark output: its model, its capability and whether
    bf16 is native, so a reader knows which kind of machine a figure came from.

    Examples:
        >>> "native bf16 (" in describe("cpu")
        True
    """
    device = torch.device(device)
    reason = native_bf16(device)[1]
    if device.type != "cpu":
        return reason
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        info = []
    name = next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")),
                platform.processor() or "unknown CPU")
    return f"{name}: {reason.removeprefix('this CPU has ')}"


def _can_run_bf16(device: torch.device) -> bool:
    if device.type == "cpu":
        return True  # emulated where not native: slow, but it runs
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported(including_emulation=True)
    return torch.amp.is_autocast_available(device.type)


def choose_dtype(requested: str, device: str | torch.device = "cpu", purpose: str = "planning",
                 hint: str = "") -> torch.dtype:
    """The dtype to run ``purpose`` in on ``device``, for a request of :data:`DTYPE_REQUESTS`.

    ``"auto"`` is :func:`default_dtype`, logged with its reason. An explicit ``"bfloat16"`` on a
    device that only emulates it still runs, with a warning naming the expected slowdown (and
    ``hint``, e.g. the option that avoids it); on a device that cannot run it at all it is refused.

    Args:
        requested: ``"auto"``, ``"float32"`` or ``"bfloat16"``.
        device: where the computation runs.
        purpose: what runs in the dtype, for the messages (``"planning"``, ``"training autocast"``).
        hint: appended to the warning about emulated bf16.

    Raises:
        ValueError: an unknown request, or bf16 on a device that cannot run it (named).

    Examples:
        >>> choose_dtype("float32")
        torch.float32
        >>> choose_dtype("auto") == default_dtype("cpu")
        True
        >>> choose_dtype("bfloat16", "meta")
        Traceback (most recent call last):
        ...
        ValueError: planning in bfloat16: the device meta cannot run bf16 (no native bf16 on meta); use float32
    """
    if requested not in DTYPE_REQUESTS:
        raise ValueError(f"{purpose} dtype must be one of {DTYPE_REQUESTS}, got {requested!r}")
    device = torch.device(device)
    native, reason = native_bf16(device)
    if requested == "auto":
        dtype = torch.bfloat16 if native else torch.float32
        log.info("%s in %s: %s", purpose, str(dtype).removeprefix("torch."), reason)
        return dtype
    if requested == "float32":
        return torch.float32
    if not _can_run_bf16(device):
        raise ValueError(f"{purpose} in bfloat16: the device {device} cannot run bf16 ({reason}); use float32")
    if not native:
        warnings.warn(f"{purpose} in bfloat16 although {reason}: {EMULATED_BF16_COST}"
                      + (f"; {hint}" if hint else ""), stacklevel=2)
    return torch.bfloat16
