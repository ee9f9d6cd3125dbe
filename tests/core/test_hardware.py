"""The dtype defaults follow what torch reports of the processor: bf16 only where it is native."""
import logging

import pytest
import torch

from sandwich_rl.evaluation import EVAL_PRESETS, EvalSettings
from sandwich_rl.hardware import choose_dtype, default_dtype, describe, native_bf16


@pytest.mark.parametrize("reports, native, named", [
    (dict(capability="AVX2"), False, "no native bf16 (AVX2"),
    (dict(capability="AVX512"), False, "no native bf16 (AVX512"),
    (dict(capability="AVX512", avx512_bf16=True), True, "native bf16 (AVX-512 BF16, AVX512)"),
    (dict(capability="AVX512", amx=True, avx512_bf16=True), True, "native bf16 (AMX, AVX512)"),
])
def test_bf16_is_the_default_only_where_the_cpu_computes_it_natively(cpu_reports, reports, native, named):
    cpu_reports(**reports)
    is_native, reason = native_bf16("cpu")
    assert is_native is native and named in reason and named in describe("cpu")
    assert default_dtype("cpu") == (torch.bfloat16 if native else torch.float32)
    assert choose_dtype("auto") == default_dtype("cpu")


def test_the_choice_and_its_reason_are_logged(cpu_reports, caplog):
    cpu_reports("AVX2")
    with caplog.at_level(logging.INFO, logger="sandwich_rl.hardware"):
        settings = EVAL_PRESETS["cpu"].resolve()
    assert settings.planning_dtype == "float32" and settings.autocast_dtype is None
    assert "planning in float32: this CPU has no native bf16 (AVX2, without AVX-512 BF16 or AMX)" in caplog.text
    cpu_reports("AVX512", amx=True)
    with caplog.at_level(logging.INFO, logger="sandwich_rl.hardware"):
        assert EVAL_PRESETS["cpu"].resolve().autocast_dtype == torch.bfloat16
    assert "planning in bfloat16: this CPU has native bf16 (AMX, AVX512)" in caplog.text


def test_an_explicit_bf16_on_a_cpu_that_emulates_it_runs_with_a_warning(cpu_reports):
    cpu_reports("AVX2")
    with pytest.warns(UserWarning, match=r"planning in bfloat16 although this CPU has no native bf16 \(AVX2.*"
                                         r"several times slower than float32.*~7x.*; pass float32"):
        assert choose_dtype("bfloat16", hint="pass float32") == torch.bfloat16
    assert choose_dtype("float32") == torch.float32


def test_unknown_dtypes_and_bf16_where_it_cannot_run_are_refused():
    with pytest.raises(ValueError, match=r"planning dtype must be one of \('auto', 'float32', 'bfloat16'\), got 'float16'"):
        choose_dtype("float16")
    with pytest.raises(ValueError, match="the device meta cannot run bf16"):
        choose_dtype("bfloat16", "meta")
    assert choose_dtype("auto", "meta") == torch.float32


def test_auto_is_never_recorded():
    """The records carry the dtype the episodes were planned in, so grids stay comparable."""
    with pytest.raises(ValueError, match="resolve"):
        EvalSettings(episodes=1, seeds=(0,), planning_dtype="auto").autocast_dtype
    assert EvalSettings(episodes=1, seeds=(0,), planning_dtype="bfloat16").resolve().planning_dtype == "bfloat16"


def test_the_cpu_is_described_by_its_model_name_or_what_the_platform_says(cpu_reports, monkeypatch):
    import sandwich_rl.hardware as hardware

    cpu_reports("AVX512", avx512_bf16=True)

    class CpuInfo:
        text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14 96-Core\nflags\t: fpu\n"

        def __init__(self, path):
            assert str(path) == "/proc/cpuinfo"

        def read_text(self):
            if self.text is None:
                raise OSError("no /proc here")
            return self.text

    monkeypatch.setattr(hardware, "Path", CpuInfo)
    assert describe() == "AMD EPYC 9R14 96-Core: native bf16 (AVX-512 BF16, AVX512)"  # the CPU by default
    CpuInfo.text = "model name\t: Vendor CPU: rev 2 @ 2.4GHz\n"  # a colon in the name: kept whole
    assert describe("cpu") == "Vendor CPU: rev 2 @ 2.4GHz: native bf16 (AVX-512 BF16, AVX512)"
    CpuInfo.text = None  # no /proc (macOS): the platform's name, or "unknown CPU" where it has none
    monkeypatch.setattr(hardware.platform, "processor", lambda: "arm")
    assert describe("cpu") == "arm: native bf16 (AVX-512 BF16, AVX512)"
    monkeypatch.setattr(hardware.platform, "processor", lambda: "")
    cpu_reports("AVX2")
    assert describe("cpu") == "unknown CPU: no native bf16 (AVX2, without AVX-512 BF16 or AMX)"


@pytest.mark.parametrize("native, emulated", [(True, True), (False, True), (False, False)])
def test_a_gpu_is_native_where_torch_says_so_without_emulation(monkeypatch, native, emulated):
    calls = []

    def supported(including_emulation=True):
        calls.append(including_emulation)
        return emulated if including_emulation else native

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", supported)
    named = []
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: named.append(device) or "NVIDIA H100")
    reason = "NVIDIA H100 has native bf16" if native else "NVIDIA H100 has no native bf16"
    assert native_bf16("cuda") == (native, reason) and describe("cuda") == reason
    assert default_dtype("cuda") == (torch.bfloat16 if native else torch.float32)
    if native:
        assert choose_dtype("bfloat16", "cuda") == torch.bfloat16
    elif emulated:
        with pytest.warns(UserWarning, match="training autocast in bfloat16 although NVIDIA H100 has no native bf16"):
            assert choose_dtype("bfloat16", "cuda", purpose="training autocast") == torch.bfloat16
    else:
        with pytest.raises(ValueError, match=r"^planning in bfloat16: the device cuda cannot run bf16 "
                                             r"\(NVIDIA H100 has no native bf16\); use float32$"):
            choose_dtype("bfloat16", "cuda")
    assert False in calls  # nativeness is asked without emulation
    assert named[0] == torch.device("cuda")  # of the device asked about


def test_an_explicit_bf16_where_it_is_native_runs_without_a_warning(cpu_reports):
    import warnings

    cpu_reports("AVX512", amx=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert choose_dtype("bfloat16") == torch.bfloat16
    cpu_reports("AVX2")
    with pytest.warns(UserWarning) as caught:
        choose_dtype("bfloat16", purpose="training autocast")
    assert str(caught[0].message) == (
        "training autocast in bfloat16 although this CPU has no native bf16 (AVX2, without AVX-512 BF16 or AMX): "
        "expect it several times slower than float32 (on an AVX2 CPU a CEM cycle took ~7x its fp32 time and a "
        "bf16 matrix product ~80x)")  # no hint: nothing appended
    import sandwich_rl.hardware as hardware

    assert caught[0].filename != hardware.__file__  # attributed to a caller, not to the library's own line


def test_a_device_without_a_cuda_or_cpu_backend_runs_bf16_where_autocast_is_available(monkeypatch):
    import sandwich_rl.hardware as hardware

    monkeypatch.setattr(torch.amp, "is_autocast_available", lambda kind: kind == "xpu")
    with pytest.warns(UserWarning, match="no native bf16 on xpu"):
        assert choose_dtype("bfloat16", "xpu") == torch.bfloat16
    assert not hardware._can_run_bf16(torch.device("meta"))


def test_the_defaults_are_the_cpus_and_a_cpu_always_runs_bf16(cpu_reports, monkeypatch, caplog):
    cpu_reports("AVX512", avx512_bf16=True)
    assert native_bf16() == native_bf16("cpu") and default_dtype() == torch.bfloat16
    monkeypatch.setattr(torch.amp, "is_autocast_available", lambda kind: False)
    cpu_reports("AVX2")
    with pytest.warns(UserWarning, match="no native bf16"):
        assert choose_dtype("bfloat16", "cpu") == torch.bfloat16  # emulated: slow, but it runs
    with caplog.at_level(logging.INFO, logger="sandwich_rl.hardware"):
        choose_dtype("auto", purpose="training autocast")
    assert caplog.records[-1].getMessage() == (
        "training autocast in float32: this CPU has no native bf16 (AVX2, without AVX-512 BF16 or AMX)")
