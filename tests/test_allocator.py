"""Freed memory kept for reuse while training on a CPU: the page faults it saves, and when the policy asks for it.

The allocator's settings are process-wide, so the measurement runs in a fresh interpreter of its own.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest
import torch

from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3 import allocator
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc settings"
)

# A step's pattern in small: blocks of 2-48 MiB allocated, touched and freed, 20 times. glibc's defaults map the
# blocks above its (self-adjusting, at most 32 MiB) mmap threshold afresh each time and trim the heap's top.
_FAULTS = """
import importlib.util, json, resource, sys, torch
spec = importlib.util.spec_from_file_location("allocator", sys.argv[2])  # the module alone, without LeRobot
allocator = importlib.util.module_from_spec(spec)
spec.loader.exec_module(allocator)
kept = allocator.keep_freed_memory() if sys.argv[1] == "keep" else None
def cycle():
    blocks = [torch.ones(mib << 18) for mib in (2, 48, 8, 24, 4)]  # MiB, touched
    del blocks
for _ in range(3):
    cycle()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):
    cycle()
print(json.dumps({"kept": kept, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _faults(mode: str) -> dict:
    cmd = [sys.executable, "-c", _FAULTS, mode, allocator.__file__]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc_only
def test_kept_memory_is_reused_without_page_faults():
    default, kept = _faults("default"), _faults("keep")
    assert kept["kept"] is True
    assert default["faults"] > 40_000  # the default returns blocks and maps them in again (~8,000 a cycle)
    # reused: in 20 cycles fewer new pages than one cycle's blocks (86 MiB, 22,016 pages; measured 0, at times one
    # or two blocks once, as the heap's layout lets it grow), where the default maps some in every cycle
    assert kept["faults"] < 22_016


def test_nothing_is_set_without_glibc(monkeypatch):
    allocator.keep_freed_memory.cache_clear()
    monkeypatch.setattr(platform, "libc_ver", lambda: ("", ""))
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda *_: pytest.fail("mallopt was looked up"))
    try:
        assert allocator.keep_freed_memory() is False
    finally:
        allocator.keep_freed_memory.cache_clear()


@pytest.mark.parametrize(
    "keep,training,expected", [(True, True, 1), (False, True, 0), (True, False, 0)], ids=["default", "off", "eval"]
)
def test_training_forward_on_a_cpu_asks_for_it(monkeypatch, keep, training, expected):
    calls = []
    monkeypatch.setattr("lerobot_pocketdp3.modeling_pocketdp3.keep_freed_memory", lambda: calls.append(1))
    policy = PocketDP3Policy(make_config(cpu_keep_freed_memory=keep)).train(training)
    batch = make_batch(policy.config, 2)
    with torch.no_grad():
        policy.forward(batch)
        policy.forward(batch)
    assert len(calls) == 2 * expected  # the policy asks each batch; the allocator itself acts once per process
