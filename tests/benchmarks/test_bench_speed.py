"""benchmarks/speed.py's measuring code in its two workers: a baseline revision (a git repository made here from the
working tree's src/, so that no history is needed) and the working tree, on shared weights."""

import shutil
import subprocess
from pathlib import Path

import pytest

from benchmarks.speed import Sides

ROOT = Path(__file__).resolve().parents[2]

GIT = ["git", "-c", "user.name=t", "-c", "user.email=t@example.com"]


@pytest.fixture(scope="module")
def sides(tmp_path_factory):
    """Sides whose baseline is HEAD of a repository holding a copy of the working tree's src/."""
    tmp = tmp_path_factory.mktemp("speed")
    repo = tmp / "repo"
    shutil.copytree(ROOT / "src", repo / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for args in (["init", "-q"], ["add", "src"], ["commit", "-q", "-m", "baseline"]):
        subprocess.run([*GIT, *args], cwd=repo, check=True, capture_output=True)
    (tmp / "weights").mkdir()
    s = Sides("HEAD", threads=1, device="cpu", weights_dir=tmp / "weights", repo=repo, cache=tmp / "cache")
    yield s
    s.close()


def test_both_sides_train_and_act_on_the_same_weights(sides):
    assert sides.base_name == f"baseline ({sides.base.revision['short']})"
    assert Path(sides.base.tree).parent.name == "cache"  # the revision runs from its extracted tree
    kw = {"weights": sides.weights("tiny")}
    for worker in (sides.base, sides.new):
        train = sides.make(worker, "TrainingImpl", batch_size=2, amp=False, **kw)
        times = train.call("steps", n=2)
        assert len(times) == 2 and all(t > 0 for t in times)
        act = sides.make(worker, "LatencyImpl", variant="tiny", **kw)
        (call,) = act.call("end_to_end", n=1)
        assert set(call) == {"back-project + crop", "FPS", "normalise", "sampling", "unnormalise", "total"}
        assert act.call("reset") == 8  # n_action_steps
        kinds = [kind for kind, _, _ in act.call("episode_steps", n=8)]
        assert kinds == ["chunk"] + ["queued"] * 6 + ["history"]
    assert sides.weights_shared  # the working tree loaded the baseline's state dict
    assert (Path(sides.weights("tiny"))).is_file()


def test_flops_are_counted_through_the_eager_search_and_the_setting_comes_back():
    """The FLOP counter cannot see inside the fused search's C++ operator: the default's step (fused) counts the same
    FLOPs as the eager search's, and the policy keeps its own setting afterwards."""
    import torch

    from benchmarks.speed import training_flops_per_sample
    from fixtures.configs import make_batch, make_config
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    torch.manual_seed(0)
    counts = {}
    for search in ("auto", "eager"):
        policy = PocketDP3Policy(make_config(n_points=64, pointnet_winner_search=search)).train()
        counts[search] = training_flops_per_sample(policy, make_batch(policy.config, 4))
        assert policy.model.obs_encoder.pointcloud.winner_search == search
    assert counts["auto"] == counts["eager"] > 0
