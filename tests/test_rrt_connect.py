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
    obs = planner.obstacles(m)
    q = dense(res.path)
    assert not planner.collides(q, obs).any()
    # the straight line is blocked, so the path must detour
    assert planner.collides(dense(np.stack([START, GOAL])), obs).any()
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
        assert not res.success and res.reason == "goal_in_collision" and res.path is None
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
    mean = planner.obstacles(m).mean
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


# --------------------------------------------------------------------------------------------------
# The paper's baseline (rrt_connect): perceived goal, the whole path planned, re-planning, honest failure
# --------------------------------------------------------------------------------------------------
from pushavoid_trl.planners.rrt_connect import REASONS, GraspRRTPolicy, RRTConfig  # noqa: E402
from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS  # noqa: E402

FRUIT_AT = np.array([0.4, 0.05, 0.02])
BIN_AT = np.array([-0.3, 0.4, 0.2])


def toy_ik(tcp, wrist):
    tcp = np.asarray(tcp, float).reshape(-1, 3)
    return np.concatenate([tcp, np.full((len(tcp), 1), wrist)], 1)


def fruit_cluster(centre, r=0.03, n=12):
    """n fruit-class Gaussians on the camera-facing cap of a sphere around ``centre``."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.asarray(centre) + np.stack([-r * np.ones(n) * 0.6, r * 0.8 * np.cos(ang), r * 0.8 * np.sin(ang)], 1)


def scene_map(obstacles, fruit=FRUIT_AT, sigma=0.005):
    """A map with flexible obstacles and the target fruit's own Gaussians (which must not count)."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 3)
    f = fruit_cluster(fruit) if fruit is not None else np.zeros((0, 3))
    m = gmap(np.concatenate([obstacles, f]), sigma=sigma)
    if len(f):
        m["sem"][len(obstacles):len(obstacles) + len(f)] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    return m


class PerceivingToyEnv(PointRobotEnv):
    """PointRobotEnv whose observation carries ``proprio`` with the map's fruit estimate, like ProprioState.
    The gripper stops at 0.4 closure when it closes at the fruit (it holds it), else closes fully."""

    def __init__(self, q0, m, fruit_est=FRUIT_AT, maps_at=None):
        super().__init__(q0, m)
        self.fruit_est, self.maps_at, self.t = fruit_est, dict(maps_at or {}), 0

    def obs(self):
        td = super().obs()
        p = torch.zeros(PROPRIO_DIM)
        if self.fruit_est is not None:
            p[PROPRIO_SLOTS["fruit_pos"]] = torch.as_tensor(self.fruit_est, dtype=torch.float32)
            p[PROPRIO_SLOTS["fruit_visible"]] = 1.0
        td["proprio"] = p
        td["is_init"] = torch.tensor([self.t == 0])
        return td

    def step(self, a):
        self.t += 1
        self.m = self.maps_at.get(self.t, self.m)
        if a == CLOSE and self.fruit_est is not None and np.linalg.norm(self.q[:3].numpy() - self.fruit_est) < 0.03:
            self.grip = min(0.4, self.grip + 0.5)
        else:
            super().step(a)


def grasp_policy(**kw):
    base = dict(obstacle_model="ellipsoid", k_sigma=2.0, clearance_m=0.0, max_checks_per_plan=4000,
                plan_cost_s=0.5, observe_max_steps=20)
    cfg = RRTConfig(**{**base, **kw})
    planner = RRTConnectPlanner(point_capsules, LOWER, UPPER, k_sigma=cfg.k_sigma, obstacle_model="ellipsoid",
                                clearance=cfg.clearance_m, max_checks=cfg.max_checks_per_plan, fixed_wrist=True,
                                time_limit_s=5.0)
    return GraspRRTPolicy(planner, fk, toy_ik, BIN_AT, config=cfg, seed=11, output="index")


def run_grasp(policy, env, max_steps=600):
    log = []
    for _ in range(max_steps):
        td = policy(env.obs())
        log.append(dict(pos=env.q[:3].numpy().copy(), a=int(td["action"]), t=float(td["planner", "time_s"]),
                        stage=policy.stage, failed=bool(td["planner", "failed"]), n=int(td["planner", "n_plans"]),
                        reason=REASONS[int(td["planner", "reason"])]))
        if bool(td["planner", "done"]):
            break
        env.step(log[-1]["a"])
    return log


def test_grasp_planner_succeeds_on_an_open_scene():
    """A blob between the start and the fruit: the whole path to the grasp pose is planned around it, the
    gripper closes at the fruit, retreats along the path and places at the bin."""
    env = PerceivingToyEnv(START, scene_map(blob(centre=(0.0, 0.0, 0.0), half=0.09)))
    pol = grasp_policy(clearance_m=0.01)  # the primitives track the path to about half a 1 cm step
    log = run_grasp(pol, env)
    assert log[-1]["stage"] == "done" and not any(s["failed"] for s in log) and log[-1]["reason"] == ""
    assert log[-1]["n"] == 1 and pol.plans[0].success
    first_close = [s["a"] for s in log].index(CLOSE)
    assert np.linalg.norm(log[first_close]["pos"] - FRUIT_AT) < 0.03  # closed at the fruit
    assert np.linalg.norm(env.q[:3].numpy() - BIN_AT) <= 0.01 and env.grip == 0.0  # released at the bin
    # the approach, up to the close, kept clear of the obstacles (the fruit's own Gaussians are the target)
    exact = RRTConnectPlanner(point_capsules, LOWER, UPPER, k_sigma=2.0, obstacle_model="ellipsoid")
    obs = exact.obstacles(gmap(blob(centre=(0.0, 0.0, 0.0), half=0.09), sigma=0.005))
    q = torch.as_tensor(np.stack([np.append(s["pos"], 0.0) for s in log[:first_close]]))
    assert not exact.collides(q, obs).any()


def test_grasp_planner_fails_cleanly_when_the_goal_is_enclosed():
    """A closed shell of Gaussians around the fruit: no collision-free path exists. The planner spends its
    (deterministic) check budget, the episode fails with reason no_path on the first step, and ends."""
    g = np.random.default_rng(0).normal(size=(800, 3))
    shell = FRUIT_AT + 0.14 * g / np.linalg.norm(g, axis=1, keepdims=True)  # gaps < the stub's envelope
    env = PerceivingToyEnv(START, scene_map(shell))
    pol = grasp_policy()
    log = run_grasp(pol, env)
    assert len(log) == 1 and log[0]["failed"] and log[0]["reason"] == "no_path" and log[0]["a"] == OPEN
    res = pol.plans[0]
    assert not res.success and res.path is None and res.n_checks >= 4000 and log[0]["t"] == 0.5
    # a Gaussian on the grasp pose itself: refused before searching, with its own reason
    pol = grasp_policy()
    log = run_grasp(pol, PerceivingToyEnv(START, scene_map([FRUIT_AT + [0.0, 0.0, 0.01]], fruit=None),
                                          fruit_est=FRUIT_AT))
    assert log[-1]["reason"] in ("not_localized",)  # no fruit Gaussians: the estimate alone is not enough
    pol = grasp_policy(grasp_standoffs=(0.0,))
    m = scene_map([FRUIT_AT + [0.0, 0.0, 0.04]])  # a leaf on the fruit: only the fruit's own Gaussians are exempt
    log = run_grasp(pol, PerceivingToyEnv(START, m))
    assert log[-1]["reason"] == "goal_in_collision" and pol.plans[0].n_checks == 2


def test_fruit_never_in_the_map_fails_as_not_localized():
    env = PerceivingToyEnv(START, gmap(blob()), fruit_est=None)
    log = run_grasp(grasp_policy(observe_max_steps=12), env)
    assert log[-1]["reason"] == "not_localized" and log[-1]["n"] == 0 and all(s["t"] == 0 for s in log)
    assert 1 < len(log) <= 13  # it looked around first (the toy's map never shows a fruit)


BASE = blob(centre=(0.0, 0.0, -0.05), half=0.09)


def revealed_on_the_path() -> dict:
    """Maps for PerceivingToyEnv: at step 5 an obstacle appears across the middle of the path the policy first
    planned (it was occluded). Deterministic: the first plan is the same for the same seed and check budget."""
    pol = grasp_policy()
    pol(PerceivingToyEnv(START, scene_map(BASE)).obs())
    mid = pol.path[len(pol.path) // 2] if len(pol.path) > 2 else 0.5 * (pol.path[0] + pol.path[-1])
    return {5: scene_map(np.concatenate([BASE, blob(centre=mid[:3], half=0.03)]))}


def test_replans_when_the_map_changes_under_the_path_within_its_budget():
    maps = revealed_on_the_path()
    pol = grasp_policy(replan_budget=3)
    log = run_grasp(pol, PerceivingToyEnv(START, scene_map(BASE), maps_at=maps))
    assert log[-1]["stage"] == "done" and log[-1]["n"] == 2 and all(r.success for r in pol.plans)
    assert [s["t"] for s in log if s["t"] > 0] == [0.5, 0.5]  # each plan charged once, on its step
    assert next(i for i, s in enumerate(log) if s["n"] == 2) == 5  # re-planned as soon as the map changed
    # with a budget of one plan, the same change fails the episode, honestly
    log = run_grasp(grasp_policy(replan_budget=1), PerceivingToyEnv(START, scene_map(BASE), maps_at=maps))
    assert log[-1]["failed"] and log[-1]["reason"] == "replan_budget" and log[-1]["n"] == 1 and len(log) == 6


def test_time_budget_caps_the_planning_charged_to_an_episode():
    env = PerceivingToyEnv(START, scene_map(BASE), maps_at=revealed_on_the_path())
    log = run_grasp(grasp_policy(plan_cost_s=2.0, time_budget_s=3.0), env)
    assert log[-1]["reason"] == "time_budget" and sum(s["t"] for s in log) == 2.0 and log[-1]["n"] == 1


def test_fixed_time_charge_is_deterministic_and_wall_charge_measures():
    def once(**kw):
        pol = grasp_policy(**kw)
        log = run_grasp(pol, PerceivingToyEnv(START, scene_map(blob(centre=(0.0, 0.0, 0.0), half=0.09))))
        return pol, log
    (p1, a), (p2, b) = once(plan_cost_s=0.7), once(plan_cost_s=0.7)
    assert [s["t"] for s in a] == [s["t"] for s in b] and sum(s["t"] for s in a) == pytest.approx(0.7 * p1.n_plans)
    assert np.array_equal(p1.plans[0].path, p2.plans[0].path) and [s["a"] for s in a] == [s["a"] for s in b]
    pw, w = once(time_charge="wall", wall_scale=3.0)
    assert sum(s["t"] for s in w) == pytest.approx(3.0 * sum(r.planning_s for r in pw.plans), rel=1e-5)
    assert sum(s["t"] for s in w) > 0


def test_planner_config_errors_name_the_key():
    with pytest.raises(KeyError, match="replan_budgt"):
        RRTConfig.from_mapping({"replan_budgt": 3})
    with pytest.raises(ValueError, match="time_charge"):
        RRTConfig(time_charge="cpu")
    with pytest.raises(ValueError, match="obstacle_model"):
        RRTConnectPlanner(point_capsules, LOWER, UPPER, obstacle_model="box")


def test_perceived_goal_is_within_1cm_of_the_true_fruit_without_noise():
    """The real pipeline, segmentation noise off: the goal rrt_connect plans to (ProprioState's fruit-centre
    estimate, read from ``proprio``) lies within 1 cm of the simulator's fruit, which the policy never reads."""
    pytest.importorskip("mujoco")
    from pushavoid_trl.evaluation.runner import paired_seed
    from pushavoid_trl.evaluation.methods import load_policy, make_method_env
    from pushavoid_trl.perception.segmenter import SegmenterNoise

    torch.set_num_threads(1)
    for scenario in ("single_flexible", "rigid"):
        env = make_method_env("rrt_connect", scenario, paired_seed(0, scenario, 0), noise=SegmenterNoise.off())
        try:
            pol = load_policy("rrt_connect", env=env, checkpoint=None, seed=0)
            td = env.reset()
            for _ in range(30):
                td = pol(td)
                if pol.fruit is not None or bool(td["planner", "done"]):
                    break
                td = env.step(td)["next"]
            assert pol.fruit is not None, f"{scenario}: the fruit never entered the map"
            true = np.asarray(env.base_env.task.scene.fruit)
            assert np.linalg.norm(pol.fruit - true) < 0.01, (scenario, pol.fruit, true)
        finally:
            env.close()
