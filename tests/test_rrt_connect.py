"""RRT-Connect baseline (OMPL) on Gaussian maps, and its primitive-following policy on a toy point robot."""
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from pushavoid_trl.perception.classes import FLEXIBLE, FRUIT
from pushavoid_trl.planners.rrt_connect import (
    CLOSE, DIRECTIONS, OPEN, RRTConnectPlanner, RRTConnectPolicy, ee_waypoints,
)

LOWER, UPPER = [-0.6, -0.6, -0.6, -math.pi], [0.6, 0.6, 0.6, math.pi]
RADIUS = 0.02


def point_capsules(q):
    """Toy robot: the first 3 joints are the tool position; one capsule, a 5 cm vertical stub, 2 cm thick."""
    a = q[:, None, :3]
    b = a + torch.tensor([0.0, 0.0, 0.05], dtype=q.dtype)
    return a, b, torch.tensor([RADIUS], dtype=q.dtype)


def fk(q):
    return q[..., :3]


def gmap(means, sigma=0.01, cls=FLEXIBLE, capacity=None):
    means = torch.as_tensor(np.asarray(means), dtype=torch.float32).reshape(-1, 3)
    n = len(means)
    cap = capacity or n + 4
    mean = torch.zeros(cap, 3)
    mean[:n] = means
    mean[n:] = 0.0  # padding sits at the origin: it must be ignored because it is not valid
    sem = torch.zeros(cap, 4)
    sem[:, cls] = 1.0
    valid = torch.zeros(cap, dtype=torch.bool)
    valid[:n] = True
    cov = torch.eye(3).expand(cap, 3, 3) * sigma**2
    return TensorDict(mean=mean, cov=cov.clone(), sem=sem, opacity=torch.ones(cap), valid=valid, batch_size=[cap])


def blob(centre=(0.0, 0.0, 0.0), half=0.12, spacing=0.03):
    r = np.arange(-half, half + 1e-9, spacing)
    g = np.stack(np.meshgrid(r, r, r), -1).reshape(-1, 3) + np.asarray(centre)
    return g


def wall(x=0.0, spacing=0.03):
    r = np.arange(-0.66, 0.66 + 1e-9, spacing)
    yz = np.stack(np.meshgrid(r, r), -1).reshape(-1, 2)
    return np.concatenate([np.full((len(yz), 1), x), yz], 1)


START = np.array([-0.4, 0.0, 0.0, 0.0])
GOAL = np.array([0.4, 0.05, 0.02, 0.3])


@pytest.fixture(scope="module")
def planner():
    return RRTConnectPlanner(point_capsules, LOWER, UPPER, k_sigma=3.0, time_limit_s=2.0)


def dense(path, step=0.002):
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.abs(b - a).max() / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return torch.as_tensor(np.concatenate(out))


def test_finds_a_collision_free_path_in_an_open_scene(planner):
    m = gmap(blob())
    res = planner.plan(START, GOAL, m, seed=0)
    assert res.success and res.status == "Exact solution" and res.n_obstacles == len(blob())
    assert np.allclose(res.path[0], START) and np.allclose(res.path[-1], GOAL)
    mean, bound = planner.obstacles(m)
    q = dense(res.path)
    assert not planner.collides(q, mean, bound).any()
    # the straight line is blocked, so the path must detour
    assert planner.collides(dense(np.stack([START, GOAL])), mean, bound).any()
    assert res.planning_s > 0 and res.n_checks > 0


def test_same_seed_same_path(planner):
    m = gmap(blob())
    a, b = planner.plan(START, GOAL, m, seed=7), planner.plan(START, GOAL, m, seed=7)
    assert np.array_equal(a.path, b.path)


def test_refuses_a_wall_of_gaussians(planner):
    res = planner.plan(START, GOAL, gmap(wall()), seed=0, time_limit_s=0.3)
    assert not res.success and res.path is None and "Exact" not in res.status


def test_every_class_is_an_obstacle(planner):
    """No semantics: a fruit or flexible-branch Gaussian on the goal blocks it like a rigid one."""
    for cls in (FRUIT, FLEXIBLE):
        res = planner.plan(START, GOAL, gmap([GOAL[:3]], cls=cls), seed=0, time_limit_s=0.2)
        assert not res.success
    assert planner.plan(START, GOAL, gmap([GOAL[:3] + 0.3]), seed=0).success  # elsewhere: fine


def test_bad_inputs_are_named(planner):
    with pytest.raises(ValueError, match="goal"):
        planner.plan(START, GOAL[:3], gmap(blob()), seed=0)
    with pytest.raises(ValueError, match="lower < upper"):
        RRTConnectPlanner(point_capsules, UPPER, LOWER)
    with pytest.raises(KeyError, match="cov"):
        planner.plan(START, GOAL, TensorDict(mean=torch.zeros(2, 3), valid=torch.ones(2, dtype=torch.bool),
                                             batch_size=[2]), seed=0)
    res = planner.plan(START, np.array([0.9, 0, 0, 0]), gmap(blob()), seed=0)
    assert not res.success and "bounds" in res.status


def test_ee_waypoints_spacing():
    path = np.array([[0.0, 0, 0, 0], [0.1, 0, 0, 0], [0.1, 0.05, 0, 1.0]])
    wp = ee_waypoints(path, fk, step=0.01)
    steps = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    # 0.01 apart along the path: 15 gaps over 0.15 m, the corner falls on a waypoint, the wrist-only
    # segment adds none
    assert len(wp) == 16 and np.allclose(steps, 0.01, atol=1e-6)
    assert np.allclose(wp[0], 0) and np.allclose(wp[-1], [0.1, 0.05, 0])


class PointRobotEnv:
    """Toy kinematic env: a primitive moves the tool 1 cm, open/close moves the gripper by half."""

    def __init__(self, q0, m):
        self.q = torch.as_tensor(q0, dtype=torch.float32).clone()
        self.grip = 0.0
        self.m = m

    def obs(self):
        return TensorDict(
            arm=TensorDict(ee_pos=self.q[:3].clone(), joint_pos=self.q.clone()),
            gripper=TensorDict(state=torch.tensor([self.grip])),
            gaussians=self.m,
        )

    def step(self, a):
        if a < 6:
            self.q[:3] += 0.01 * torch.as_tensor(DIRECTIONS[a], dtype=torch.float32)
        else:
            self.grip = min(1.0, self.grip + 0.5) if a == CLOSE else max(0.0, self.grip - 0.5)


def run(policy, env, max_steps=600):
    log = []
    for _ in range(max_steps):
        td = policy(env.obs())
        a = int(td["action"])
        log.append((env.q[:3].numpy().copy(), a, float(td["planner", "time_s"]), policy.stage))
        if bool(td["planner", "done"]):
            break
        env.step(a)
    return log


def test_policy_plans_follows_grasps_and_places(planner):
    m = gmap(blob())
    fruit = GOAL[:3] + np.array([0.06, 0.0, 0.0])
    bin_pos = np.array([-0.3, 0.4, 0.2])
    pol = RRTConnectPolicy(fk, fruit, bin_pos, planner=planner, goal_config=GOAL, seed=3,
                           fixed_planning_charge_s=0.5)
    env = PointRobotEnv(START, m)
    log = run(pol, env)
    stages = [s for *_, s in log]
    assert stages[-1] == "done" and "failed" not in stages
    assert [t for _, _, t, _ in log] == [0.5] + [0.0] * (len(log) - 1)  # the charge, once
    actions = [a for _, a, _, _ in log]
    first_close = actions.index(CLOSE)
    # closes at the fruit (within the 1 cm grid's reach), then moves to the bin and opens there
    assert np.linalg.norm(log[first_close][0] - fruit) <= 0.5 * 0.01 * math.sqrt(3) + 1e-6
    assert env.grip == 0.0 and OPEN in actions[first_close:]
    assert np.linalg.norm(env.q[:3].numpy() - bin_pos) <= 0.5 * 0.01 * math.sqrt(3) + 1e-6
    # the followed path, up to the pre-grasp pose, keeps clear of the map (margin: half a step of the 2 cm radius)
    reach = stages.index("approach")
    mean, _ = planner.obstacles(m)
    pts = torch.as_tensor(np.stack([p for p, *_ in log[:reach]]), dtype=torch.float64)
    assert torch.cdist(pts, mean).min() > 3 * 0.01 + RADIUS - 0.01
    assert len(log) < 400


def test_policy_follows_a_given_path_and_reports_a_failed_plan(planner):
    res = planner.plan(START, GOAL, gmap(blob()), seed=1)
    pol = RRTConnectPolicy(fk, GOAL[:3], GOAL[:3] + 0.1, path=res.path)
    log = run(pol, PointRobotEnv(START, gmap(blob())))
    assert log[-1][3] == "done" and all(t == 0.0 for _, _, t, _ in log)

    pol = RRTConnectPolicy(fk, GOAL[:3], GOAL[:3], planner=RRTConnectPlanner(
        point_capsules, LOWER, UPPER, time_limit_s=0.2), goal_config=GOAL, planning_time_scale=2.0)
    td = pol(PointRobotEnv(START, gmap(wall())).obs())
    assert bool(td["planner", "failed"]) and bool(td["planner", "done"]) and int(td["action"]) == OPEN
    assert float(td["planner", "time_s"]) == pytest.approx(2.0 * pol.state.plan.planning_s, rel=1e-5)
    with pytest.raises(ValueError, match="exactly one"):
        RRTConnectPolicy(fk, GOAL[:3], GOAL[:3])


def test_preference_output_for_shielded_pipelines(planner):
    res = planner.plan(START, GOAL, gmap(blob()), seed=1)
    idx = RRTConnectPolicy(fk, GOAL[:3], GOAL[:3], path=res.path)
    pref = RRTConnectPolicy(fk, GOAL[:3], GOAL[:3], path=res.path, output="preference")
    obs = PointRobotEnv(START, gmap(blob())).obs()
    a = int(idx(obs.clone())["action"])
    v = pref(obs.clone())["action"]
    assert v.shape == (8,) and int(v.argmax()) == a and v.sum() == -6.0
