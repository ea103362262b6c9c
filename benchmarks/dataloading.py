"""Data-loading throughput from a point-cloud LeRobotDataset, against the training step rate at batch 128.

The dataset is written here with ``LeRobotDataset.create`` (10 episodes x 200 frames; pointcloud (512, 3),
state (9,), action (4,); ``--with-image`` adds a (128, 128, 3) image as the collect CLI writes one) unless
``--root`` names an existing one (e.g. the output of ``lerobot-pocketdp3-collect``). Frames are read through
``torch.utils.data.DataLoader`` as lerobot-train reads them: ``delta_timestamps`` from PocketDP3's config
(2 observation steps, horizon 16), LeRobot's ``EpisodeAwareSampler`` (shuffled, ``drop_n_last_frames``),
batch 128, at ``num_workers`` 0 and 2. Each batch is (B, 2, 512, 3) + (B, 2, 9) + (B, 16, 4).

Compared in the same run with (a) the PocketDP3-tiny training step alone on a ready batch and (b) the
whole loop: load a batch, run the real preprocessor (normalisation), one training step. Both with the installed
LeRobot's own dataset reader and with ``lerobot_pocketdp3.fast_loading`` (switched on for PocketDP3's training runs),
which serves numeric columns from numpy instead of python lists. ``benchmarks/reader_versions.py`` compares the
readers of LeRobot 0.6 and 0.7.

    python -m benchmarks.dataloading [--device cuda] [--quick] [--with-image] [--root DIR --repo-id ID]
"""

from __future__ import annotations

import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks._common import (  # noqa: E402
    ACTION,
    ACTION_DIM,
    N_POINTS,
    OBS_IMAGE,
    OBS_POINTCLOUD,
    OBS_STATE,
    STATE_DIM,
    base_parser,
    fmt,
    machine_info,
    md_table,
    pocketdp3_config,
    setup,
    sync,
    write_results,
)

FPS = 80  # MetaWorld's control rate, as the collect CLI records it


def write_dataset(root: Path, n_episodes: int, episode_len: int, with_image: bool, seed: int = 0):
    """A LeRobotDataset of random-walk episodes with MetaWorld shapes (the values do not matter for speed)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        OBS_POINTCLOUD: {"dtype": "float32", "shape": (N_POINTS, 3), "names": ["points", "xyz"]},
        OBS_STATE: {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        ACTION: {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    if with_image:
        features[OBS_IMAGE] = {"dtype": "image", "shape": (128, 128, 3), "names": ["height", "width", "channels"]}
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(repo_id="local/pocketdp3_bench", fps=FPS, features=features, root=root, use_videos=False)
    base_cloud = rng.uniform([-0.5, 0.3, 0.0], [0.5, 0.9, 0.5], (N_POINTS, 3)).astype(np.float32)
    for _ in range(n_episodes):
        ee = rng.uniform([-0.2, 0.5, 0.1], [0.2, 0.7, 0.3]).astype(np.float32)
        for _ in range(episode_len):
            act = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
            ee = (ee + 0.01 * act[:3]).astype(np.float32)
            frame = {
                OBS_POINTCLOUD: base_cloud + 0.005 * rng.standard_normal((N_POINTS, 3)).astype(np.float32),
                OBS_STATE: np.concatenate([ee, ee + 0.01, ee - 0.01]).astype(np.float32),
                ACTION: act,
                "task": "benchmark",
            }
            if with_image:
                frame[OBS_IMAGE] = rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return ds


def open_dataset(root: Path, repo_id: str, config):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dt = {k: [i / meta.fps for i in config.observation_delta_indices] for k in (OBS_POINTCLOUD, OBS_STATE)}
    dt[ACTION] = [i / meta.fps for i in config.action_delta_indices]
    if OBS_IMAGE in meta.features:
        dt[OBS_IMAGE] = [i / meta.fps for i in config.observation_delta_indices]
    return LeRobotDataset(repo_id, root=root, delta_timestamps=dt), dt


def make_loader(ds, config, batch_size: int, num_workers: int, device):
    from lerobot.datasets import EpisodeAwareSampler

    sampler = EpisodeAwareSampler(
        ds.meta.episodes["dataset_from_index"],
        ds.meta.episodes["dataset_to_index"],
        episode_indices_to_use=ds.episodes,
        drop_n_last_frames=config.drop_n_last_frames,
        shuffle=True,
        seed=0,
    )
    return torch.utils.data.DataLoader(
        ds,
        batch_size=batch_size,
        sampler=sampler,
        num_workers=num_workers,
        pin_memory=device.type == "cuda",
        drop_last=True,
        persistent_workers=num_workers > 0,
    )


def use_reader(kind: str) -> None:
    """'lerobot': LeRobot's own DatasetReader; 'fast': lerobot_pocketdp3.fast_loading's numeric reader.

    The environment variable reaches the DataLoader workers, which switch the fast reader on by themselves.
    """
    from lerobot_pocketdp3 import fast_loading

    if kind == "lerobot":
        os.environ["POCKETDP3_FAST_LOADER"] = "0"
        fast_loading.disable()
    else:
        os.environ["POCKETDP3_FAST_LOADER"] = "1"
        if not fast_loading.enable():
            raise SystemExit(f"the fast reader does not apply to LeRobot {_lerobot_version()} (see the log)")


def _lerobot_version() -> str:
    from importlib.metadata import version

    return version("lerobot")


def cycle(loader):
    while True:
        yield from loader


def time_loader(loader, n_batches: int, n_warmup: int) -> list[float]:
    """Seconds per batch for `n_batches` batches after `n_warmup` (worker start-up is in the warm-up)."""
    it = cycle(loader)
    for _ in range(n_warmup):
        next(it)
    out = []
    for _ in range(n_batches):
        t0 = time.perf_counter()
        next(it)
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    parser = base_parser(__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=None, help="an existing dataset (default: write one)")
    parser.add_argument("--repo-id", default="local/pocketdp3_bench")
    parser.add_argument("--with-image", action="store_true", help="add a 128x128 image feature to the dataset")
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument(
        "--precision", choices=["fp32", "bf16"], default="bf16", help="precision of the training step compared against"
    )
    args = parser.parse_args()
    device = setup(args)
    machine = machine_info(device)
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
    from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors

    n_batches = 4 if args.quick else 12
    n_steps = 2 if args.quick else 6
    cfg = pocketdp3_config("tiny", device=str(device))

    tmp = None
    if args.root is None:
        tmp = Path(tempfile.mkdtemp(prefix="pocketdp3_bench_data_"))
        root = tmp / "data"
        t0 = time.perf_counter()
        write_dataset(root, 3 if args.quick else 10, 200, args.with_image)
        write_s = time.perf_counter() - t0
        repo_id = "local/pocketdp3_bench"
    else:
        root, repo_id, write_s = args.root, args.repo_id, None
    try:
        ds, dt = open_dataset(root, repo_id, cfg)
        source = f"`{args.root}`" if args.root else "written by this script"
        features = sorted(k for k in ds.meta.features if k.startswith(("observation", "action")))
        stats = ds.meta.stats
        pre, _ = make_pocketdp3_pre_post_processors(cfg, dataset_stats=stats)
        torch.manual_seed(0)
        policy = PocketDP3Policy(cfg).to(device).train()
        opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-8)
        dtype = torch.bfloat16 if args.precision == "bf16" else None

        def train_step(batch):
            with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
                loss, _ = policy.forward(batch)
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            policy.update()

        keep = (OBS_POINTCLOUD, OBS_STATE, ACTION, "action_is_pad")
        rows, data = (
            [],
            {
                "dataset": {
                    "root": str(root),
                    "frames": ds.num_frames,
                    "episodes": ds.num_episodes,
                    "features": features,
                    "fps": ds.meta.fps,
                    "write_s": write_s,
                },
                "delta_timestamps": dt,
                "batch_size": args.batch_size,
                "results": {},
            },
        )

        # The training step alone, on a batch that is already loaded and normalised.
        ready = pre(
            {k: v for k, v in next(iter(make_loader(ds, cfg, args.batch_size, 0, device))).items() if k in keep}
        )
        train_step(ready)
        train_step(ready)
        step_times = []
        for _ in range(n_steps):
            t0 = time.perf_counter()
            train_step(ready)
            sync(device)
            step_times.append(time.perf_counter() - t0)
        step_rate = args.batch_size / statistics.median(step_times)
        data["results"]["train_step_only"] = {"samples_per_s": step_rate, "n": n_steps}
        rows.append(
            [
                f"training step only (tiny, {args.precision}, EMA update included)",
                "-",
                fmt(step_rate, 1),
                "1.00x",
                n_steps,
            ]
        )

        for reader in ("lerobot", "fast"):
            use_reader(reader)
            ds_r, _ = open_dataset(root, repo_id, cfg)
            slow = reader == "lerobot"
            label = "LeRobot's reader" if slow else "PocketDP3 fast reader"
            nb = max(1, n_batches // 4) if slow else n_batches
            ns = max(1, n_steps // 3) if slow else n_steps
            for nw in (0, 2):
                loader = make_loader(ds_r, cfg, args.batch_size, nw, device)
                t = time_loader(loader, nb, 1 if nw == 0 else 2)
                rate = args.batch_size / statistics.median(t)
                data["results"][f"{reader}_loader_nw{nw}"] = {"samples_per_s": rate, "n": nb}
                rows.append([f"{label}: DataLoader alone", nw, fmt(rate, 1), f"{rate / step_rate:.2f}x", nb])
                it = cycle(loader)
                next(it)
                times = []
                for _ in range(ns):
                    t0 = time.perf_counter()
                    batch = pre({k: v for k, v in next(it).items() if k in keep})
                    train_step(batch)
                    sync(device)
                    times.append(time.perf_counter() - t0)
                loop_rate = args.batch_size / statistics.median(times)
                data["results"][f"{reader}_load_preprocess_train_nw{nw}"] = {"samples_per_s": loop_rate, "n": ns}
                rows.append(
                    [
                        f"{label}: load + preprocess + training step",
                        nw,
                        fmt(loop_rate, 1),
                        f"{loop_rate / step_rate:.2f}x",
                        ns,
                    ]
                )
                del it, loader
        use_reader("fast")
        table = md_table(["What", "Workers", "Samples/s", "vs training step alone", "Batches timed"], rows)
        shape = ", ".join(f"{k} {tuple(v.shape)}" for k, v in ready.items() if k in keep)
        body = (
            f"Dataset {source}: {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.meta.fps} fps, "
            f"features {features}" + (f" (written in {write_s:.0f} s)" if write_s else "") + ". "
            f"Batch {args.batch_size}: {shape}. Medians over the batches timed after warm-up "
            "(worker start-up excluded). On a CPU the loader workers share the cores with the training "
            "step.\n\n" + table
        )
        write_results(
            args, "dataloading", "Data loading against the training step", body, data, machine, per_cpu_class=True
        )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
