"""The paper's success metrics from a lerobot-train run: SR5, final success, success against steps.

lerobot-train (0.6.1) evaluates every `--env_eval_freq` steps on `--env.type` and logs, per evaluation,
``Eval policy at step N`` and then ``Suite overall aggregated: {... 'pc_success': X, 'n_episodes': E,
'eval_s': S ...}``; it writes no file for them. This module reads that log (save lerobot-train's output,
e.g. ``lerobot-train ... 2>&1 | tee train.log``) and lerobot-eval's ``eval_info.json``.

SR5 (DP3 / PocketDP3 protocol): the mean of the 5 highest evaluation success rates of a run, taken over at least 5
evaluations (the paper's runs make 15); a run with fewer has no SR5 and the report says how many it has.

Every number says which scenes it was measured on (:func:`describe_scenes`): lerobot-train evaluates episodes
``--seed`` .. ``--seed + n_episodes - 1`` (read from the config it logs at the start), and this package's envs
turn those into *evaluation-stream* scenes, never a demo's, and fresh ones at every evaluation of the run (the
k-th evaluation meets round k's scenes); lerobot-eval meets round 0's fixed scenes
(:mod:`lerobot_pocketdp3.envs.scenes`).
"""

from __future__ import annotations

import argparse
import ast
import json
import logging
import math
import re
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

logger = logging.getLogger(__name__)

_TIME = r"(\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2})"
_EVAL_AT = re.compile(_TIME + r".*Eval policy at step (\d+)")
_OVERALL = re.compile(_TIME + r".*Suite overall aggregated: (\{.*\})\s*$")
_START = re.compile(_TIME + r".*Start offline training")
# lerobot-train pretty-prints its config at the start: top-level keys one space in, the env's nine.
_CFG_SEED = re.compile(r"^ 'seed': (\d+|None),?\s*$")
_CFG_ENV = re.compile(r"^ 'env': \{")
_CFG_ENV_TYPE = re.compile(r"^ {9}'type': '([\w.-]+)',?\s*$")


@dataclass
class EvalPoint:
    """One evaluation: success rate in percent over `n_episodes`, at `step`, after `train_minutes` of
    training (wall time since training started, evaluation time excluded)."""

    step: int
    success: float
    n_episodes: int
    train_minutes: float | None = None


def _time(stamp: str) -> datetime:
    return datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S")


def _overall_dict(text: str) -> dict:
    """The logged dict is a python repr; keep only the scalar entries we need."""
    out = {}
    for key in ("pc_success", "n_episodes", "eval_s"):
        m = re.search(rf"'{key}': (nan|[-+0-9.eE]+)", text)
        if m:
            out[key] = float("nan") if m.group(1) == "nan" else ast.literal_eval(m.group(1))
    return out


def parse_train_log(path: str | Path) -> list[EvalPoint]:
    """Evaluation points, in order, from a saved lerobot-train log."""
    points: list[EvalPoint] = []
    start: datetime | None = None
    eval_seconds = 0.0
    pending: tuple[int, datetime] | None = None
    for line in Path(path).read_text(errors="replace").splitlines():
        if m := _START.search(line):
            start = _time(m.group(1))
        elif m := _EVAL_AT.search(line):
            pending = (int(m.group(2)), _time(m.group(1)))
        elif (m := _OVERALL.search(line)) and pending is not None:
            info = _overall_dict(m.group(2))
            step, at = pending
            minutes = None
            if start is not None:
                minutes = max((at - start).total_seconds() - eval_seconds, 0.0) / 60
            eval_seconds += float(info.get("eval_s", 0.0))
            points.append(
                EvalPoint(step, float(info.get("pc_success", math.nan)), int(info.get("n_episodes", 0)), minutes)
            )
            pending = None
    return points


@dataclass
class EvalScenes:
    """Which scenes an evaluation ran on: env type, first seed (None: unseeded) and episode count; ``training``:
    the evaluations of a lerobot-train run (fresh scenes each time), else one lerobot-eval run (fixed scenes)."""

    env_type: str | None
    start_seed: int | None
    n_episodes: int
    training: bool = False

    @property
    def seeds(self) -> tuple[int, int] | None:
        """First and last seed, or None for unseeded episodes."""
        if self.start_seed is None or self.n_episodes < 1:
            return None
        return self.start_seed, self.start_seed + self.n_episodes - 1


def uses_scene_streams(env_type: str | None) -> bool:
    """Whether `env_type` is one of this package's envs, whose evaluation scenes are never demo scenes."""
    if env_type is None:
        return False
    try:
        from lerobot.envs.configs import EnvConfig

        import lerobot_pocketdp3.envs  # noqa: F401  (registers the env types)

        return EnvConfig.get_choice_class(env_type).__module__.startswith("lerobot_pocketdp3.")
    except Exception:  # an env type unknown here
        return False


def describe_scenes(scenes: EvalScenes) -> str:
    """E.g. "20 evaluation-stream episodes, seeds 1000-1019, round 0" (what every published number should say)."""
    seeds = scenes.seeds
    where = f"seeds {seeds[0]}-{seeds[1]}" if seeds else "unseeded"
    if uses_scene_streams(scenes.env_type):
        rounds = "fresh scenes at every evaluation (round k at the k-th)" if scenes.training else "round 0"
        return f"{scenes.n_episodes} evaluation-stream episodes, {where}, {rounds}"
    env = scenes.env_type or "an unknown env"
    return f"{scenes.n_episodes} episodes of {env}, {where} (no scene streams: they may replay demo scenes)"


def training_eval_scenes(path: str | Path, n_episodes: int) -> EvalScenes:
    """The scenes of lerobot-train's evaluations, from the config it logs (``start_seed = --seed``)."""
    seed: int | None = None
    env_type: str | None = None
    in_env = False
    for line in Path(path).read_text(errors="replace").splitlines():
        if m := _CFG_SEED.match(line):
            seed = None if m.group(1) == "None" else int(m.group(1))
        elif _CFG_ENV.match(line):
            in_env = True
        elif in_env and (m := _CFG_ENV_TYPE.match(line)):
            env_type, in_env = m.group(1), False
        elif _START.search(line):
            break
    return EvalScenes(env_type, seed, n_episodes, training=True)


def read_eval_info(path: str | Path) -> EvalPoint:
    """Overall success of a lerobot-eval run (its eval_info.json); step is unknown (-1)."""
    overall = json.loads(Path(path).read_text())["overall"]
    return EvalPoint(-1, float(overall["pc_success"]), int(overall["n_episodes"]))


SR5_MIN_EVALUATIONS = 5
"""The fewest evaluations SR5 is taken over (the paper's way: the 5 best of the run's evaluations)."""


def scored(points: list[EvalPoint]) -> list[EvalPoint]:
    """The evaluations with a success rate (a NaN one, an evaluation that produced nothing, is left out)."""
    return [p for p in points if not math.isnan(p.success)]


def sr5(points: list[EvalPoint], k: int = 5, min_evaluations: int = SR5_MIN_EVALUATIONS) -> float:
    """Mean of the k best success rates over at least ``min_evaluations`` scored evaluations.

    Raises :class:`ValueError` naming the count when there are fewer (none: was ``--env_eval_freq`` set?).
    """
    if min_evaluations < 1 or k < 1:
        raise ValueError(f"k and min_evaluations must be >= 1, got {k=} {min_evaluations=}")
    rates = sorted((p.success for p in scored(points)), reverse=True)
    if not rates:
        raise ValueError("SR5 needs at least one evaluation; the log holds none (was --env_eval_freq set?)")
    if len(rates) < min_evaluations:
        raise ValueError(
            f"SR5 is taken over at least {min_evaluations} evaluations, got {len(rates)} "
            "(evaluate more often: --env_eval_freq <= steps / 5)"
        )
    return sum(rates[:k]) / len(rates[:k])


def sr5_or_none(points: list[EvalPoint]) -> float | None:
    """:func:`sr5`, or None for a run with fewer than :data:`SR5_MIN_EVALUATIONS` scored evaluations."""
    return sr5(points) if len(scored(points)) >= SR5_MIN_EVALUATIONS else None


def plot_success(points: list[EvalPoint], out: str | Path, title: str = "") -> Path:
    """Success against steps (and against training minutes when known) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with_minutes = all(p.train_minutes is not None for p in points)
    fig, axes = plt.subplots(1, 2 if with_minutes else 1, figsize=(9 if with_minutes else 5, 3.4), squeeze=False)
    steps = [p.step for p in points]
    rates = [p.success for p in points]
    ax = axes[0][0]
    ax.plot(steps, rates, "o-", color="tab:blue")
    ax.set_xlabel("optimizer steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    if with_minutes:
        ax2 = axes[0][1]
        ax2.plot([p.train_minutes for p in points], rates, "o-", color="tab:orange")
        ax2.set_xlabel("training minutes (evaluation excluded)")
        ax2.set_ylim(-3, 103)
        ax2.grid(alpha=0.3)
    n = {p.n_episodes for p in points}
    fig.suptitle(f"{title}  ({'/'.join(map(str, sorted(n)))} episodes per evaluation)".strip())
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def report(
    log: Path, final_eval: Path | None = None, final_seed: int | None = None, final_env: str | None = None
) -> dict:
    """SR5, the curve and the final success, each with the scenes it was measured on."""
    points = parse_train_log(log)
    result: dict = {"evaluations": [asdict(p) for p in points]}
    train_env = None
    if points:
        scenes = training_eval_scenes(log, points[0].n_episodes)
        train_env = scenes.env_type
        n = len(scored(points))
        result["sr5_evaluations"] = n
        result["sr5"] = sr5_or_none(points)
        result["last_training_eval"] = asdict(points[-1])
        result["training_eval_scenes"] = {**asdict(scenes), "description": describe_scenes(scenes)}
    if final_eval is not None:
        final = read_eval_info(final_eval)
        result["final"] = asdict(final)
        if final_seed is not None:
            scenes = EvalScenes(final_env or train_env, final_seed, final.n_episodes)
            result["final_scenes"] = {**asdict(scenes), "description": describe_scenes(scenes)}
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="lerobot-pocketdp3-report",
        description="SR5, final success and a success curve from a lerobot-train log (and lerobot-eval output).",
    )
    parser.add_argument("log", type=Path, help="saved output of lerobot-train (run with --env_eval_freq)")
    parser.add_argument("--final-eval", type=Path, help="eval_info.json written by lerobot-eval")
    parser.add_argument("--plot", type=Path, help="write success against steps / minutes to this PNG")
    parser.add_argument("--json", type=Path, help="write the report as JSON here")
    parser.add_argument("--title", default="", help="plot title")
    parser.add_argument("--final-seed", type=int, help="the --seed lerobot-eval ran with (its first episode's)")
    parser.add_argument("--final-env", help="the --env.type lerobot-eval ran on (default: the training log's)")
    args = parser.parse_args(argv)
    if not args.log.is_file():
        parser.error(f"no such log file: {args.log}")
    result = report(args.log, args.final_eval, args.final_seed, args.final_env)
    points = [EvalPoint(**p) for p in result["evaluations"]]
    for p in points:
        minutes = f"{p.train_minutes:6.1f} min" if p.train_minutes is not None else ""
        print(f"step {p.step:>6}  {minutes}  success {p.success:5.1f}% of {p.n_episodes}")
    if "sr5" in result:
        n = result["sr5_evaluations"]
        if result["sr5"] is None:
            print(
                f"SR5: not reported, {n} scored evaluation(s); it is taken over at least {SR5_MIN_EVALUATIONS} "
                "(evaluate more often: --env_eval_freq <= steps / 5)"
            )
        else:
            print(f"SR5 (mean of the 5 best of {n} evaluations): {result['sr5']:.1f}%")
        print(f"  scenes of each evaluation during training: {result['training_eval_scenes']['description']}")
    if "final" in result:
        f = result["final"]
        where = result.get("final_scenes", {}).get("description", "scenes unknown: pass --final-seed")
        print(f"final (lerobot-eval): {f['success']:.1f}% of {f['n_episodes']} episodes ({where})")
    if args.plot and points:
        print(f"plot: {plot_success(points, args.plot, args.title)}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
