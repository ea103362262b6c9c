"""SIGINT and SIGTERM during `lerobot-pocketdp3-collect`: no partial dataset at the target, no stray partial
directories beside it, and a rerun succeeds."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lerobot_pocketdp3.collect import COLLECTION_INFO_FILE, CollectConfig, collect

BIN = Path(sys.executable).parent
TASK = "reach-v3"


def _partials(parent: Path) -> list[Path]:
    return [p for p in parent.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_collection_leaves_nothing_and_a_rerun_succeeds(tmp_path, sig):
    root = tmp_path / "mw-reach"
    cmd = [
        str(BIN / "lerobot-pocketdp3-collect"),
        "--task",
        TASK,
        "--episodes",
        "200",
        "--root",
        str(root),
        "--repo-id",
        "local/reach",
        "--no-image",
        "--no-progress",
        "--min-success-steps",
        "0",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        # Wait until episodes are being written into the hidden staging directory.
        deadline = time.monotonic() + 240
        saved = []
        while proc.poll() is None and time.monotonic() < deadline:
            saved = [f for p in _partials(tmp_path) for f in p.rglob("*") if f.is_file()]
            if len(saved) >= 2:
                break
            time.sleep(0.1)
        time.sleep(1.0)  # in the middle of the write loop
        assert saved and proc.poll() is None, "collection ended (or never started writing) before the signal"
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + sig, stderr[-2000:]
    assert f"interrupted by {sig.name}; no partial dataset was left" in stderr
    assert not root.exists()
    assert _partials(tmp_path) == []

    result = collect(
        CollectConfig(
            task=TASK,
            root=root,
            repo_id="local/reach",
            episodes=1,
            max_steps=10,
            min_success_steps=0,
            include_image=False,
            progress=False,
        )
    )
    assert result.episodes == 1 and json.loads((root / COLLECTION_INFO_FILE).read_text())["episode_seeds"] == [0]
    assert _partials(tmp_path) == []
