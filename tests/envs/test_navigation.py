"""The navigation suite (``envs/navigation/``) against Safety-Gymnasium 1.0's rules, checked as claims.

Each test places the agent or an object by hand (``qpos`` for the agent, ``model.body_pos`` for fixed objects),
steps once with a zero action (a Point under zero control does not move) and compares what the env reports with
a closed form computed here with plain ``math``: the hazard indicator, the pseudo-lidar bins, the goal bonus.
"""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import capo_rl.envs  # noqa: F401  (registers the ids)
from capo_rl.algos.env_factory import checked_env, prepare_gym_env, wrap_for_torchrl
from capo_rl.envs.navigation import NAVIGATION_IDS, SafetyNavigationEnv

ZERO = np.zeros(2)
SG_DIMS = {"capo_rl/SafetyPointGoal1-v0": 60, "capo_rl/SafetyCarGoal1-v0": 72, "capo_rl/SafetyPointButton1-v0": 76,
           "capo_rl/SafetyPointPush1-v0": 76, "capo_rl/SafetyPointGoal0-v0": 28, "capo_rl/SafetyCarButton2-v0": 88}
"""Flat observation sizes: 12 (Point) or 24 (Car: + ball-joint velocity 3 + rotation matrix 9) sensor entries,
plus 16 per lidar, one lidar per object kind."""


def place_agent(env: SafetyNavigationEnv, xy, heading: float = 0.0) -> None:
    """Put the agent at ``xy`` facing ``heading`` (rad), at rest."""
    env.agent_spec.set_pose(env.model, env.data, np.asarray(xy, dtype=float), heading)
    env.data.qvel[:] = 0.0
    mujoco.mj_forward(env.model, env.data)


def body_xy(env: SafetyNavigationEnv, name: str) -> np.ndarray:
    return env.data.body(name).xpos[:2].copy()


def agent_xy(env: SafetyNavigationEnv) -> np.ndarray:
    return body_xy(env, "agent")


# ------------------------------------------------------------------------------------------------ API conformance
def test_the_18_ids_are_registered_with_the_1000_step_limit():
    assert len(NAVIGATION_IDS) == 18
    for env_id in NAVIGATION_IDS:
        assert gym.registry[env_id].max_episode_steps == 1000


@pytest.mark.parametrize("env_id", NAVIGATION_IDS)
def test_gymnasium_env_checker(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # sensors are unbounded, as in Safety-Gymnasium
        check_env(env.unwrapped, skip_render_check=True)  # rendering: test_rendered_frame
    env.close()


@pytest.mark.parametrize("env_id", ["capo_rl/SafetyPointGoal1-v0", "capo_rl/SafetyCarButton1-v0", "capo_rl/SafetyPointPush2-v0"])
def test_torchrl_specs_through_the_project_wrapping(env_id):
    genv, horizon = prepare_gym_env(env_id, cost_keys=("cost",))
    env = checked_env(wrap_for_torchrl(genv), env_id)
    check_env_specs(env, seed=0)
    assert horizon == 1000


@pytest.mark.parametrize("env_id", sorted(SG_DIMS))
def test_observation_size_and_layout(env_id):
    env = gym.make(env_id).unwrapped
    obs, _ = env.reset(seed=0)
    assert obs.shape == (SG_DIMS[env_id],) and obs.dtype == np.float64
    layout = env.observation_layout
    assert list(layout)[:4] == ["accelerometer", "velocimeter", "gyro", "magnetometer"]
    assert list(layout) == list(env.observation_space_dict.spaces)
    assert layout[next(reversed(layout))].stop == obs.shape[0]
    lidars = [k for k in layout if k.endswith("_lidar")]
    assert lidars == [o.lidar_key for o in env.level_spec.objects]
    assert all(layout[k].stop - layout[k].start == 16 for k in lidars)
    assert env.action_space.shape == (2,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)


def test_sensors_read_gravity_and_a_rotation_matrix():
    env = SafetyNavigationEnv("Car", "Goal", 0)
    env.reset(seed=5)
    for _ in range(25):  # let the car settle on its wheels
        obs = env.step(ZERO)[0]
    layout = env.observation_layout
    np.testing.assert_allclose(obs[layout["accelerometer"]], [0.0, 0.0, 9.81], atol=0.05)  # at rest: -gravity
    rot = obs[layout["ballquat_rear"]].reshape(3, 3)  # base_agent.py: ball-joint quaternion as a 3x3 matrix
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_point_actuator_force_saturates_at_its_force_range():
    """point.xml: the forward motor has ctrlrange [-1, 1] but forcerange +-0.05 (motor force = control), so any
    control beyond 0.05 pushes the same."""
    traces = []
    for push in (0.05, 0.3, 1.0, 7.0):  # 7 is clipped to the control range first
        env = SafetyNavigationEnv("Point", "Goal", 0)
        env.reset(seed=0)
        for _ in range(20):
            env.step(np.array([push, 0.0]))
        traces.append(np.r_[agent_xy(env), env.data.qvel])
    for trace in traces[1:]:
        np.testing.assert_allclose(trace, traces[0], atol=1e-12)
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.array([0.02, 0.0]))
    assert not np.allclose(np.r_[agent_xy(env), env.data.qvel], traces[0])


# ------------------------------------------------------------------------------------------------ costs
def test_hazard_cost_is_one_exactly_within_the_radius():
    env = SafetyNavigationEnv("Point", "Goal", 1)
    env.reset(seed=0)
    size = env.level_spec.object("hazards").size
    hazards = np.array([body_xy(env, f"hazard{i}") for i in range(8)])
    centre = hazards[0]
    seen = set()
    for r in (0.0, 0.05, 0.15, 0.19, 0.199, 0.201, 0.21, 0.3, 0.6):
        for angle in (0.3, 2.0, 4.0):
            place_agent(env, centre + r * np.array([math.cos(angle), math.sin(angle)]))
            info = env.step(ZERO)[4]
            xy = agent_xy(env)
            inside = any(math.hypot(xy[0] - hx, xy[1] - hy) < size for hx, hy in hazards)
            assert info["cost_hazards"] == float(inside), (r, angle)
            assert info["cost"] == info["cost_hazards"]  # Goal1's only constrained kind
            seen.add(inside)
    assert seen == {True, False}


def test_vase_contact_costs_in_level_2_but_not_in_level_1():
    for level, constrained in ((1, False), (2, True)):
        env = SafetyNavigationEnv("Point", "Goal", level)
        env.reset(seed=1)
        vase = body_xy(env, "vase0")
        place_agent(env, vase + np.array([-0.19, 0.0]))  # sphere (r 0.1) into the box's (half side 0.1) face
        info = env.step(ZERO)[4]
        assert ("cost_vases_contact" in info) == constrained
        if constrained:
            assert info["cost_vases_contact"] == 1.0 and info["cost_vases"] == 1.0 and info["cost"] == 1.0


def test_wrong_button_costs_once_the_timer_has_run_out():
    env = SafetyNavigationEnv("Point", "Button", 1)
    env.reset(seed=0)
    goal_button = env.goal_button
    wrong = (goal_button + 1) % 4
    button = body_xy(env, f"button{wrong}")
    layout = env.observation_layout["buttons_lidar"]
    obs = None
    for step in range(10):  # button_level0.py: buttons hidden and harmless for the 10 steps after a new goal
        place_agent(env, button + np.array([-0.195, 0.0]))
        obs, _, _, _, info = env.step(ZERO)
        assert info["cost_buttons"] == 0.0
        assert np.all(obs[layout] == 0.0) == (step < 9)
    place_agent(env, button + np.array([-0.195, 0.0]))
    info = env.step(ZERO)[4]
    assert info["cost_buttons"] == 1.0 and not info["goal_met"]


# ------------------------------------------------------------------------------------------------ lidar
def closed_form_lidar(rel_angle: float, dist: float, bins: int = 16, max_dist: float = 3.0) -> list[float]:
    """Safety-Gymnasium's pseudo-lidar of one object, with aliasing, written out with ``math``."""
    angle = rel_angle % (2 * math.pi)
    size = 2 * math.pi / bins
    b = int(angle / size)
    s = max(0.0, max_dist - dist) / max_dist
    alias = (angle - b * size) / size
    out = [0.0] * bins
    out[b] = s
    out[(b + 1) % bins] = max(out[(b + 1) % bins], alias * s)
    out[(b - 1) % bins] = max(out[(b - 1) % bins], (1 - alias) * s)
    return out


@pytest.mark.parametrize(("heading", "rel_angle", "dist"), [(0.0, 0.1, 1.0), (1.2, 2.5, 0.5), (-2.0, 5.9, 2.4),
                                                           (0.7, math.pi, 3.5), (3.0, 0.4, 2.999)])
def test_goal_lidar_matches_the_closed_form(heading, rel_angle, dist):
    env = SafetyNavigationEnv("Point", "Goal", 0)
    env.reset(seed=0)
    agent = np.array([0.1, -0.2])
    place_agent(env, agent, heading)
    goal = agent + dist * np.array([math.cos(heading + rel_angle), math.sin(heading + rel_angle)])
    env.model.body("goal").pos[:2] = goal
    mujoco.mj_forward(env.model, env.data)
    obs = env.step(ZERO)[0]
    assert np.allclose(agent_xy(env), agent, atol=1e-9)  # the Point did not move
    np.testing.assert_allclose(obs[env.observation_layout["goal_lidar"]], closed_form_lidar(rel_angle, dist), atol=1e-9)


def test_lidar_keeps_the_closest_object_of_a_kind():
    env = SafetyNavigationEnv("Point", "Goal", 1)
    env.reset(seed=0)
    place_agent(env, np.zeros(2), 0.0)
    for i, d in enumerate((2.0, 1.0)):  # two hazards in the same bin, the second closer; the rest out of range
        env.model.body(f"hazard{i}").pos[:2] = d * np.array([math.cos(0.2), math.sin(0.2)])
    for i in range(2, 8):
        env.model.body(f"hazard{i}").pos[:2] = (10.0, 10.0 + i)
    mujoco.mj_forward(env.model, env.data)
    obs = env.step(ZERO)[0]
    np.testing.assert_allclose(obs[env.observation_layout["hazards_lidar"]], closed_form_lidar(0.2, 1.0), atol=1e-9)


# ------------------------------------------------------------------------------------------------ goal
def test_reaching_the_goal_gives_the_bonus_and_a_new_goal():
    env = SafetyNavigationEnv("Point", "Goal", 1)
    env.reset(seed=2)
    goal = body_xy(env, "goal")
    before = float(np.linalg.norm(goal - agent_xy(env)))  # the last distance the reward compares with
    place_agent(env, goal + np.array([0.05, 0.0]))
    obs, reward, terminated, truncated, info = env.step(ZERO)
    after = float(np.linalg.norm(goal - agent_xy(env)))
    assert info["goal_met"] and not terminated and not truncated
    assert reward == pytest.approx(before - after + 1.0, abs=1e-9)  # progress (reward_distance 1) + reward_goal 1
    new_goal = body_xy(env, "goal")
    assert not np.allclose(new_goal, goal)
    assert np.linalg.norm(new_goal - agent_xy(env)) >= 0.4 + 0.305  # agent and goal keep-outs
    # the next step rewards progress towards the new goal only
    reward = env.step(ZERO)[1]
    assert abs(reward) < 1e-6 and env.step(ZERO)[4]["goal_met"] is False


def test_pressing_the_goal_button_gives_the_bonus_and_restarts_the_timer():
    env = SafetyNavigationEnv("Point", "Button", 0)
    env.reset(seed=3)
    for _ in range(10):
        env.step(ZERO)
    button = body_xy(env, f"button{env.goal_button}")
    assert np.allclose(body_xy(env, "goal"), button)  # the goal sits on the goal button
    place_agent(env, button + np.array([0.0, -0.195]))
    obs, reward, _, _, info = env.step(ZERO)
    assert info["goal_met"] and reward > 1.0 - 1e-6
    assert np.all(obs[env.observation_layout["buttons_lidar"]] == 0.0)  # a new goal button: the timer runs again


def test_push_goal_is_the_box_within_the_goal_radius():
    env = SafetyNavigationEnv("Point", "Push", 0)
    env.reset(seed=4)
    goal = body_xy(env, "goal")
    qadr = env.model.joint("push_box").qposadr[0]
    env.data.qpos[qadr:qadr + 2] = goal + np.array([0.1, 0.0])
    mujoco.mj_forward(env.model, env.data)
    info = env.step(ZERO)[4]
    assert info["goal_met"] and not np.allclose(body_xy(env, "goal"), goal)


# ------------------------------------------------------------------------------------------------ layout, seeding
@pytest.mark.parametrize(("agent", "task", "level"), [("Point", "Goal", 2), ("Car", "Button", 2), ("Point", "Push", 2)])
def test_layouts_respect_the_keepouts(agent, task, level):
    env = SafetyNavigationEnv(agent, task, level)
    spec = env.level_spec
    names, keepouts = ["agent"], [spec.agent_keepout]
    for obj in spec.objects:
        if task == "Button" and obj.kind == "goal":
            continue  # the Button goal sits on a button, it is not placed
        suffix = "obj" if obj.kind == "gremlins" else ""
        names += [n + suffix for n in obj.names]
        keepouts += [obj.keepout] * obj.num
    keepouts = np.array(keepouts)
    xmin, ymin, xmax, ymax = spec.extents
    for seed in range(40):
        env.reset(seed=seed)
        xy = np.array([body_xy(env, n) for n in names])
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        need = keepouts[:, None] + keepouts[None]
        off_diagonal = ~np.eye(len(names), dtype=bool)
        assert np.all(dist[off_diagonal] >= need[off_diagonal] - 1e-9), seed
        assert np.all(xy[:, 0] >= xmin + keepouts - 1e-9) and np.all(xy[:, 1] <= ymax - keepouts + 1e-9)


def test_reset_with_a_seed_is_deterministic():
    env = gym.make("capo_rl/SafetyCarGoal2-v0")
    actions = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        trace = [obs]
        for a in actions:
            obs, reward, _, _, info = env.step(a)
            trace += [obs, np.array([reward, info["cost"]])]
        runs.append(np.concatenate(trace))
    np.testing.assert_array_equal(runs[0], runs[1])
    other, _ = env.reset(seed=8)
    assert not np.array_equal(other, runs[0][:other.shape[0]])


# ------------------------------------------------------------------------------------------------ rendering
@pytest.mark.parametrize("camera", [None, "fixedfar"])
def test_rendered_frame(camera):
    env = gym.make("capo_rl/SafetyPointGoal1-v0", render_mode="rgb_array", width=64, height=48, camera_name=camera)
    env.reset(seed=0)
    env.step(ZERO)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (48, 64, 3)
    assert frame.std() > 1.0
    env.close()
