"""Success of the shipped DAPG experts in gymnasium-robotics' Adroit envs, under each success rule of adroit_pointcloud.

``python -m benchmarks.adroit_experts`` (about a minute on one core; no rendering)

For each task and each scene stream (``demo``: the scenes the collector draws; ``eval``: the scenes lerobot-eval
draws), ``--episodes`` seeded episodes (seeds 0.. mapped through ``scene_seed``) of the bare ``AdroitHand*-v1`` env:
the expert's mean action, clipped to [-1, 1], repeated for ``action_repeat`` simulator steps. Each episode runs the
longer of the task's evaluation length and its demo length (pen: 50 and 100 env steps) and is scored at the
evaluation length under each rule of ``adroit_tasks.SUCCESS_RULES`` (``dp3``: DP3's goal test held at each of the
last 2 env steps, with DP3's own half-credit score beside it; ``gymnasium``: gymnasium-robotics' test at the final
step), and for the demo keep rule (goal on >= 10 simulator steps over the demo length) under each rule. Also the same
without the action repeat (1 simulator step per expert action, 2x the env steps), the setting the experts were
trained in.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from benchmarks._common import base_parser, machine_info, md_table, write_results
from lerobot_pocketdp3.envs.adroit import goal_measures
from lerobot_pocketdp3.envs.adroit_tasks import SUCCESS_RULES, TASKS, AdroitTask
from lerobot_pocketdp3.envs.scenes import SCENE_STREAMS, scene_seed
from lerobot_pocketdp3.experts import ADROIT_EXPERT_DIR, load_dapg_expert


def rollout(env: gym.Env, expert, row: AdroitTask, seed: int, repeat: int) -> dict[str, float]:
    """One episode; per rule: success, DP3-style score (fraction of the final steps with the goal) and the keep rule."""
    scale = row.action_repeat // repeat  # env steps per env step of the adroit_pointcloud protocol
    eval_steps, demo_steps = row.episode_length * scale, row.demo_length * scale
    obs, _ = env.reset(seed=seed)
    goals = {name: [] for name in SUCCESS_RULES}  # per env step: the goal after its last simulator step
    sim_goals = dict.fromkeys(SUCCESS_RULES, 0)  # simulator steps with the goal, over the demo length
    for _ in range(max(eval_steps, demo_steps)):
        action = expert.get_action(obs)
        for _ in range(repeat):
            obs, _, _, _, _ = env.step(action)
            measures = goal_measures(row.name, env)
            step_goal = {name: rule.goal(row.name, measures) for name, rule in SUCCESS_RULES.items()}
            if len(goals["dp3"]) < demo_steps:
                for name, goal in step_goal.items():
                    sim_goals[name] += int(goal)
        for name in SUCCESS_RULES:
            goals[name].append(step_goal[name])
    out: dict[str, float] = {}
    for name, rule in SUCCESS_RULES.items():
        final = goals[name][eval_steps - rule.final_steps : eval_steps]
        out[f"{name}_success"] = float(all(final))
        out[f"{name}_score"] = float(np.mean(final))
        out[f"{name}_kept"] = float(sim_goals[name] >= row.min_goal_steps)
    return out


def main() -> None:
    import gymnasium_robotics

    p = base_parser(__doc__.splitlines()[0], quick=False, threads=False)
    p.add_argument("--episodes", type=int, default=20)
    args = p.parse_args()
    gym.register_envs(gymnasium_robotics)
    rows, data = [], []
    keys = ("dp3_success", "dp3_score", "gymnasium_success", "dp3_kept", "gymnasium_kept")
    for row in TASKS.values():
        env = gym.make(row.gym_id, disable_env_checker=True).unwrapped
        expert = load_dapg_expert(ADROIT_EXPERT_DIR / row.expert_file)
        for repeat in (row.action_repeat, 1):
            scale = row.action_repeat // repeat
            for stream in SCENE_STREAMS:
                results = [rollout(env, expert, row, scene_seed(s, stream), repeat) for s in range(args.episodes)]
                totals = {k: float(np.sum([r[k] for r in results])) for k in keys}
                protocol = "adroit_pointcloud" if repeat == row.action_repeat else "no action repeat"
                rows.append(
                    [
                        row.name,
                        protocol,
                        f"{row.episode_length * scale} x {repeat}",
                        stream,
                        *(f"{totals[k]:g}/{args.episodes}" for k in keys),
                    ]
                )
                data.append(
                    {
                        "task": row.name,
                        "action_repeat": repeat,
                        "env_steps": row.episode_length * scale,
                        "demo_steps": row.demo_length * scale,
                        "stream": stream,
                        "episodes": args.episodes,
                        **totals,
                    }
                )
                print(rows[-1], flush=True)
        env.close()
    headers = [
        "task",
        "protocol",
        "env steps x repeat",
        "scenes",
        "success, dp3 rule (goal at last 2 steps)",
        "DP3's score (half credit for 1 of 2)",
        "success, gymnasium rule (final step)",
        "kept as demo, dp3 rule",
        "kept as demo, gymnasium rule",
    ]
    body = md_table(headers, rows) + (
        f"\n\n{args.episodes} episodes per row, seeds 0-{args.episodes - 1} of the named scene stream "
        "(demo: simulator seeds 2s, eval: 2s+1). Deterministic expert (mean action, clipped). Rules: dp3 = VRL3's "
        "mj_envs goal tests (door hinge > 1.4, nail < 0.01 m, pen orientation similarity > 0.95) over the last 2 env "
        "steps; gymnasium = gymnasium-robotics' `success` (door hinge >= 1.35, nail < 0.01 m, pen within 0.075 m and "
        "similarity > 0.95) at the final step. Kept as demo: goal on >= 10 simulator steps over the demo length "
        "(100 env steps for every task)."
    )
    write_results(
        args,
        "adroit_experts",
        "DAPG experts in gymnasium-robotics' Adroit envs",
        body,
        {"rows": data},
        machine_info("cpu"),
    )


if __name__ == "__main__":
    main()
