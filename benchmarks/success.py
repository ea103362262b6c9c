"""Success side by side: PocketDP3-tiny, PocketDP3-base and LeRobot's diffusion policy on the same data.

For each task: one 10-demo dataset with point clouds *and* images (so both kinds of policy train on the same
episodes), then for each policy, seed and budget the stock `lerobot-train`, then the stock `lerobot-eval` on
the task's point-cloud env (`metaworld_pointcloud`, or `adroit_pointcloud` for `adroit-*` tasks such as
`adroit-door`) with the same seeds. Two kinds of budget:

* `steps:N`   the same number of optimizer steps for every policy;
* `minutes:M` the same wall-clock training minutes on this machine: a 50-step calibration run measures each
  policy's seconds per step (data + update, median of the 10-step windows after the first), and the step count
  is set to fit M minutes.

The point-cloud policies train on the same episodes (same seeds, same expert) collected without the RGB column,
since LeRobot's loader decodes every image column whether a policy reads it or not
(`--pointcloud-policies-on-image-data` gives them the RGB dataset too).

The paper's protocol (3 seeds, 3000 epochs, SR5 from evaluations during training) is
`--seeds 0,1,2 --budget steps:<3000 epochs in steps> --eval-freq <K>`; the run writes SR5 when `--eval-freq`
is set. Results: benchmarks/results/success_<tag>.md and .json, and a PNG of success against parameters.

Policies (`--policies`):
  tiny, base          PocketDP3 variants, bf16 autocast where native (else fp32), 2 DDIM steps
  diffusion           LeRobot DiffusionPolicy, its defaults (ResNet-18 from scratch, down_dims 512/1024/2048),
                      MetaWorld horizon 16 / 2 obs / 8 actions, evaluated with 10 DDIM steps
  diffusion-small     the same with down_dims 64/128/256 (a clearly labelled smaller configuration for CPUs)
  base-mlp, base-unet PocketDP3-base with the paper's ablation denoisers (`--policy.denoiser=mlp|unet`)
"""

from __future__ import annotations

import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from benchmarks._common import base_parser, machine_info, md_table, write_results
from lerobot_pocketdp3.compat import precision_flags, tracker_flags
from lerobot_pocketdp3.envs import TRAIN_VIDEO_ENVS, env_type_for
from lerobot_pocketdp3.precision import bf16_is_native

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent

POLICY_ARGS: dict[str, list[str]] = {
    "tiny": ["--policy.type=pocketdp3", "--policy.variant=tiny"],
    "base": ["--policy.type=pocketdp3", "--policy.variant=base"],
    "diffusion": [
        "--policy.type=diffusion",
        "--policy.pretrained_backbone_weights=null",
        "--policy.horizon=16",
        "--policy.n_obs_steps=2",
        "--policy.n_action_steps=8",
        "--policy.drop_n_last_frames=7",
        "--policy.noise_scheduler_type=DDIM",
        "--policy.num_inference_steps=10",
    ],
}
POLICY_ARGS["diffusion-small"] = [*POLICY_ARGS["diffusion"], "--policy.down_dims=[64,128,256]"]
# The paper's denoiser ablation: PocketDP3-base's encoder and training with another denoiser of its size.
POLICY_ARGS["base-mlp"] = [*POLICY_ARGS["base"], "--policy.denoiser=mlp"]
POLICY_ARGS["base-unet"] = [*POLICY_ARGS["base"], "--policy.denoiser=unet"]
LABELS = {
    "tiny": "PocketDP3-tiny (2 DDIM steps)",
    "base": "PocketDP3-base (2 DDIM steps)",
    "diffusion": "LeRobot DiffusionPolicy, defaults (10 DDIM steps)",
    "diffusion-small": "LeRobot DiffusionPolicy, SMALLER: down_dims 64/128/256 (10 DDIM steps)",
    "base-mlp": "Vanilla-MLP denoiser, base encoder (2 DDIM steps)",
    "base-unet": "Vanilla-UNet denoiser, base encoder (2 DDIM steps)",
}
CALIBRATION_STEPS = 50  # logged every 10: four windows after the warm-up one
_STEP_LINE = re.compile(r"step:(\d+) .*updt_s:([0-9.]+) data_s:([0-9.]+)")
_PARAMS = re.compile(r"num_learnable_params=(\d+)")


def _env() -> dict:
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "WANDB_MODE": "disabled",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "PYTHONWARNINGS": "ignore",
    }


def _run(cmd: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        code = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env(), cwd=ROOT).returncode
    if code != 0:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-15:])
        raise RuntimeError(f"{cmd[0]} failed ({code}); log {log}:\n{tail}")


def collect(task: str, work: Path, images: bool = True) -> Path:
    """The 10-demo dataset of `task` (seeds 0.. as always, so with or without RGB the episodes are the same)."""
    data = work / ("data" if images else "data_no_image") / task
    if not (data / "meta" / "info.json").exists():
        _run(
            [
                str(BIN / "lerobot-pocketdp3-collect"),
                "--task",
                task,
                "--episodes",
                "10",
                "--root",
                str(data),
                "--repo-id",
                f"local/mw-{task}",
                "--no-progress",
                *([] if images else ["--no-image"]),
            ],
            work / "logs" / f"collect_{task}{'' if images else '_no_image'}.log",
        )
    return data


def train(
    policy: str,
    task: str,
    data: Path,
    steps: int,
    seed: int,
    batch: int,
    out: Path,
    log: Path,
    eval_freq: int,
    eval_episodes: int,
    device: str = "cpu",
    extra: Sequence[str] = (),
) -> None:
    """lerobot-train of ``policy``; ``extra`` flags go last (they override the policy's own)."""
    # every policy in the precision the hardware runs natively (bf16 autocast or fp32), in the installed LeRobot's flags
    cmd = [
        str(BIN / "lerobot-train"),
        *POLICY_ARGS[policy],
        *precision_flags(bf16_is_native(device), device),
        f"--policy.device={device}",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id=local/mw-{task}",
        f"--dataset.root={data}",
        f"--steps={steps}",
        f"--batch_size={batch}",
        f"--save_freq={steps}",
        "--log_freq=10",
        "--num_workers=1",
        f"--seed={seed}",
        f"--output_dir={out}",
        *tracker_flags(),
        *extra,
    ]
    if eval_freq:
        pixels = str(policy.startswith("diffusion")).lower()
        cmd += [
            f"--env.type={env_type_for(task)}",
            f"--env.task={task}",
            f"--env.use_pixels={pixels}",
            f"--env.video_envs={TRAIN_VIDEO_ENVS}",  # RGB only for the episodes lerobot-train records
            f"--env_eval_freq={eval_freq}",
            f"--eval.n_episodes={eval_episodes}",
            f"--eval.batch_size={eval_episodes}",
            "--eval.use_async_envs=false",
        ]
    _run(cmd, log)


def _finished(log: Path) -> bool:
    """Whether a lerobot-train log is that of a run that got to its end."""
    return log.exists() and "End of training" in log.read_text(errors="replace")


def seconds_per_step(log: Path) -> float:
    """Median data + update seconds per step over the logged 10-step windows after the first (warm-up); the median
    so that one window slowed by something else on the machine does not set the budget."""
    rows = [float(u) + float(d) for _, u, d in _STEP_LINE.findall(log.read_text(errors="replace"))]
    return statistics.median(rows[1:] or rows)


def evaluate(
    ckpt: Path, task: str, episodes: int, seed: int, out: Path, log: Path, pixels: bool, device: str = "cpu"
) -> dict:
    """lerobot-eval; RGB is rendered only for policies that read images."""
    _run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={ckpt}",
            f"--policy.device={device}",
            f"--env.type={env_type_for(task)}",
            f"--env.task={task}",
            f"--env.use_pixels={str(pixels).lower()}",
            f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={episodes}",
            "--eval.use_async_envs=false",
            f"--seed={seed}",
            f"--output_dir={out}",
        ],
        log,
    )
    return json.loads((out / "eval_info.json").read_text())["overall"]


def _steps_for(budget: str, sps: float, max_minutes: float | None) -> tuple[int, int | None]:
    """(steps to run, steps asked) for a budget: `minutes:M` fits M minutes at `sps`; `steps:N` is N, cut to what
    fits `max_minutes` when that is set (then the row says how far the policy got)."""
    kind, value = budget.split(":")
    if kind == "minutes":
        return max(int(float(value) * 60 / sps), 1), None
    if kind != "steps":
        raise SystemExit(f"--budget must be steps:N or minutes:M, got {budget!r}")
    asked = int(value)
    if max_minutes is not None:
        return min(asked, max(int(max_minutes * 60 / sps), 1)), asked
    return asked, asked


def summary_table(records: list[dict], tasks: list[str], budgets: list[str]) -> str:
    """One row per policy, one column per budget and task: success % (steps trained), mean over seeds."""
    columns = [(b, t) for b in budgets for t in tasks]
    by_policy: dict[str, dict[tuple[str, str], list[dict]]] = {}
    for r in records:
        by_policy.setdefault(r["label"], {}).setdefault((r["budget"], r["task"]), []).append(r)
    rows = []
    for label, cells in by_policy.items():
        row = [label]
        for col in columns:
            rs = cells.get(col)
            if not rs:
                row.append("not run")
                continue
            rate = statistics.mean(r["success"] for r in rs)
            steps = "/".join(sorted({str(r["steps"]) for r in rs}))
            short = "" if all(r["budget_reached"] for r in rs) else f" of {rs[0]['steps_asked']}"
            row.append(f"{rate:.0f}% ({steps}{short} steps)")
        rows.append(row)
    headers = ["policy", *[f"{t.removesuffix('-v3')}, {b}" for b, t in columns]]
    return "Success (lerobot-eval, % of episodes; steps trained in brackets):\n\n" + md_table(headers, rows)


def main() -> None:
    p = base_parser(__doc__.splitlines()[0], quick=False, threads=False)
    p.add_argument("--tasks", default="button-press-topdown-v3,assembly-v3,coffee-button-v3")
    p.add_argument("--policies", default="tiny,base,diffusion-small")
    p.add_argument("--seeds", default="0")
    p.add_argument(
        "--budget",
        action="extend",
        nargs="+",
        default=None,
        help="steps:N and/or minutes:M (one or more, repeatable; default steps:1000 minutes:8)",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="cap on the training minutes of a steps: budget; a policy too slow to reach N steps in it "
        "trains for what fits and its row says how far it got (default: no cap)",
    )
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes (seeds 1000...)")
    p.add_argument("--eval-freq", type=int, default=0, help="also evaluate during training (for SR5)")
    p.add_argument(
        "--success-from-training",
        action="store_true",
        help="with --eval-freq dividing the steps: take the success of the final weights from "
        "lerobot-train's own last evaluation (fresh evaluation-stream scenes from --seed) instead "
        "of a separate lerobot-eval on seeds 1000.. (saves one evaluation per run)",
    )
    p.add_argument("--work", type=Path, default=ROOT / "outputs" / "bench_success")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="train nothing: table the runs already in --work, the missing ones as 'not run'",
    )
    p.add_argument(
        "--pointcloud-policies-on-image-data",
        action="store_true",
        help="train PocketDP3 on the dataset with RGB too (it then pays LeRobot's PNG decoding in the "
        "loader); by default it gets the same episodes collected without the image column",
    )
    args = p.parse_args()
    budgets = args.budget or ["steps:1000", "minutes:8"]
    tasks, policies = args.tasks.split(","), args.policies.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    unknown = [x for x in policies if x not in POLICY_ARGS]
    if unknown:
        p.error(f"unknown policies {unknown}; choose from {sorted(POLICY_ARGS)}")
    machine = machine_info(args.device)
    on = "" if args.device == "cpu" else f"_{args.device}"  # CPU runs keep the names they were stored under
    rows, records = [], []
    for task in tasks:
        for policy in policies:
            images = policy.startswith("diffusion") or args.pointcloud_policies_on_image_data
            suffix = "" if images else "_no_image"
            calib = args.work / "runs" / task / policy / f"calibration{on}_bs{args.batch_size}{suffix}"
            if not _finished(calib / "train.log"):
                if args.report_only:
                    rows.append([task, LABELS[policy], "-", "-", ", ".join(budgets), "-", "-", "-", "-", "not run"])
                    continue
                shutil.rmtree(calib, ignore_errors=True)  # what a stopped calibration left
                data = collect(task, args.work, images=images)
                train(
                    policy,
                    task,
                    data,
                    CALIBRATION_STEPS,
                    0,
                    args.batch_size,
                    calib / "run",
                    calib / "train.log",
                    0,
                    0,
                    args.device,
                )
            sps = seconds_per_step(calib / "train.log")
            params = int(_PARAMS.search((calib / "train.log").read_text()).group(1))
            for budget in budgets:
                steps, asked = _steps_for(budget, sps, args.max_minutes)
                from_training = args.success_from_training and args.eval_freq and steps % args.eval_freq == 0
                if args.success_from_training and not from_training and not args.report_only:
                    p.error(
                        f"--success-from-training needs --eval-freq to divide the steps, got "
                        f"{args.eval_freq=} and {steps} steps"
                    )
                for seed in seeds:
                    # Runs are keyed by what was trained (steps, batch, seed, data): budgets that come to it share one.
                    # (a run that evaluated during training, for SR5, is another run than one that did not)
                    ev = f"_ev{args.eval_freq}x{args.episodes}" if args.eval_freq else ""
                    name = f"steps{steps}{on}_bs{args.batch_size}_seed{seed}{ev}{suffix}"
                    run = args.work / "runs" / task / policy / name
                    done = run / "record.json"
                    if not done.exists() and args.report_only:
                        rows.append(
                            [
                                task,
                                LABELS[policy],
                                "-",
                                f"{params / 1e6:.2f}M",
                                budget,
                                seed,
                                steps,
                                f"{sps:.2f}",
                                "-",
                                "not run",
                            ]
                        )
                        continue
                    if not done.exists():
                        shutil.rmtree(run, ignore_errors=True)  # what a stopped run left (record.json comes last)
                        data = collect(task, args.work, images=images)
                        t0 = time.time()
                        train(
                            policy,
                            task,
                            data,
                            steps,
                            seed,
                            args.batch_size,
                            run / "train",
                            run / "train.log",
                            args.eval_freq,
                            args.episodes,
                            args.device,
                        )
                        train_min = (time.time() - t0) / 60
                        ckpt = run / "train" / "checkpoints" / "last" / "pretrained_model"
                        t1 = time.time()
                        if from_training:
                            from lerobot_pocketdp3.metrics import parse_train_log

                            last = parse_train_log(run / "train.log")[-1]
                            if last.step != steps:
                                raise RuntimeError(
                                    f"the last evaluation in {run / 'train.log'} is at step "
                                    f"{last.step}, not at the final step {steps}"
                                )
                            overall = {"pc_success": last.success, "n_episodes": last.n_episodes}
                        else:
                            overall = evaluate(
                                ckpt,
                                task,
                                args.episodes,
                                1000,
                                run / "eval",
                                run / "eval.log",
                                pixels=policy.startswith("diffusion"),
                                device=args.device,
                            )
                        run_record = {
                            "task": task,
                            "policy": policy,
                            "label": LABELS[policy],
                            "dataset": "with RGB" if images else "same episodes, no RGB column",
                            "seed": seed,
                            "steps": steps,
                            "seconds_per_step": sps,
                            "params": params,
                            "batch_size": args.batch_size,
                            "train_minutes": train_min,
                            "eval_minutes": (time.time() - t1) / 60,
                            "success": overall["pc_success"],
                            "n_episodes": overall["n_episodes"],
                            "final_eval": (f"lerobot-train's last evaluation, seeds {seed}-{seed + args.episodes - 1}")
                            if from_training
                            else f"lerobot-eval, seeds 1000-{999 + overall['n_episodes']}",
                        }
                        if args.eval_freq:
                            from lerobot_pocketdp3.metrics import parse_train_log, sr5_or_none

                            points = parse_train_log(run / "train.log")
                            run_record["sr5"] = sr5_or_none(points)
                        done.write_text(json.dumps(run_record, indent=1))
                    record = {
                        **json.loads(done.read_text()),
                        "budget": budget,
                        "steps_asked": asked,
                        "budget_reached": asked is None or steps == asked,
                    }
                    records.append(record)
                    got = str(steps)
                    if not record["budget_reached"]:
                        got += f" of {asked} ({args.max_minutes:g}-min cap)"
                    rows.append(
                        [
                            task,
                            LABELS[policy],
                            record["dataset"],
                            f"{params / 1e6:.2f}M",
                            budget,
                            seed,
                            got,
                            f"{sps:.2f}",
                            f"{record['train_minutes']:.1f}",
                            f"{record['success']:.0f}% of {record['n_episodes']}",
                        ]
                        + (
                            [f"{record['sr5']:.0f}%" if record.get("sr5") is not None else "-"]
                            if args.eval_freq
                            else []
                        )
                    )
                    print(rows[-1], flush=True)
    headers = [
        "task",
        "policy",
        "data",
        "params",
        "budget",
        "seed",
        "steps",
        "s/step",
        "train min",
        "success (lerobot-eval)",
    ]
    headers += ["SR5"] if args.eval_freq else []
    body = (
        md_table(headers, rows)
        + (
            "\n\nSuccess: lerobot-eval on the task's point-cloud env (metaworld_pointcloud or adroit_pointcloud), "
            "seeds 1000.., the final (EMA for PocketDP3) weights. "
            "s/step: data + update seconds per step (median of 10-step windows) in a short calibration run, which sets "
            "the step count of a "
            "`minutes:` budget (and of a capped `steps:` budget). Train minutes include lerobot-train's start-up and "
            "checkpointing. A row that shares its step count with another budget's row is the same run."
        )
        + (
            "\n\nTabled from the runs already in the work folder (`benchmarks/success_cpu.sh` has the calls that "
            "trained them); the same command without `--report-only` trains what is missing."
            if args.report_only
            else ""
        )
    )
    body = summary_table(records, tasks, budgets) + "\n\n" + body
    write_results(
        args, "success", "Success side by side (lerobot-train + lerobot-eval)", body, {"records": records}, machine
    )


if __name__ == "__main__":
    main()
