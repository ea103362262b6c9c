"""Vector envs for the suites' ``EnvConfig.create_envs``: one VectorEnv of ``n_envs`` copies per task."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym

__all__ = ["make_vector_envs"]


def make_vector_envs(
    factory_for: Callable[[str], Callable[[], gym.Env]],
    tasks: Sequence[str],
    n_envs: int,
    use_async_envs: bool = False,
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """{task: {0: VectorEnv}}, LeRobot's layout. ``factory_for(task)`` returns a picklable env factory.

    Async envs (``use_async_envs`` and more than one env) start their workers with the ``forkserver`` context,
    as LeRobot does; both kinds reset a finished sub-env in the same step.
    """
    if n_envs < 1:
        raise ValueError(f"n_envs must be at least 1, got {n_envs}")
    out: dict[str, dict[int, gym.vector.VectorEnv]] = {}
    for task in tasks:
        fns = [factory_for(task) for _ in range(n_envs)]
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(
                fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
            )
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        out[task] = {0: vec}
    return out
