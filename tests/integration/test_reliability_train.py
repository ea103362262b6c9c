"""Reliability of training with the real `lerobot-train` (and `torchrun`) on a tiny synthetic LeRobotDataset.

* resume: a run stopped at step N and resumed to 2N ends where the uninterrupted 2N run ends;
* determinism: two runs with the same seed give the same loss curve and the same weights (CPU);
* interrupts: SIGTERM during training leaves the last saved checkpoint loadable and resumable;
* multi-process: two ranks (torchrun, gloo on CPU) train, checkpoint, and draw different diffusion noise.

Tolerance: on one CPU with the same seed and thread count the runs are bitwise reproducible, so weights,
EMA weights, optimizer moments and learning rates are compared exactly (`torch.equal`), and logged losses
(printed to 3 decimals) as strings.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from fixtures.synthetic import write_synthetic_dataset
from lerobot_pocketdp3.compat import tracker_flags
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network.sampler import training_noise_seed

BIN = Path(sys.executable).parent
N = 3  # resume at step N of a 2N-step run
COMMON = [
    "--policy.type=pocketdp3",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--dataset.repo_id=local/synthetic",
    "--batch_size=4",
    "--log_freq=1",
    "--num_workers=0",
    *tracker_flags(),
    "--seed=7",
    # A 2-step warm-up puts most steps on the cosine part of the schedule, so a resumed LR schedule that
    # restarted (or skipped) would change the weights; a large LR makes every step move them visibly.
    "--policy.scheduler_warmup_steps=2",
    "--policy.optimizer_lr=3e-3",
]
_STEP_LINE = re.compile(r"step:(\d+) .*loss:([-0-9.e]+) grdn:([-0-9.e]+) lr:([-0-9.e+]+)")


def _env(**extra) -> dict:
    # One thread: the same reduction order in every run, whatever else the machine is doing.
    return {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", **extra}


def _cmd(data: Path, out: Path, *args: str) -> list[str]:
    return [str(BIN / "lerobot-train"), *COMMON, f"--dataset.root={data}", f"--output_dir={out}", *args]


def _run(cmd: list[str], env: dict | None = None) -> str:
    result = subprocess.run(cmd, capture_output=True, text=True, env=env or _env(), timeout=600)
    log = result.stdout + result.stderr
    assert result.returncode == 0, log[-3000:]
    return log


def _curve(log: str) -> dict[int, tuple[str, str, str]]:
    """step -> (loss, grad norm, lr) as logged."""
    return {int(m.group(1)): m.groups()[1:] for m in _STEP_LINE.finditer(log)}


def _tensors(ckpt: Path) -> dict[str, torch.Tensor]:
    out = {f"model/{k}": v for k, v in load_file(ckpt / "pretrained_model" / "model.safetensors").items()}
    for name in ("optimizer_state.safetensors", "rng_state.safetensors"):
        out.update({f"{name}/{k}": v for k, v in load_file(ckpt / "training_state" / name).items()})
    return out


def _json(ckpt: Path, name: str) -> dict:
    return json.loads((ckpt / "training_state" / name).read_text())


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("reliability") / "data"
    write_synthetic_dataset(root)
    return root


@pytest.fixture(scope="module")
def full_run(data) -> tuple[Path, str]:
    """The uninterrupted 2N-step run, checkpointing at N and 2N."""
    out = data.parent / "full"
    log = _run(_cmd(data, out, f"--steps={2 * N}", f"--save_freq={N}"))
    return out, log


@pytest.mark.slow
def test_resume_ends_where_the_uninterrupted_run_ends(full_run, data):
    full, full_log = full_run
    # The run "stopped at N": its output dir as it was after the step-N checkpoint.
    stopped = data.parent / "stopped"
    (stopped / "checkpoints").mkdir(parents=True)
    shutil.copytree(full / "checkpoints" / f"{N:06d}", stopped / "checkpoints" / f"{N:06d}")
    config = stopped / "checkpoints" / f"{N:06d}" / "pretrained_model" / "train_config.json"
    log = _run([str(BIN / "lerobot-train"), f"--config_path={config}", "--resume=true", f"--output_dir={stopped}"])

    a, b = full / "checkpoints" / f"{2 * N:06d}", stopped / "checkpoints" / f"{2 * N:06d}"
    assert _json(b, "training_step.json")["step"] == 2 * N
    ta, tb = _tensors(a), _tensors(b)
    assert set(ta) == set(tb)
    assert int(tb["model/ema_step"]) == 2 * N  # the EMA kept counting from N
    assert any(k.startswith("model/ema.") for k in tb) and any(k.startswith("optimizer_state") for k in tb)
    # The global torch generator is the one thing that differs: on resume lerobot-train restores it and then
    # its data loader takes a draw from it (for worker seeds) that the uninterrupted run took before step 1.
    # PocketDP3 draws its noise from a generator seeded by (seed, step) instead, so nothing else differs.
    different = [k for k in ta if not torch.equal(ta[k], tb[k])]
    assert different in ([], ["rng_state.safetensors/torch_rng_state"]), different[:5]
    assert _json(a, "scheduler_state.json") == _json(b, "scheduler_state.json")
    assert _json(a, "optimizer_param_groups.json") == _json(b, "optimizer_param_groups.json")
    # Steps N+1..2N log the same loss, gradient norm and learning rate as in the uninterrupted run.
    resumed, full_curve = _curve(log), _curve(full_log)
    assert sorted(resumed) == list(range(N + 1, 2 * N + 1))
    assert all(resumed[s] == full_curve[s] for s in resumed), (resumed, full_curve)
    # ... and the step-N state really differs from step 2N (the comparison can fail).
    assert not torch.equal(
        _tensors(full / "checkpoints" / f"{N:06d}")["model/model.denoiser.output_proj.weight"],
        ta["model/model.denoiser.output_proj.weight"],
    )


@pytest.mark.slow
def test_two_runs_with_the_same_seed_give_the_same_loss_curve(full_run, data):
    full, full_log = full_run
    again = data.parent / "again"
    log = _run(_cmd(data, again, f"--steps={2 * N}", f"--save_freq={N}"))
    curve = _curve(log)
    assert sorted(curve) == list(range(1, 2 * N + 1))
    assert curve == _curve(full_log)
    assert len({c[0] for c in curve.values()}) > 1  # the loss moves: a constant curve would prove nothing
    ta, tb = _tensors(full / "checkpoints" / "last"), _tensors(again / "checkpoints" / "last")
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    # Another seed: another curve.
    other = _curve(_run(_cmd(data, data.parent / "seed8", "--steps=2", "--save_freq=2", "--seed=8")))
    assert other[1] != curve[1] or other[2] != curve[2]


@pytest.mark.slow
def test_sigterm_during_training_leaves_a_loadable_resumable_checkpoint(data):
    out = data.parent / "killed"
    proc = subprocess.Popen(
        _cmd(data, out, "--steps=100000", "--save_freq=2"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )
    try:
        deadline = time.monotonic() + 300
        first = out / "checkpoints" / "000002" / "training_state" / "training_step.json"
        while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert first.exists(), "no checkpoint was written"
        time.sleep(1.0)  # into the following steps and checkpoint saves
        assert proc.poll() is None, "training ended before it was interrupted"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    last = out / "checkpoints" / "last"
    step = _json(last, "training_step.json")["step"]
    assert step >= 2 and step % 2 == 0
    policy = PocketDP3Policy.from_pretrained(last / "pretrained_model")
    assert int(policy.ema_step) == step
    config = last / "pretrained_model" / "train_config.json"
    _run(
        [
            str(BIN / "lerobot-train"),
            f"--config_path={config}",
            "--resume=true",
            f"--steps={step + 2}",
            f"--save_freq={step + 2}",
        ]
    )
    resumed = out / "checkpoints" / f"{step + 2:06d}"
    assert _json(resumed, "training_step.json")["step"] == step + 2
    assert int(PocketDP3Policy.from_pretrained(resumed / "pretrained_model").ema_step) == step + 2


# A test-only spy, loaded through sitecustomize in each torchrun worker: it records the global RNG state and the
# noise and timesteps PocketDP3 draws on each training step, per rank.
_SPY = """
import os
if os.environ.get("POCKETDP3_DRAW_SPY") and "RANK" in os.environ:
    import torch
    from diffusers.schedulers.scheduling_ddim import DDIMScheduler
    import lerobot_pocketdp3.modeling_pocketdp3 as m

    _records = []
    _compute_loss = m.PocketDP3Model.compute_loss
    _add_noise = DDIMScheduler.add_noise

    def compute_loss(self, batch, scheduler, generator=None):
        _records.append({"rng": torch.get_rng_state().clone(), "b": batch["action"].shape[0]})
        return _compute_loss(self, batch, scheduler, generator)

    def add_noise(self, original, noise, timesteps):
        _records[-1].update(noise=noise.detach().float().clone(), timesteps=timesteps.clone())
        path = os.path.join(os.environ["POCKETDP3_DRAW_SPY"], f"rank{os.environ['RANK']}.pt")
        torch.save(_records, path)
        return _add_noise(self, original, noise, timesteps)

    m.PocketDP3Model.compute_loss = compute_loss
    DDIMScheduler.add_noise = add_noise
"""


@pytest.mark.slow
def test_two_ranks_with_torchrun_train_checkpoint_and_draw_different_noise(data, tmp_path):
    spy_dir, dumps = tmp_path / "spy", tmp_path / "draws"
    spy_dir.mkdir()
    dumps.mkdir()
    (spy_dir / "sitecustomize.py").write_text(_SPY)
    env = _env(
        POCKETDP3_DRAW_SPY=str(dumps), PYTHONPATH=os.pathsep.join([str(spy_dir), os.environ.get("PYTHONPATH", "")])
    )
    out = tmp_path / "ddp"
    cmd = [
        str(BIN / "torchrun"),
        "--standalone",
        "--nproc_per_node=2",
        str(BIN / "lerobot-train"),
        *_cmd(data, out, "--steps=2", "--save_freq=2")[1:],
    ]
    log = _run(cmd, env=env)
    assert re.search(r"Effective batch size: 4 x 2 (dp workers .*)?= 8", log), log[-2000:]  # 0.6 and 0.7 wording
    ckpt = out / "checkpoints" / "last"
    assert _json(ckpt, "training_step.json")["step"] == 2
    assert int(PocketDP3Policy.from_pretrained(ckpt / "pretrained_model").ema_step) == 2

    r0, r1 = (torch.load(dumps / f"rank{r}.pt") for r in (0, 1))
    assert len(r0) == len(r1) == 2  # two steps on each rank
    for a, b in zip(r0, r1, strict=True):
        # LeRobot seeds every rank alike: the same generator state before the draws ...
        assert torch.equal(a["rng"], b["rng"])
        # ... yet the ranks train on different noise and timesteps ...
        assert not torch.equal(a["noise"], b["noise"]) and not torch.equal(a["timesteps"], b["timesteps"])
    for step, (a, b) in enumerate(zip(r0, r1, strict=True)):
        # ... namely the two halves of one draw for the effective batch of 8 (the run's seed is 7).
        g = torch.Generator().manual_seed(training_noise_seed(7, step))
        noise = torch.randn((2 * a["b"], *a["noise"].shape[1:]), generator=g)
        timesteps = torch.randint(0, 100, (2 * a["b"],), generator=g)
        torch.testing.assert_close(torch.cat([a["noise"], b["noise"]]), noise, rtol=0, atol=0)
        assert torch.equal(torch.cat([a["timesteps"], b["timesteps"]]), timesteps)
