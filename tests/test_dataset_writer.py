"""The one staged dataset writer, through each of its three CLIs: an interrupt in the middle of the write (raised in
the process, or a real SIGINT / SIGTERM to a subprocess) leaves nothing at the target or beside it, an interrupted
--overwrite keeps the old dataset, an existing target is refused naming it, and a completed write loads."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from lerobot_pocketdp3 import collect as collect_mod
from lerobot_pocketdp3 import convert as convert_mod
from lerobot_pocketdp3 import record_metaworld_depth as record_mod
from lerobot_pocketdp3.envs.metaworld_tasks import get_task

pytestmark = pytest.mark.slow  # MuJoCo rendering

TASK = "coffee-button-v3"
EPISODES, STEPS = 2, 4  # 8 frames; the interrupt comes at frame INTERRUPT_AT, in the second episode
INTERRUPT_AT = 6
REPO = "local/staged"
DEPTH_SOURCE_REPO = "local/staged-depth"
DH, DW = 120, 160


def collect_argv(target: Path, source: Path) -> list[str]:
    return [
        *("--task", TASK, "--episodes", str(EPISODES), "--max-steps", str(STEPS), "--min-success-steps", "0"),
        *("--n-points", "64", "--image-size", "32", "--root", str(target), "--repo-id", REPO, "--no-progress"),
    ]


def record_argv(target: Path, source: Path) -> list[str]:
    return [
        *("--task", TASK, "--episodes", str(EPISODES), "--max-steps", str(STEPS), "--min-success-steps", "0"),
        *("--height", str(DH), "--width", str(DW), "--check-frames", "0"),
        *("--root", str(target), "--repo-id", REPO, "--no-progress"),
    ]


def convert_argv(target: Path, source: Path) -> list[str]:
    box = get_task(TASK).box
    return [
        *("--root", str(source), "--repo-id", DEPTH_SOURCE_REPO, "--out", str(target), "--out-repo-id", REPO),
        *("--depth-key", record_mod.DEPTH_KEY, "--box", *map(str, [*box.low, *box.high])),
        *("--n-points", "64", "--pixel-stride", "1", "--no-progress"),
    ]


def write_collect(target: Path, source: Path, overwrite: bool = False) -> None:
    collect_mod.collect(
        collect_mod.CollectConfig(
            task=TASK,
            root=target,
            repo_id=REPO,
            episodes=EPISODES,
            max_steps=STEPS,
            min_success_steps=0,
            n_points=64,
            image_size=32,
            overwrite=overwrite,
            progress=False,
        )
    )


def write_record(target: Path, source: Path, overwrite: bool = False) -> None:
    record_depth(target, REPO, overwrite=overwrite)


def write_convert(target: Path, source: Path, overwrite: bool = False) -> None:
    box = get_task(TASK).box
    convert_mod.convert(
        source,
        DEPTH_SOURCE_REPO,
        target,
        REPO,
        depth_key=record_mod.DEPTH_KEY,
        box=[*box.low, *box.high],
        n_points=64,
        pixel_stride=1,
        overwrite=overwrite,
        progress=False,
    )


def record_depth(target: Path, repo_id: str, overwrite: bool = False) -> None:
    record_mod.record(
        TASK,
        target,
        repo_id,
        episodes=EPISODES,
        max_steps=STEPS,
        min_success_steps=0,
        height=DH,
        width=DW,
        overwrite=overwrite,
        progress=False,
    )


# name -> (module with main(), argv of a small run, the library call of the same run)
WRITERS: dict[str, tuple[object, Callable, Callable]] = {
    "collect": (collect_mod, collect_argv, write_collect),
    "convert": (convert_mod, convert_argv, write_convert),
    "record": (record_mod, record_argv, write_record),
}


@pytest.fixture(scope="module")
def depth_source(tmp_path_factory) -> Path:
    """A depth dataset as lerobot-record writes it, with its camera file: what the converter reads."""
    root = tmp_path_factory.mktemp("source") / "depth"
    record_depth(root, DEPTH_SOURCE_REPO)
    return root


def hidden(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def files_under(path: Path) -> list[str]:
    return sorted(str(f.relative_to(path)) for f in path.rglob("*") if f.is_file())


@pytest.mark.parametrize("writer", list(WRITERS))
def test_completed_write_is_a_loadable_dataset(writer, depth_source, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    module, argv, _ = WRITERS[writer]
    target = tmp_path / "out" / "ds"
    assert module.main(argv(target, depth_source)) == 0
    ds = LeRobotDataset(REPO, root=target)
    assert (ds.num_episodes, len(ds)) == (EPISODES, EPISODES * STEPS)
    assert ds[STEPS]["episode_index"] == 1
    assert hidden(target.parent) == []


@pytest.mark.parametrize("overwrite", [False, True], ids=["new", "overwrite"])
@pytest.mark.parametrize("writer", list(WRITERS))
def test_interrupted_write_leaves_nothing(writer, overwrite, depth_source, tmp_path, monkeypatch):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    target = tmp_path / "out" / "ds"
    if overwrite:
        target.mkdir(parents=True)
        (target / "old-marker").write_text("old")
    staged_files: list[str] = []
    real_add_frame = LeRobotDataset.add_frame
    calls = []

    def add_frame(self, frame):
        calls.append(1)
        if len(calls) == INTERRUPT_AT:
            (staging,) = [p for p in target.parent.iterdir() if p.name.startswith(".ds.partial-")]
            staged_files.extend(files_under(staging))
            raise KeyboardInterrupt
        return real_add_frame(self, frame)

    monkeypatch.setattr(LeRobotDataset, "add_frame", add_frame)
    with pytest.raises(KeyboardInterrupt):
        WRITERS[writer][2](target, depth_source, overwrite=overwrite)
    assert any(f.startswith("ds/data/") for f in staged_files), staged_files  # the first episode was written
    if overwrite:
        assert files_under(target) == ["old-marker"]
    else:
        assert not target.exists()
    assert hidden(target.parent) == []


# test_reliability_collect sends both signals to the installed collect command; here the other two writers.
_SIGNALLED = [("convert", signal.SIGINT), ("record", signal.SIGTERM)]

# Runs a CLI's main() in a fresh interpreter and signals the process itself in the middle of the write.
_DRIVER = """
import importlib, json, os, sys
from pathlib import Path
from lerobot.datasets.lerobot_dataset import LeRobotDataset
module, signum, at, probe, target, *argv = sys.argv[1:]
real, calls = LeRobotDataset.add_frame, []
def add_frame(self, frame):
    calls.append(1)
    if len(calls) == int(at):
        staging = [p for p in Path(target).parent.iterdir() if p.name.startswith(".")]
        files = sorted(str(f.relative_to(s)) for s in staging for f in s.rglob("*") if f.is_file())
        Path(probe).write_text(json.dumps(files))
        os.kill(os.getpid(), int(signum))
    return real(self, frame)
LeRobotDataset.add_frame = add_frame
sys.exit(importlib.import_module(module).main(argv))
"""


@pytest.mark.parametrize(("writer", "sig"), _SIGNALLED, ids=[f"{w}-{s.name}" for w, s in _SIGNALLED])
def test_signalled_cli_leaves_nothing(writer, sig, depth_source, tmp_path):
    module, argv, _ = WRITERS[writer]
    target = tmp_path / "out" / "ds"
    target.parent.mkdir()
    probe = tmp_path / "staged.json"
    cmd = [sys.executable, "-c", _DRIVER, module.__name__, str(int(sig)), str(INTERRUPT_AT), str(probe), str(target)]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(cmd + argv(target, depth_source), capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 128 + sig, result.stderr[-3000:]
    assert f"interrupted by {sig.name}; no partial dataset was left at {target}" in result.stderr
    assert any(f.startswith("ds/data/") for f in json.loads(probe.read_text()))  # signalled mid-write
    assert not target.exists()
    assert hidden(target.parent) == []


@pytest.mark.parametrize("writer", list(WRITERS))
def test_existing_target_is_refused_naming_it(writer, depth_source, tmp_path, capsys):
    module, argv, write = WRITERS[writer]
    target = tmp_path / "ds"
    target.mkdir()
    with pytest.raises(FileExistsError, match=rf"{re.escape(str(target))} already exists.*--overwrite"):
        write(target, depth_source)
    assert module.main(argv(target, depth_source)) == 2
    assert f"error: {target} already exists" in capsys.readouterr().err
    assert hidden(tmp_path) == [] and list(target.iterdir()) == []


def test_a_signal_during_the_move_waits_until_the_new_dataset_is_in_place(tmp_path, monkeypatch):
    """SIGINT sent between the two renames of an overwrite: without holding it off, the unwinding cleanup
    would delete the new dataset with the old one already moved away, leaving nothing at the target."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_pocketdp3.dataset_writer import Interrupted, StagedDataset, interrupts_unwind

    target = tmp_path / "ds"
    target.mkdir()
    (target / "old-marker").write_text("old")
    real_rename = Path.rename

    def rename(self, to):
        moved = real_rename(self, to)
        if self == target:  # the old dataset is out of the way, the new one not yet in place
            os.kill(os.getpid(), signal.SIGINT)
        return moved

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(Interrupted), interrupts_unwind(), StagedDataset(target, overwrite=True) as staged:
        dataset = staged.create(
            repo_id=REPO, fps=10, features={"x": {"dtype": "float32", "shape": (1,), "names": None}}, use_videos=False
        )
        for _ in range(2):
            dataset.add_frame({"x": np.zeros(1, np.float32), "task": "t"})
        dataset.save_episode()
        staged.commit()
        pytest.fail("the signal was not raised once the move was done")
    assert len(LeRobotDataset(REPO, root=target)) == 2 and not (target / "old-marker").exists()
    assert hidden(tmp_path) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_that_a_library_turns_into_its_own_error_is_still_an_interruption(tmp_path, capsys, sig):
    """pyarrow catches an exception raised in one of its Python callbacks and raises its own (a ValueError, one of
    the errors a command reports as bad input): a signal landing there still ends the command as interrupted, with
    128 + its number, and the staged dataset is removed."""
    import argparse

    from lerobot_pocketdp3.dataset_writer import StagedDataset, run_cli

    target = tmp_path / "ds"

    def write(args) -> str:
        with StagedDataset(target, overwrite=False) as staged:
            features = {"x": {"dtype": "float32", "shape": (1,), "names": None}}
            staged.create(repo_id=REPO, fps=10, features=features, use_videos=False)
            try:  # what pyarrow does with the signal's exception
                os.kill(os.getpid(), sig)
            except BaseException as err:
                raise ValueError("Column data is inconsistent with schema") from err
            pytest.fail("the signal was not raised")
        return "written"

    parser = argparse.ArgumentParser(prog="writer")
    parser.add_argument("--root", default=str(target))
    assert run_cli(parser, [], write) == 128 + sig
    err = capsys.readouterr().err
    assert f"interrupted by {sig.name}" in err and "error:" not in err
    assert not target.exists() and hidden(tmp_path) == []

    def bad_input(args) -> str:
        raise ValueError("bad input")

    assert run_cli(parser, [], bad_input) == 2  # no signal: the same error is bad input
    assert "writer: error: bad input" in capsys.readouterr().err
