"""Success of the shipped DAPG experts in gymnasium-robotics' Adroit envs, under the protocol of adroit_pointcloud.

``python -m benchmarks.adroit_experts`` (under a minute on one core; no rendering)

For each task and each scene stream (``demo``: the scenes the collector draws; ``eval``: the scenes lerobot-eval
draws), ``--episodes`` seeded episodes (seeds 0.. mapped through ``scene_seed``) of the bare ``AdroitHand*-v1`` env:
the expert's mean action, clipped to [-1, 1], repeated for ``action_repeat`` simulator steps, for the task's episode
length. Columns: DP3's success rule (goal achieved at the final step), the demo keep rule (goal on >= 10 simulator
steps), and, for reference, success at any step. Also the same without the action repeat (1 simulator step per
expert action, 2x the env steps), the setting the experts were trained in.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from benchmarks._common import base_parser, machine_info, md_table, write_results
from lerobot_pocketdp3.envs.adroit_tasks import TASKS
from lerobot_pocketdp3.envs.scenes import SCENE_STREAMS, scene_seed
from lerobot_pocketdp3.experts import ADROIT_EXPERT_DIR, load_dapg_expert


def rollout(env: gym.Env, expert, seed: int, env_steps: int, repeat: int, min_goal_steps: int) -> dict[str, bool]:
    """One episode; returns DP3's final-step success, the keep rule and success at any step."""
    obs, _ = env.reset(seed=seed)
    goal_steps, goal = 0, False
    for _ in range(env_steps):
        action = expert.get_action(obs)
        for _ in range(repeat):
            obs, _, _, _, info = env.step(action)
            goal = bool(info["success"])
            goal_steps += int(goal)
    return {"final": goal, "kept": goal_steps >= min_goal_steps, "any": goal_steps > 0}


def main() -> None:
    import gymnasium_robotics

    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    args = p.parse_args()
    gym.register_envs(gymnasium_robotics)
    rows, data = [], []
    for row in TASKS.values():
        env = gym.make(row.gym_id, disable_env_checker=True).unwrapped
        expert = load_dapg_expert(ADROIT_EXPERT_DIR / row.expert_file)
        for repeat in (row.action_repeat, 1):
            env_steps = row.episode_length * row.action_repeat // repeat  # the same simulated time
            for stream in SCENE_STREAMS:
                results = [
                    rollout(env, expert, scene_seed(s, stream), env_steps, repeat, row.min_goal_steps)
                    for s in range(args.episodes)
                ]
                counts = {k: int(np.sum([r[k] for r in results])) for k in ("final", "kept", "any")}
                protocol = "adroit_pointcloud" if repeat == row.action_repeat else "no action repeat"
                rows.append([row.name, protocol, f"{env_steps} x {repeat}", stream,
                             *(f"{counts[k]}/{args.episodes}" for k in ("final", "kept", "any"))])
                data.append({"task": row.name, "action_repeat": repeat, "env_steps": env_steps, "stream": stream,
                             "episodes": args.episodes, **counts})
                print(rows[-1], flush=True)
        env.close()
    headers = ["task", "protocol", "env steps x repeat", "scenes", "success (final step, DP3)",
               "kept as demo (goal >= 10 sim steps)", "success (any step)"]
    body = md_table(headers, rows) + (
        f"\n\n{args.episodes} episodes per row, seeds 0-{args.episodes - 1} of the named scene stream "
        "(demo: simulator seeds 2s, eval: 2s+1). Deterministic expert (mean action, clipped)."
    )
    write_results(args, "adroit_experts", "DAPG experts in gymnasium-robotics' Adroit envs", body,
                  {"rows": data}, machine_info("cpu"))


if __name__ == "__main__":
    main()
