"""The Adroit success rules: DP3's (default) and gymnasium-robotics', each threshold pinned by a constructed
simulator state just either side of it, and the episode scored over the rule's final steps."""

import mujoco
import numpy as np
import pytest

from lerobot_pocketdp3.envs.adroit import AdroitPointCloudEnv, AdroitPointCloudEnvConfig
from lerobot_pocketdp3.envs.adroit_tasks import DEFAULT_SUCCESS_RULE, SUCCESS_RULES, GoalBound, get_success_rule

EPS = 1e-6
DP3, GYM = SUCCESS_RULES["dp3"], SUCCESS_RULES["gymnasium"]


@pytest.fixture(scope="module")
def sims():
    envs = {task: AdroitPointCloudEnv(task, n_points=64, image_size=32) for task in ("door", "hammer", "pen")}
    for env in envs.values():
        env.reset(seed=0)
    yield {task: env._sim for task, env in envs.items()}
    for env in envs.values():
        env.close()


def _qpos_address(sim, joint: str) -> int:
    model = sim.env.model
    return int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def _set(sim, **qpos) -> dict[str, float]:
    """Sets joints of the current state, runs forward kinematics, returns the goal measures."""
    for joint, value in qpos.items():
        sim.env.data.qpos[_qpos_address(sim, joint)] = value
    mujoco.mj_forward(sim.env.model, sim.env.data)
    return sim.goal_measures()


def test_the_default_is_dp3s_rule_and_both_are_selectable():
    assert DEFAULT_SUCCESS_RULE == "dp3" and AdroitPointCloudEnvConfig(task="door").success_rule == "dp3"
    assert AdroitPointCloudEnvConfig(task="door", success_rule="gymnasium").gym_kwargs["success_rule"] == "gymnasium"
    assert (DP3.final_steps, GYM.final_steps) == (2, 1)
    with pytest.raises(ValueError, match=r"env.success_rule must be one of \('dp3', 'gymnasium'\), got 'mj'"):
        AdroitPointCloudEnvConfig(task="door", success_rule="mj")
    with pytest.raises(ValueError, match="unknown Adroit success rule 'x'; known rules: dp3, gymnasium"):
        get_success_rule("x")
    with pytest.raises(ValueError, match="GoalBound op must be one of"):
        GoalBound("hinge", "=>", 1.0)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("hinge", "dp3", "gym"),
    [
        (1.35 - EPS, False, False),
        (1.35, False, True),  # gymnasium-robotics: >= 1.35
        (1.4, False, True),  # DP3 (VRL3's mj_envs): > 1.4
        (1.4 + EPS, True, True),
    ],
)
def test_door_hinge_thresholds(sims, hinge, dp3, gym):
    measures = _set(sims["door"], door_hinge=hinge)
    assert measures["hinge"] == pytest.approx(hinge, abs=1e-12)
    assert (DP3.goal("door", measures), GYM.goal("door", measures)) == (dp3, gym)


@pytest.mark.slow
@pytest.mark.parametrize(("distance", "goal"), [(0.01 + 1e-5, False), (0.01 - 1e-5, True)])
def test_hammer_nail_threshold_is_shared(sims, distance, goal):
    sim = sims["hammer"]
    start = _set(sim, nail_dir=0.0)["nail_distance"]  # the nail slides straight towards its goal
    measures = _set(sim, nail_dir=start - distance)
    assert measures["nail_distance"] == pytest.approx(distance, abs=1e-9)
    assert DP3.goal("hammer", measures) is goal and GYM.goal("hammer", measures) is goal


def _pen_state(sim, similarity: float, offset: float) -> dict[str, float]:
    """The target turned onto the pen's resting axis, then the pen turned by arccos(similarity) about x and moved
    `offset` m along x."""
    env, model, data = sim.env, sim.env.model, sim.env.data
    model.body_quat[env.target_obj_body_id] = (1.0, 0.0, 0.0, 0.0)
    measures = _set(sim, OBJTx=0.0, OBJTy=0.0, OBJTz=0.0, OBJRx=0.0, OBJRy=0.0, OBJRz=0.0)
    target = (data.site_xpos[env.tar_t_site_id] - data.site_xpos[env.tar_b_site_id]) / env.tar_length
    pen = (data.site_xpos[env.obj_t_site_id] - data.site_xpos[env.obj_b_site_id]) / env.pen_length
    turn = np.array([1.0 + target @ pen, *np.cross(target, pen)])
    model.body_quat[env.target_obj_body_id] = turn / np.linalg.norm(turn)
    measures = _set(sim, OBJRx=float(np.arccos(similarity)), OBJTx=offset)
    assert measures["orientation"] == pytest.approx(similarity, abs=1e-9)
    assert measures["pen_distance"] == pytest.approx(abs(offset), abs=1e-9)
    return measures


@pytest.mark.slow
@pytest.mark.parametrize(
    ("similarity", "offset", "dp3", "gym"),
    [
        (0.95 + 1e-5, 0.0, True, True),
        (0.95 - 1e-5, 0.0, False, False),  # both: orientation similarity > 0.95
        (0.99, 0.075 - 1e-5, True, True),
        (0.99, 0.075 + 1e-5, True, False),  # DP3 has no position test; gymnasium-robotics: within 0.075 m
    ],
)
def test_pen_thresholds(sims, similarity, offset, dp3, gym):
    measures = _pen_state(sims["pen"], similarity, offset)
    assert (DP3.goal("pen", measures), GYM.goal("pen", measures)) == (dp3, gym)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["door", "hammer", "pen"])
def test_the_gymnasium_rule_is_gymnasium_robotics_own_test(task):
    """On every simulator step of an expert episode the rule's test equals the simulator's `success`: the measures
    are the ones gymnasium-robotics computes."""
    env = AdroitPointCloudEnv(task, n_points=64, image_size=32)
    try:
        env.reset(seed=3)
        sim, expert = env._sim, env.make_expert()
        obs, _ = sim.env.reset(seed=7)
        seen = set()
        for _ in range(2 * env.row.episode_length):
            obs, _, _, _, info = sim.env.step(np.clip(expert.get_action(obs), -1, 1))
            assert GYM.goal(task, sim.goal_measures()) == bool(info["success"])
            seen.add(bool(info["success"]))
        assert seen == {False, True}  # both outcomes met: the comparison can fail
    finally:
        env.close()


def _scored_episode(rule: str, open_before: set[int], steps: int = 3) -> dict:
    """A 3-step door episode, the door set wide open (1.5 rad, at rest) before the env steps in `open_before`."""
    env = AdroitPointCloudEnv("door", n_points=64, image_size=32, episode_length=steps, success_rule=rule)
    try:
        env.reset(seed=0)
        infos = []
        for t in range(steps):
            if t in open_before:
                data = env._sim.env.data
                data.qpos[env._sim.env.door_hinge_addrs] = 1.5
                data.qvel[:] = 0.0
            infos.append(env.step(np.zeros(28))[4])
        return infos
    finally:
        env.close()


@pytest.mark.slow
def test_episodes_are_scored_over_the_rules_final_steps():
    # Open on the last two steps: a success under both rules.
    infos = _scored_episode("dp3", {1, 2})
    assert [i["goal_achieved"] for i in infos] == [False, True, True]
    assert [i["is_success"] for i in infos] == [False, False, True] and infos[-1]["final_goal_fraction"] == 1.0
    # Open on the last step only: DP3 scores half an episode (reported), LeRobot's boolean is a failure; the
    # final step alone (gymnasium rule) is a success.
    infos = _scored_episode("dp3", {2})
    assert infos[-1]["goal_achieved"] and not infos[-1]["is_success"] and infos[-1]["final_goal_fraction"] == 0.5
    infos = _scored_episode("gymnasium", {2})
    assert infos[-1]["is_success"] and infos[-1]["final_goal_fraction"] == 1.0
    # A door held at 1.37 rad (above gymnasium-robotics' 1.35, below DP3's 1.4) is no goal under DP3's rule.
    env = AdroitPointCloudEnv("door", n_points=64, image_size=32, episode_length=2, success_rule="dp3")
    try:
        env.reset(seed=0)
        env._sim.env.data.qpos[env._sim.env.door_hinge_addrs] = 1.37
        env._sim.env.data.qvel[:] = 0.0
        infos = [env.step(np.zeros(28))[4] for _ in range(2)]
        assert not any(i["goal_achieved"] for i in infos) and not infos[-1]["is_success"]
    finally:
        env.close()
