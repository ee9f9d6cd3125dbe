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
