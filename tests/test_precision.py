"""Precision follows the hardware: bf16 autocast only where it is native, explicit requests win, one warning.

The CPU's bf16 support is patched (`torch.cpu._is_amx_tile_supported` / `_is_avx512_bf16_supported`, and CUDA's
`is_bf16_supported`): no test machine has every class of hardware.
"""

import json
import logging
import subprocess
import sys

import pytest
import torch

from fixtures.configs import make_config
from lerobot_pocketdp3 import precision
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config


@pytest.fixture
def cpu_bf16(monkeypatch):
    """Sets whether the CPU has native bf16: AMX tiles (True), AVX512-BF16 ("avx512"), or neither (False)."""

    def set_native(native):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: native is True)
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native == "avx512")
        precision.cpu_has_native_bf16.cache_clear()
        monkeypatch.setattr(precision, "_warned_emulated_bf16", [])

    yield set_native
    precision.cpu_has_native_bf16.cache_clear()


@pytest.mark.parametrize("native,expected", [(True, True), ("avx512", True), (False, False)])
def test_automatic_choice_is_bf16_exactly_where_the_cpu_runs_it_natively(cpu_bf16, native, expected):
    cpu_bf16(native)
    assert precision.bf16_is_native("cpu") is expected
    assert precision.resolve_use_amp(None, "cpu") is expected
    assert precision.resolve_use_amp("auto", "cpu") is expected
    assert make_config().use_amp is expected  # PocketDP3Config's default (None) resolves the same way


@pytest.mark.parametrize("native", [True, False])
@pytest.mark.parametrize("requested", [True, False, "true", "false"])
def test_an_explicit_request_overrides_the_hardware(cpu_bf16, native, requested):
    cpu_bf16(native)
    expected = requested in (True, "true")
    assert precision.resolve_use_amp(requested, "cpu") is expected
    if not isinstance(requested, str):
        assert make_config(use_amp=requested).use_amp is expected


def test_bf16_asked_for_on_an_emulating_cpu_warns_once_with_the_cost_and_the_flag(cpu_bf16, caplog):
    cpu_bf16(False)
    with caplog.at_level(logging.WARNING, logger="lerobot_pocketdp3.precision"):
        assert make_config(use_amp=True).use_amp is True
        assert make_config(use_amp=True).use_amp is True
    warnings = [r for r in caplog.records if r.name == "lerobot_pocketdp3.precision"]
    assert len(warnings) == 1
    assert "8x slower" in warnings[0].message and "--policy.use_amp=false" in warnings[0].message


@pytest.mark.parametrize("requested", [None, False])
def test_no_warning_where_bf16_is_native_or_not_asked_for(cpu_bf16, caplog, requested):
    cpu_bf16(requested is None)
    with caplog.at_level(logging.WARNING, logger="lerobot_pocketdp3.precision"):
        make_config(use_amp=requested)
    assert not [r for r in caplog.records if r.name == "lerobot_pocketdp3.precision"]


@pytest.mark.parametrize("cuda_bf16", [True, False])
def test_cuda_follows_the_device_bf16_support(monkeypatch, cuda_bf16):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: cuda_bf16)
    assert precision.resolve_use_amp(None, "cuda") is cuda_bf16


def test_bad_request_is_refused_with_what_it_got():
    with pytest.raises(ValueError, match="'auto', 'true' or 'false'.*bf17"):
        precision.resolve_use_amp("bf17", "cpu")


def test_a_checkpoint_keeps_the_choice_as_asked_so_it_is_made_again_where_it_loads(cpu_bf16, tmp_path):
    cpu_bf16(True)  # trained on an AMX machine with the automatic choice: bf16 there
    auto = make_config()
    assert auto.use_amp is True
    auto.save_pretrained(tmp_path / "auto")
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["use_amp"] is None
    assert auto.use_amp is True  # saving leaves the live config as it was
    cpu_bf16(False)  # loaded on an AVX2-only machine: fp32 there
    assert PocketDP3Config.from_pretrained(tmp_path / "auto").use_amp is False

    explicit = make_config(use_amp=True)
    explicit.save_pretrained(tmp_path / "explicit")
    assert json.loads((tmp_path / "explicit" / "config.json").read_text())["use_amp"] is True


def test_command_line_prints_the_resolved_choice():
    out = subprocess.run(
        [sys.executable, "-m", "lerobot_pocketdp3.precision", "--request", "false"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out.strip() == "false"
    described = subprocess.run(
        [sys.executable, "-m", "lerobot_pocketdp3.precision", "--describe"], capture_output=True, text=True, check=True
    ).stdout
    assert torch.backends.cpu.get_cpu_capability() in described
    # the automatic choice (no --request), named first: bf16 autocast only where this CPU runs it natively
    assert described.startswith(precision.precision_name(precision.bf16_is_native("cpu")))
