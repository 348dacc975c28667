"""RRT-Connect baseline (OMPL 2.x) and its primitive-following policy.

The paper's geometric baseline "treats environmental elements as rigid obstacles, lacking semantic awareness
of flexibility" (section 3.3). So the validity checker treats EVERY valid Gaussian of the map as an obstacle,
whatever its class: fruit, flexible branch and rigid branch alike.

Planning is in the arm's joint space (yaw rad, lift m, reach m, wrist rad) from the current configuration to
the pre-grasp configuration. The simplified path is turned into end-effector waypoints 0.01 m apart (forward
kinematics) and followed with the 8 Cartesian primitives, then the policy approaches the fruit, closes, carries
it to the bin and opens, like the other methods.

Planning time is charged to the episode's clock: by default the measured wall time of solve + simplify
(``PlanResult.planning_s``), multiplied by ``planning_time_scale``; ``fixed_planning_charge_s`` replaces it by a
constant for bit-reproducible timings. The policy writes the charge into ``planner/time_s`` on the step it
planned (0 elsewhere), and ``evaluation.metrics.record_from_rollout`` adds it to the episode time.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from pushavoid_trl.gaussians.collision import gaussian_bounding_radii

CapsuleFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
FkFn = Callable[[torch.Tensor], torch.Tensor]

# The 6 Cartesian primitives of docs/interfaces.md, unit directions (+x, -x, +y, -y, +z, -z).
DIRECTIONS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
)
OPEN, CLOSE = 6, 7


# --------------------------------------------------------------------------------------------------
# Collision (private and small: the exact version lives in pushavoid_trl.gaussians.collision)
# --------------------------------------------------------------------------------------------------


def _capsules_hit_gaussians(
    a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor, mean: torch.Tensor, bound: torch.Tensor
) -> torch.Tensor:
    """Batched capsule-vs-sphere test: (B,C,3), (B,C,3), (C,), (N,3), (N,) -> (B,) bool, True = collides.

    Each Gaussian is replaced by the sphere around its k-sigma ellipsoid (``bound``), so the test is
    conservative (never misses a k-sigma contact) at the price of inflating flat Gaussians. This is the
    ``obstacle_model="sphere"`` of the ``rrt_connect_push`` baseline; ``"ellipsoid"`` uses the exact
    segment-to-ellipsoid test of :mod:`pushavoid_trl.gaussians.collision` (the shield's).
    """
    if mean.shape[0] == 0:
        return torch.zeros(a.shape[0], dtype=torch.bool)
    ab = b - a  # (B,C,3)
    am = mean[None, None] - a[:, :, None]  # (B,C,N,3)
    denom = (ab * ab).sum(-1, keepdim=True).clamp_min(1e-12)  # (B,C,1)
    t = ((am * ab[:, :, None]).sum(-1) / denom).clamp(0.0, 1.0)  # (B,C,N)
    closest = a[:, :, None] + t[..., None] * ab[:, :, None]
    dist = (closest - mean[None, None]).norm(dim=-1)  # (B,C,N)
    return (dist <= radius[None, :, None] + bound[None, None]).flatten(1).any(-1)


OBSTACLE_MODELS = ("sphere", "ellipsoid")


@dataclass
class Obstacles:
    """The obstacle set of one plan, precomputed once so a validity check is one tensor expression.

    ``model="sphere"``: ``bound`` (N,) bounding radii. ``model="ellipsoid"``: ``precision`` (C, N, 3, 3), the
    inverse of each covariance inflated by each capsule's radius (+ clearance), from
    :func:`pushavoid_trl.gaussians.collision.inflated_precision`; a capsule hits a Gaussian when the minimum
    of its quadratic form over the capsule's segment is below k^2 (the shield's test).
    """

    model: str
    mean: torch.Tensor  # (N, 3) float64
    k_sigma: float
    clearance: float
    bound: torch.Tensor | None = None
    precision: torch.Tensor | None = None
    radii: torch.Tensor | None = None  # (C,) the capsule radii the precision was built for

    def __len__(self) -> int:
        return int(self.mean.shape[0])

    def hit(self, a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor, chunk: int = 64) -> torch.Tensor:
        """(B,C,3), (B,C,3), (C,) -> (B,) bool: True where some capsule enters some obstacle."""
        a, b, radius = a.double(), b.double(), radius.double()
        if len(self) == 0:
            return torch.zeros(a.shape[0], dtype=torch.bool)
        if self.model == "sphere":
            return _capsules_hit_gaussians(a, b, radius + self.clearance, self.mean, self.bound)
        return torch.cat([h.flatten(1).any(-1) for h in self._pairs(a, b, radius, chunk)])

    def touched(self, a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the obstacles that some capsule of some of the B configurations enters (a diagnostic:
        which Gaussians block a goal). Ellipsoid model only."""
        if self.model != "ellipsoid":
            raise ValueError("touched() needs obstacle_model='ellipsoid'")
        if len(self) == 0:
            return torch.zeros(0, dtype=torch.bool)
        return torch.stack([h.any(0).any(0) for h in self._pairs(a.double(), b.double(), radius.double(), 64)]).any(0)

    def _pairs(self, a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor, chunk: int):
        """(chunk, C, N) bool hit tables, chunk by chunk: bounds the (chunk, C, N, 3) intermediates."""
        from pushavoid_trl.gaussians.collision import segment_min_quadratic

        if self.radii is not None and not torch.equal(self.radii, radius):
            raise ValueError(f"capsule radii {radius.tolist()} differ from those the obstacles were built for "
                             f"{self.radii.tolist()}")
        for i in range(0, a.shape[0], chunk):
            q, _ = segment_min_quadratic(a[i:i + chunk], b[i:i + chunk], self.mean, self.precision)
            yield q < self.k_sigma**2


# --------------------------------------------------------------------------------------------------
# Planner
# --------------------------------------------------------------------------------------------------


@dataclass
class PlanResult:
    success: bool
    status: str
    path: np.ndarray | None  # (K, 4) joint configurations, start first, goal last
    planning_s: float  # wall seconds of solve + simplify
    n_checks: int  # state validity checks
    n_obstacles: int
    reason: str = ""  # why it failed (a REASONS entry), "" on success


def _silenced_seed(seed: int) -> None:
    """Seed OMPL's RNG. OMPL logs an error when the seed changes after its first RNG exists, yet reseeding
    still makes each plan reproducible (checked in tests), so that message is silenced here."""
    from ompl import util as ou

    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(int(seed))
    finally:
        ou.setLogLevel(level)


class RRTConnectPlanner:
    """Joint-space RRT-Connect (OMPL) over a Gaussian map; every Gaussian it is given is an obstacle.

    ``fixed_wrist=True`` plans in (yaw, lift, reach) with the wrist roll held at the start's value: the 8
    Cartesian primitives cannot turn the wrist, so a path that needs a roll could not be executed.
    ``max_checks`` ends a solve after that many state-validity checks: a deterministic budget (the same seed
    gives the same answer on any machine, however loaded), while ``time_limit_s`` stays as a wall-clock cap.
    ``clearance`` (m) is added to every capsule radius: the primitives follow the path only to within about
    half a 1 cm step, so the plan keeps that much room.
    """

    def __init__(
        self,
        capsule_fn: CapsuleFn,
        lower: Sequence[float],
        upper: Sequence[float],
        k_sigma: float = 3.0,
        resolution: float = 0.005,
        time_limit_s: float = 2.0,
        simplify: bool = True,
        planner_range: float = 0.0,
        *,
        obstacle_model: str = "sphere",
        clearance: float = 0.0,
        max_checks: int | None = None,
        fixed_wrist: bool = False,
    ) -> None:
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        if lower.shape != (4,) or upper.shape != (4,) or np.any(lower >= upper):
            raise ValueError(f"joint bounds must be 4 values each with lower < upper, got {lower} and {upper}")
        if obstacle_model not in OBSTACLE_MODELS:
            raise ValueError(f"obstacle_model={obstacle_model!r}; expected one of {OBSTACLE_MODELS}")
        if clearance < 0 or k_sigma <= 0 or resolution <= 0 or time_limit_s <= 0:
            raise ValueError(f"need clearance >= 0 and k_sigma, resolution, time_limit_s > 0; got {clearance}, "
                             f"{k_sigma}, {resolution}, {time_limit_s}")
        if max_checks is not None and int(max_checks) < 1:
            raise ValueError(f"max_checks={max_checks}: need at least 1 (or None for no cap)")
        self.capsule_fn = capsule_fn
        self.lower, self.upper = lower, upper
        self.k_sigma = float(k_sigma)
        self.resolution = float(resolution)  # fraction of the space's extent between motion checks
        self.time_limit_s = float(time_limit_s)
        self.simplify = simplify
        self.planner_range = float(planner_range)  # 0 = OMPL's default
        self.obstacle_model = obstacle_model
        self.clearance = float(clearance)
        self.max_checks = None if max_checks is None else int(max_checks)
        self.fixed_wrist = bool(fixed_wrist)

    def obstacles(self, gaussians: TensorDictBase | Obstacles, exclude: torch.Tensor | None = None) -> Obstacles:
        """The valid Gaussians of a ``gaussians/*`` map (minus ``exclude``, an (N,) bool mask) as obstacles.
        Their semantics are ignored on purpose: the planner has none (paper section 3.3)."""
        if isinstance(gaussians, Obstacles):
            return gaussians
        for k in ("mean", "cov", "valid"):
            if k not in gaussians.keys():
                raise KeyError(f"Gaussian map lacks {k!r}; has {list(gaussians.keys())}")
        valid = gaussians["valid"].bool()
        if exclude is not None:
            if exclude.shape != valid.shape:
                raise ValueError(f"exclude mask has shape {tuple(exclude.shape)}, the map {tuple(valid.shape)}")
            valid = valid & ~exclude.bool()
        mean = gaussians["mean"][valid].double()
        cov = gaussians["cov"][valid].double()
        if self.obstacle_model == "sphere":
            return Obstacles("sphere", mean, self.k_sigma, self.clearance,
                             bound=gaussian_bounding_radii(cov, self.k_sigma))
        from pushavoid_trl.gaussians.collision import inflated_precision

        _, _, r = self.capsule_fn(torch.zeros(1, 4))
        r = r.double()
        prec = inflated_precision(cov, r + self.clearance, k=self.k_sigma)  # (C, N, 3, 3)
        return Obstacles("ellipsoid", mean, self.k_sigma, self.clearance, precision=prec, radii=r)

    def collides(self, q: torch.Tensor, obstacles: Obstacles) -> torch.Tensor:
        """(B,4) -> (B,) bool, batched (for tests and for callers that check many configurations)."""
        with torch.inference_mode():
            a, b, r = self.capsule_fn(torch.as_tensor(q, dtype=torch.get_default_dtype()))
            return obstacles.hit(a, b, r)

    def plan(
        self,
        start: Sequence[float],
        goal: Sequence[float] | np.ndarray,
        gaussians: TensorDictBase | Obstacles,
        seed: int,
        time_limit_s: float | None = None,
        max_checks: int | None = None,
    ) -> PlanResult:
        """Plan from ``start`` (4,) to ``goal``: one configuration (4,), or a goal set (K, 4) whose collision-free
        members become OMPL ``GoalStates``. A failure says why in ``reason``: ``invalid_start``/``invalid_goal``
        (outside the joint bounds), ``start_in_collision``, ``goal_in_collision`` (no goal of the set is free),
        ``no_path`` (the check or time budget ran out without an exact solution)."""
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou

        start = np.asarray(start, float).reshape(-1)
        goals = np.asarray(goal, float)
        goals = goals.reshape(1, -1) if goals.ndim == 1 else goals
        if start.shape != (4,):
            raise ValueError(f"start configuration must have 4 joints, got shape {start.shape}")
        if goals.ndim != 2 or goals.shape[1] != 4 or len(goals) == 0:
            raise ValueError(f"goal configuration must have 4 joints (or be a (K, 4) set), got shape {goals.shape}")
        goals = goals.copy()
        if self.fixed_wrist:
            goals[:, 3] = start[3]
        obstacles = self.obstacles(gaussians)
        n_obs = len(obstacles)
        if np.any(start < self.lower) or np.any(start > self.upper):
            return PlanResult(False, "invalid start: outside joint bounds", None, 0.0, 0, n_obs, "invalid_start")
        inside = np.all((goals >= self.lower) & (goals <= self.upper), axis=1)
        if not inside.any():
            return PlanResult(False, "invalid goal: outside joint bounds", None, 0.0, 0, n_obs, "invalid_goal")
        goals = goals[inside]
        t0 = time.perf_counter()
        free = ~self.collides(torch.as_tensor(np.concatenate([start[None], goals])), obstacles).numpy()
        n_checks = [len(goals) + 1]
        if not free[0]:
            return PlanResult(False, "start in collision", None, time.perf_counter() - t0, n_checks[0], n_obs,
                              "start_in_collision")
        goals = goals[free[1:]]
        if len(goals) == 0:
            return PlanResult(False, "every goal in collision", None, time.perf_counter() - t0, n_checks[0], n_obs,
                              "goal_in_collision")
        _silenced_seed(seed)

        dims = [0, 1, 2] if self.fixed_wrist else [0, 1, 2, 3]
        n = len(dims)
        space = ob.RealVectorStateSpace(n)
        bounds = ob.RealVectorBounds(n)
        for i, j in enumerate(dims):
            bounds.setLow(i, float(self.lower[j]))
            bounds.setHigh(i, float(self.upper[j]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        q_buf = torch.tensor(start[None], dtype=torch.get_default_dtype())

        def is_valid(state) -> bool:
            n_checks[0] += 1
            for i, j in enumerate(dims):
                q_buf[0, j] = state[i]
            return not bool(self.collides(q_buf, obstacles)[0])

        ss.setStateValidityChecker(is_valid)
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(self.resolution)
        s = space.allocState()
        for i, j in enumerate(dims):
            s[i] = float(start[j])
        ss.setStartState(s)
        goal_states = ob.GoalStates(si)
        for g_q in goals:
            g = space.allocState()
            for i, j in enumerate(dims):
                g[i] = float(g_q[j])
            goal_states.addState(g)
        ss.setGoal(goal_states)
        planner = og.RRTConnect(si)
        if self.planner_range > 0:
            planner.setRange(self.planner_range)
        ss.setPlanner(planner)
        cap = self.max_checks if max_checks is None else int(max_checks)
        limit = self.time_limit_s if time_limit_s is None else float(time_limit_s)
        ptc = ob.timedPlannerTerminationCondition(limit)
        if cap is not None:
            ptc = ob.plannerOrTerminationCondition(ptc, ob.PlannerTerminationCondition(lambda: n_checks[0] >= cap))

        level = ou.getLogLevel()
        ou.setLogLevel(ou.LOG_NONE)  # OMPL's per-plan Info/Warning lines would flood the evaluator's output
        try:
            status = ss.solve(ptc)
            exact = ss.haveExactSolutionPath()
            path = None
            if exact:
                if self.simplify:
                    ss.simplifySolution()  # duration 0: OMPL's simplifyMax, deterministic under the seed
                p = ss.getSolutionPath()
                sub = np.array([[p.getState(i)[j] for j in range(n)] for i in range(p.getStateCount())])
                path = np.repeat(start[None], len(sub), axis=0)
                path[:, dims] = sub
            planning_s = time.perf_counter() - t0
        finally:
            ou.setLogLevel(level)
        return PlanResult(bool(exact), str(status), path, planning_s, n_checks[0], n_obs, "" if exact else "no_path")


# --------------------------------------------------------------------------------------------------
# Path following policy
# --------------------------------------------------------------------------------------------------


def write_primitive(tensordict, action: int, output: str) -> None:
    """Write primitive ``action`` as the env's action: an index (``output="index"``, DQN-style envs) or a
    preference vector with +1 on it and -1 elsewhere (the shielded/preference envs)."""
    bs = tensordict.batch_size
    if output == "index":
        tensordict.set("action", torch.full(bs, action, dtype=torch.int64))
    else:
        pref = -torch.ones(*bs, 8)
        pref[..., action] = 1.0
        tensordict.set("action", pref)


def ee_waypoints(path: np.ndarray, fk: FkFn, step: float = 0.01, dq: float = 0.002) -> np.ndarray:
    """Joint path (K,4) -> end-effector waypoints (M,3) about ``step`` apart along the FK image of the path.

    Each joint segment is sampled every ``dq`` (max joint change) before FK so that curved ee images are
    followed, then the ee polyline is resampled by arc length (numpy ``interp``).
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 4 or len(path) < 1:
        raise ValueError(f"joint path must be (K, 4) with K >= 1, got {path.shape}")
    dense = [path[:1]]
    for q0, q1 in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.abs(q1 - q0).max() / dq)))
        dense.append(q0 + (q1 - q0) * (np.arange(1, n + 1) / n)[:, None])
    q = torch.as_tensor(np.concatenate(dense), dtype=torch.get_default_dtype())
    with torch.inference_mode():
        ee = np.asarray(fk(q), dtype=np.float64).reshape(len(q), 3)
    seg = np.linalg.norm(np.diff(ee, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] < 1e-9:
        return ee[-1:].copy()
    n = max(1, int(np.ceil(s[-1] / step - 1e-4)))  # slack: float32 FK makes 0.15 m come out as 0.15000001
    targets = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(targets, s, ee[:, i]) for i in range(3)], axis=1)


class _Stage:
    FOLLOW = "follow"
    APPROACH = "approach"
    CLOSE = "close"
    PLACE = "place"
    OPEN = "open"
    DONE = "done"
    FAILED = "failed"


STAGES = (_Stage.FOLLOW, _Stage.APPROACH, _Stage.CLOSE, _Stage.PLACE, _Stage.OPEN, _Stage.DONE, _Stage.FAILED)


@dataclass
class _FollowerState:
    stage: str = _Stage.FOLLOW
    waypoints: np.ndarray | None = None
    index: int = 0
    stage_steps: int = 0
    best: float = float("inf")  # closest distance to the current target so far
    stalled: int = 0  # steps in a row without a new best
    last_grip: float | None = None
    planned: bool = False
    plan: PlanResult | None = None
    history: list = field(default_factory=list)


class RRTConnectPolicy(TensorDictModuleBase):
    """Follows an RRT-Connect path with the 8 primitives, then approaches, grasps and places.

    One episode, one env (batch shape ``()`` or ``(1,)``); build a new policy per episode. Give either
    ``path`` (a planned joint path) or ``planner`` + ``goal_config`` (then it plans on its first call from
    ``arm/joint_pos`` over the ``gaussians`` map in the input, with ``seed``).

    Reads ``arm/ee_pos`` (and ``gripper/state`` if present); writes ``action``, ``planner/time_s`` (the
    planning charge on the step that planned), ``planner/failed`` and ``planner/done`` (bool, for the
    evaluator to end the episode early). ``output="index"`` writes the int64 primitive index of the raw env's
    ``Categorical(8)`` (the paper's RRT baseline runs without the action shield); ``output="preference"``
    writes an (8,) vector, +1 for the chosen primitive and -1 elsewhere, for env pipelines whose action is the
    preference vector.

    A primitive is chosen greedily: the Cartesian step (of length ``step``) that brings the ee closest to the
    current target; a target is reached when it is within ``tol`` or no nominal step gets closer, and abandoned
    when ``patience`` steps in a row brought the ee no closer than its best so far (the real arm need not
    move exactly ``step`` per primitive, and may be blocked). The place move to the bin is this greedy Cartesian
    move too, not planned.
    """

    in_keys = [("arm", "ee_pos")]
    out_keys = ["action", ("planner", "time_s"), ("planner", "failed"), ("planner", "done")]

    def __init__(
        self,
        fk: FkFn,
        fruit_pos: Sequence[float],
        bin_pos: Sequence[float],
        *,
        path: np.ndarray | None = None,
        planner: RRTConnectPlanner | None = None,
        goal_config: Sequence[float] | None = None,
        seed: int = 0,
        step: float = 0.01,
        tol: float | None = None,
        patience: int = 10,
        gripper_steps: int = 5,
        planning_time_scale: float = 1.0,
        fixed_planning_charge_s: float | None = None,
        output: str = "index",
    ) -> None:
        super().__init__()
        if output not in ("index", "preference"):
            raise ValueError(f"output={output!r}; expected 'index' or 'preference'")
        self.output = output
        self.in_keys = [("arm", "ee_pos"), ("gripper", "state")] + (
            [("arm", "joint_pos"), "gaussians"] if planner is not None else []
        )
        if (path is None) == (planner is None):
            raise ValueError("give exactly one of path= (a planned joint path) or planner= (plan on first call)")
        if planner is not None and goal_config is None:
            raise ValueError("planner= needs goal_config= (the pre-grasp configuration)")
        self.fk = fk
        self.fruit_pos = np.asarray(fruit_pos, float).reshape(3)
        self.bin_pos = np.asarray(bin_pos, float).reshape(3)
        self.planner = planner
        self.goal_config = None if goal_config is None else np.asarray(goal_config, float)
        self.seed = int(seed)
        self.step = float(step)
        self.tol = 0.5 * self.step if tol is None else float(tol)
        self.patience = int(patience)
        self.gripper_steps = int(gripper_steps)
        self.planning_time_scale = float(planning_time_scale)
        self.fixed_planning_charge_s = fixed_planning_charge_s
        self.state = _FollowerState()
        if path is not None:
            self.state.waypoints = ee_waypoints(path, fk, step)
            self.state.planned = True

    # ---- stage logic -------------------------------------------------------------------------------

    @property
    def stage(self) -> str:
        return self.state.stage

    def _charge(self, res: PlanResult) -> float:
        if self.fixed_planning_charge_s is not None:
            return float(self.fixed_planning_charge_s)
        return res.planning_s * self.planning_time_scale

    def _greedy(self, ee: np.ndarray, target: np.ndarray) -> int | None:
        """Best Cartesian primitive toward ``target``, or None when reached (within tol / no step helps)."""
        d0 = np.linalg.norm(target - ee)
        if d0 <= self.tol:
            return None
        d = np.linalg.norm(ee[None] + self.step * DIRECTIONS - target[None], axis=1)
        best = int(np.argmin(d))
        return best if d[best] < d0 - 1e-9 else None

    def _new_target(self) -> None:
        self.state.stage_steps, self.state.best, self.state.stalled = 0, float("inf"), 0

    def _advance(self, stage: str) -> None:
        self.state.stage = stage
        self._new_target()

    def _move(self, ee: np.ndarray, target: np.ndarray) -> int | None:
        st = self.state
        d = float(np.linalg.norm(target - ee))
        if d < st.best - 0.1 * self.step:
            st.best, st.stalled = d, 0
        else:
            st.stalled += 1
        if st.stalled > self.patience:
            return None
        a = self._greedy(ee, target)
        if a is not None:
            st.stage_steps += 1
        return a

    def _gripper(self, grip: float | None) -> bool:
        """Emit open/close until the gripper stops moving (if its state is observed) or ``gripper_steps``."""
        st = self.state
        moving = grip is None or st.last_grip is None or abs(grip - st.last_grip) > 1e-3
        st.last_grip = grip
        if st.stage_steps < self.gripper_steps and (st.stage_steps == 0 or moving):
            st.stage_steps += 1
            return True
        return False

    def next_action(self, ee: np.ndarray, grip: float | None) -> int:
        st = self.state
        for _ in range(len(STAGES) + (0 if st.waypoints is None else len(st.waypoints)) + 1):
            if st.stage == _Stage.FOLLOW:
                if st.index >= len(st.waypoints):
                    self._advance(_Stage.APPROACH)
                    continue
                a = self._move(ee, st.waypoints[st.index])
                if a is None:
                    st.index += 1
                    self._new_target()
                    continue
                return a
            if st.stage == _Stage.APPROACH:
                a = self._move(ee, self.fruit_pos)
                if a is None:
                    self._advance(_Stage.CLOSE)
                    continue
                return a
            if st.stage == _Stage.CLOSE:
                if self._gripper(grip):
                    return CLOSE
                self._advance(_Stage.PLACE)
                continue
            if st.stage == _Stage.PLACE:
                a = self._move(ee, self.bin_pos)
                if a is None:
                    self._advance(_Stage.OPEN)
                    st.last_grip = None
                    continue
                return a
            if st.stage == _Stage.OPEN:
                if self._gripper(grip):
                    return OPEN
                self._advance(_Stage.DONE)
                continue
            # DONE or FAILED: keep the gripper open (there is no no-op primitive); planner/done ends it.
            return OPEN
        raise RuntimeError(f"RRTConnectPolicy made no progress in stage {st.stage!r}")

    # ---- TensorDict interface ------------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.numel() != 1:
            raise ValueError(f"RRTConnectPolicy drives one env, got batch shape {tuple(tensordict.batch_size)}")
        ee = tensordict.get(("arm", "ee_pos")).detach().reshape(-1)[:3].double().numpy()
        grip_t = tensordict.get(("gripper", "state"), None)
        grip = None if grip_t is None else float(grip_t.reshape(-1)[0])
        charge = 0.0
        st = self.state
        if not st.planned:
            q = tensordict.get(("arm", "joint_pos")).detach().reshape(-1).double().numpy()
            res = self.planner.plan(q, self.goal_config, tensordict.get("gaussians"), seed=self.seed)
            st.plan, st.planned = res, True
            charge = self._charge(res)
            if res.success:
                st.waypoints = ee_waypoints(res.path, self.fk, self.step)
            else:
                self._advance(_Stage.FAILED)
        action = self.next_action(ee, grip)
        st.history.append(action)
        bs = tensordict.batch_size
        write_primitive(tensordict, action, self.output)
        tensordict.set(("planner", "time_s"), torch.full((*bs, 1), charge, dtype=torch.float32))
        tensordict.set(("planner", "failed"), torch.full((*bs, 1), st.stage == _Stage.FAILED))
        tensordict.set(("planner", "done"), torch.full((*bs, 1), st.stage in (_Stage.DONE, _Stage.FAILED)))
        return tensordict


# --------------------------------------------------------------------------------------------------
# The paper's RRT-Connect baseline: perceived goal, the whole path planned, re-planning, honest failure
# --------------------------------------------------------------------------------------------------

# planner/reason codes (int64 in the TensorDict; index into this tuple)
REASONS = ("", "not_localized", "invalid_start", "invalid_goal", "start_in_collision", "goal_in_collision",
           "no_path", "replan_budget", "time_budget", "grasp_missed")
VARIANTS = ("whole", "push")
TIME_CHARGES = ("fixed", "wall")
IkFn = Callable[[np.ndarray, float], np.ndarray]


@dataclass(frozen=True)
class RRTConfig:
    """Everything the RRT baselines take from the config (``planner:`` in recipes/conf/evaluate.yaml).

    ``variant="whole"`` is ``rrt_connect``: OMPL plans the whole path to the grasp pose around every Gaussian
    but the target fruit's. ``variant="push"`` is ``rrt_connect_push`` (the earlier baseline): it plans once
    to a free pre-grasp pose near the approach ray and goes the last stretch to the fruit in a straight line,
    pushing through whatever is there.

    Time: under ``time_charge="fixed"`` every plan (solve + simplify, a failed one too) is charged
    ``plan_cost_s`` seconds of episode time, so the figure does not depend on the machine or its load; under
    ``"wall"`` the measured wall time times ``wall_scale``. ``time_budget_s`` caps the charged planning time of
    an episode and ``replan_budget`` the number of plans (the first one included); running out of either
    fails the episode with that reason. ``max_checks_per_plan`` is each solve's deterministic budget
    (state-validity checks), ``plan_wall_limit_s`` its wall-clock safety cap.
    """

    variant: str = "whole"
    obstacle_model: str = "ellipsoid"
    k_sigma: float = 2.0
    clearance_m: float = 0.005
    resolution: float = 0.002
    max_checks_per_plan: int = 20000
    plan_wall_limit_s: float = 10.0
    replan_budget: int = 5
    time_budget_s: float = 10.0
    time_charge: str = "fixed"
    plan_cost_s: float = 0.5
    wall_scale: float = 1.0
    goal_shift_m: float = 0.015
    grasp_standoffs: tuple[float, ...] = (0.0, 0.01, 0.02)
    target_radius_m: float = 0.08
    min_fruit_gaussians: int = 8
    observe_max_steps: int = 60
    # look-around when the fruit is not in the map yet: TCP offsets (back along the ray, sideways, up), m
    viewpoints: tuple[tuple[float, float, float], ...] = (
        (0.0, 0.0, 0.06), (0.0, 0.0, -0.06), (0.0, 0.06, 0.0), (0.0, -0.06, 0.0), (0.08, 0.0, 0.0))
    patience: int = 10
    gripper_steps: int = 5
    empty_grip: float = 0.95
    goal_source: str = "perceived"

    def __post_init__(self) -> None:
        checks = {
            "variant": self.variant in VARIANTS,
            "obstacle_model": self.obstacle_model in OBSTACLE_MODELS,
            "time_charge": self.time_charge in TIME_CHARGES,
            "goal_source": self.goal_source in ("perceived", "simulator"),
            "replan_budget": int(self.replan_budget) >= 1,
            "time_budget_s": self.time_budget_s > 0,
            "plan_cost_s": self.plan_cost_s >= 0,
            "max_checks_per_plan": int(self.max_checks_per_plan) >= 1,
            "grasp_standoffs": len(self.grasp_standoffs) > 0,
            "min_fruit_gaussians": int(self.min_fruit_gaussians) >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"planner config: bad {', '.join(f'{k}={getattr(self, k)!r}' for k in bad)}")

    @classmethod
    def from_mapping(cls, cfg: dict | None) -> "RRTConfig":
        """From the config's ``planner`` block; an unknown key fails, naming it."""
        cfg = dict(cfg or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise KeyError(f"planner config: unknown key(s) {unknown}; known {sorted(known)}")
        for k in ("grasp_standoffs",):
            if k in cfg:
                cfg[k] = tuple(float(v) for v in cfg[k])
        if "viewpoints" in cfg:
            cfg["viewpoints"] = tuple(tuple(float(x) for x in v) for v in cfg["viewpoints"])
        return cls(**cfg)


class _G:  # stages of GraspRRTPolicy
    OBSERVE, FOLLOW, APPROACH, CLOSE, RETREAT, PLACE, OPEN, DONE, FAILED = (
        "observe", "follow", "approach", "close", "retreat", "place", "open", "done", "failed")


class GraspRRTPolicy(TensorDictModuleBase):
    """RRT-Connect from the robot's own map to the fruit it perceives, followed with the 8 primitives.

    Reads only what every learned method can read: ``proprio`` (the fruit-centre estimate and its flag,
    ``PROPRIO_SLOTS``), ``gaussians/*``, ``arm/joint_pos``, ``arm/ee_pos``, ``gripper/state`` and ``is_init``
    (a new episode resets it). Never ``info/*`` nor the simulator's scene.

    Stages: observe (look around along ``viewpoints`` until the map holds at least ``min_fruit_gaussians``
    fruit Gaussians) -> plan -> follow (re-plan when the rest of the path meets the current map or the fruit
    estimate moves by more than ``goal_shift_m``) -> [push: approach in a straight line] -> close (whole: an
    empty gripper, closure >= ``empty_grip``, fails with ``grasp_missed``) -> [whole: retreat along the path]
    -> place (greedy to the bin) -> open. Writes ``action``, ``planner/time_s`` (the charge of the plans made
    this step), ``planner/failed``, ``planner/reason`` (index into :data:`REASONS`), ``planner/n_plans`` and
    ``planner/done`` (the evaluator ends the episode there), and ``planner/blockers`` (4,): after a
    ``goal_in_collision`` failure, how many Gaussians of each class block the goal set (a diagnostic only).
    """

    def __init__(self, planner: RRTConnectPlanner, fk: FkFn, ik: IkFn, bin_pos: Sequence[float],
                 config: RRTConfig = RRTConfig(), seed: int = 0, step: float = 0.01, output: str = "preference",
                 fruit_class: int = 1, true_fruit: Callable[[], np.ndarray] | None = None) -> None:
        super().__init__()
        if output not in ("index", "preference"):
            raise ValueError(f"output={output!r}; expected 'index' or 'preference'")
        if config.goal_source == "simulator" and true_fruit is None:
            raise ValueError("goal_source='simulator' needs true_fruit= (a diagnostic, never the evaluated default)")
        self.planner, self.fk, self.ik, self.cfg = planner, fk, ik, config
        self.bin_pos = np.asarray(bin_pos, float).reshape(3)
        self.seed, self.step, self.output, self.fruit_class = int(seed), float(step), output, int(fruit_class)
        self.true_fruit = true_fruit
        self.tol = 0.5 * self.step
        self.in_keys = ["proprio", "gaussians", ("arm", "joint_pos"), ("arm", "ee_pos"), ("gripper", "state")]
        self.out_keys = ["action", ("planner", "time_s"), ("planner", "failed"), ("planner", "reason"),
                         ("planner", "n_plans"), ("planner", "blockers"), ("planner", "done")]
        self.reset()

    # ---- episode state ------------------------------------------------------------------------------
    def reset(self) -> None:
        self.stage = _G.OBSERVE
        self.reason = ""
        self.n_plans, self.charged, self.plans = 0, 0.0, []
        self.waypoints, self.index, self.path = None, 0, None
        self.goal_fruit = None
        self.fruit = None
        self.start_tcp, self.view_i, self.observe_steps = None, 0, 0
        self.best, self.stalled, self.stage_steps, self.last_grip = float("inf"), 0, 0, None
        self._step_charge = 0.0
        self.blockers = np.zeros(4, dtype=np.int64)  # per class (background, fruit, flexible, rigid)

    def _fail(self, reason: str) -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown failure reason {reason!r}")
        self.stage, self.reason = _G.FAILED, reason

    def _advance(self, stage: str) -> None:
        self.stage = stage
        self.best, self.stalled, self.stage_steps = float("inf"), 0, 0

    # ---- perception ---------------------------------------------------------------------------------
    def _perceive(self, td: TensorDictBase) -> tuple[np.ndarray | None, torch.Tensor]:
        """The fruit centre ProprioState estimated (None while the map holds too little fruit evidence) and the
        mask of the target fruit's own Gaussians (fruit-class Gaussians within ``target_radius_m`` of it)."""
        from pushavoid_trl.gaussians.geometry import argmax_class
        from pushavoid_trl.transforms.perception import PROPRIO_SLOTS

        g = td.get("gaussians")
        valid = g.get("valid").reshape(-1).bool()
        is_fruit = valid & (argmax_class(g.get("sem").reshape(valid.shape[0], -1)) == self.fruit_class)
        proprio = td.get("proprio").reshape(-1)
        seen = bool(proprio[PROPRIO_SLOTS["fruit_visible"]].item() > 0.5)
        if self.cfg.goal_source == "simulator":
            centre = np.asarray(self.true_fruit(), float)
        elif not seen or int(is_fruit.sum()) < self.cfg.min_fruit_gaussians:
            return None, torch.zeros_like(valid)
        else:
            centre = proprio[PROPRIO_SLOTS["fruit_pos"]].double().numpy()
        near = (g.get("mean").reshape(-1, 3).double() - torch.as_tensor(centre)).norm(dim=-1) <= self.cfg.target_radius_m
        return centre, is_fruit & near

    @staticmethod
    def _ray(fruit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        horiz = np.append(fruit[:2] / max(np.linalg.norm(fruit[:2]), 1e-9), 0.0)
        return horiz, np.array([-horiz[1], horiz[0], 0.0])

    # ---- goals --------------------------------------------------------------------------------------
    def _reachable(self, tcp: np.ndarray, wrist: float) -> np.ndarray:
        """IK of TCP targets (K, 3) -> (K, 4) and a mask of those FK confirms within 5 mm (inside the limits)."""
        q = np.asarray(self.ik(tcp, wrist), float).reshape(len(tcp), 4)
        with torch.inference_mode():
            p = np.asarray(self.fk(torch.as_tensor(q, dtype=torch.get_default_dtype())), float).reshape(-1, 3)
        return q, np.linalg.norm(p - tcp, axis=1) <= 0.005

    def _grasp_goals(self, fruit: np.ndarray, wrist: float) -> np.ndarray:
        horiz, _ = self._ray(fruit)
        tcp = np.stack([fruit - horiz * s for s in self.cfg.grasp_standoffs])
        q, ok = self._reachable(tcp, wrist)
        return q[ok]

    def _pregrasp_goal(self, fruit: np.ndarray, wrist: float, obstacles: Obstacles) -> np.ndarray:
        """rrt_connect_push's goal: the free pre-grasp pose nearest the fruit among standoffs of 0.12-0.38 m on
        the approach ray and lateral/vertical offsets of up to 8 cm (the earlier baseline, unchanged)."""
        horiz, side = self._ray(fruit)
        pts = []
        for standoff in np.arange(0.12, 0.381, 0.02):
            for dy in (0.0, -0.04, 0.04, -0.08, 0.08):
                for dz in (0.0, -0.04, 0.04, -0.08, 0.08):
                    pts.append(fruit - horiz * standoff + side * dy + np.array([0.0, 0.0, dz]))
        pts = np.stack(pts)
        q, ok = self._reachable(pts, wrist)
        if not ok.any():
            return q[:0]
        q, pts = q[ok], pts[ok]
        free = ~self.planner.collides(torch.as_tensor(q), obstacles).numpy()
        if not free.any():
            return q[:1]  # nothing is free: the planner reports goal_in_collision
        d = np.where(free, np.linalg.norm(pts - fruit, axis=1), np.inf)
        return q[int(np.argmin(d))][None]

    # ---- planning -----------------------------------------------------------------------------------
    def _plan(self, td: TensorDictBase, fruit: np.ndarray, target: torch.Tensor) -> bool:
        cfg = self.cfg
        if self.n_plans >= cfg.replan_budget:
            self._fail("replan_budget")
            return False
        if cfg.time_charge == "fixed" and self.charged + cfg.plan_cost_s > cfg.time_budget_s + 1e-12:
            self._fail("time_budget")
            return False
        if cfg.time_charge == "wall" and self.charged >= cfg.time_budget_s:
            self._fail("time_budget")
            return False
        q = td.get(("arm", "joint_pos")).reshape(-1).double().numpy()
        obstacles = self.planner.obstacles(td.get("gaussians"), exclude=target)
        if cfg.variant == "whole":
            goals = self._grasp_goals(fruit, float(q[3]))
        else:
            goals = self._pregrasp_goal(fruit, float(q[3]), obstacles)
        wall_left = cfg.plan_wall_limit_s
        if cfg.time_charge == "wall":
            wall_left = min(wall_left, (cfg.time_budget_s - self.charged) / max(cfg.wall_scale, 1e-12))
        if len(goals) == 0:
            res = PlanResult(False, "goal outside the arm's reach", None, 0.0, 0, len(obstacles), "invalid_goal")
        else:
            res = self.planner.plan(q, goals, obstacles, seed=self.seed + self.n_plans, time_limit_s=wall_left,
                                    max_checks=cfg.max_checks_per_plan)
        charge = cfg.plan_cost_s if cfg.time_charge == "fixed" else res.planning_s * cfg.wall_scale
        self.n_plans += 1
        self.charged += charge
        self._step_charge += charge
        self.plans.append(res)
        if not res.success:
            if res.reason == "goal_in_collision" and obstacles.model == "ellipsoid":
                self.blockers = self._blockers(td, target, goals, obstacles)
            self._fail(res.reason or "no_path")
            return False
        self.path, self.goal_fruit = res.path, fruit.copy()
        self.waypoints, self.index = ee_waypoints(res.path, self.fk, self.step), 0
        self._advance(_G.FOLLOW)
        return True

    def _blockers(self, td: TensorDictBase, target: torch.Tensor, goals: np.ndarray, obstacles: Obstacles) -> np.ndarray:
        """How many obstacle Gaussians of each map class the goal set meets. A diagnostic for the report (why no
        path exists: flexible leaves, which a semantic planner could push, or rigid wood); the planner itself
        never looks at the classes."""
        from pushavoid_trl.gaussians.geometry import argmax_class

        g = td.get("gaussians")
        sel = g.get("valid").reshape(-1).bool() & ~target
        cls = argmax_class(g.get("sem").reshape(sel.shape[0], -1)[sel])
        with torch.inference_mode():
            a, b, r = self.planner.capsule_fn(torch.as_tensor(goals, dtype=torch.get_default_dtype()))
            hit = obstacles.touched(a, b, r)
        return torch.bincount(cls[hit], minlength=4)[:4].numpy().astype(np.int64)

    def _rest_of_path_blocked(self, td: TensorDictBase, target: torch.Tensor) -> bool:
        """Whether the path still to go (joint path from the waypoint being followed on) meets the current map."""
        if self.path is None:
            return False
        with torch.inference_mode():
            ee = np.asarray(self.fk(torch.as_tensor(self.path, dtype=torch.get_default_dtype())), float)
        k = int(np.argmin(np.linalg.norm(ee.reshape(-1, 3) - self.waypoints[min(self.index, len(self.waypoints) - 1)],
                                         axis=1)))
        rest = self.path[max(k - 1, 0):]
        if len(rest) < 2:
            rest = np.concatenate([rest, rest])
        dense = [rest[:1]]
        for a, b in zip(rest[:-1], rest[1:]):
            n = max(1, int(np.ceil(np.abs(b - a).max() / 0.005)))
            dense.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
        obstacles = self.planner.obstacles(td.get("gaussians"), exclude=target)
        return bool(self.planner.collides(torch.as_tensor(np.concatenate(dense)), obstacles).any())

    # ---- motion -------------------------------------------------------------------------------------
    def _move(self, ee: np.ndarray, target: np.ndarray) -> int | None:
        """Greedy primitive toward ``target`` (None: reached, no step helps, or ``patience`` steps stalled)."""
        d0 = float(np.linalg.norm(target - ee))
        if d0 < self.best - 0.1 * self.step:
            self.best, self.stalled = d0, 0
        else:
            self.stalled += 1
        if self.stalled > self.cfg.patience or d0 <= self.tol:
            return None
        d = np.linalg.norm(ee[None] + self.step * DIRECTIONS - target[None], axis=1)
        best = int(np.argmin(d))
        return best if d[best] < d0 - 1e-9 else None

    def _gripper(self, grip: float) -> bool:
        moving = self.last_grip is None or abs(grip - self.last_grip) > 1e-3
        self.last_grip = grip
        if self.stage_steps < self.cfg.gripper_steps and (self.stage_steps == 0 or moving):
            self.stage_steps += 1
            return True
        return False

    def _observe(self, ee: np.ndarray, td: TensorDictBase) -> int | None:
        """Next look-around primitive, or None when the viewpoints (or ``observe_max_steps``) are spent."""
        if self.start_tcp is None:
            self.start_tcp = ee.copy()
        self.observe_steps += 1
        if self.observe_steps > self.cfg.observe_max_steps:
            return None
        horiz, side = self._ray(self.start_tcp)
        while self.view_i < len(self.cfg.viewpoints):
            back, lat, up = self.cfg.viewpoints[self.view_i]
            target = self.start_tcp - horiz * back + side * lat + np.array([0.0, 0.0, up])
            a = self._move(ee, target)
            if a is not None:
                q, ok = self._reachable((ee + self.step * DIRECTIONS[a])[None], float(td.get(("arm", "joint_pos"))[..., 3]))
                obstacles = self.planner.obstacles(td.get("gaussians"))
                if ok.all() and not bool(self.planner.collides(torch.as_tensor(q), obstacles).any()):
                    return a
            self.view_i += 1  # reached, stalled, or the move would hit the map: next viewpoint
            self.best, self.stalled = float("inf"), 0
        return None

    def next_action(self, td: TensorDictBase) -> int:
        ee = td.get(("arm", "ee_pos")).reshape(-1)[:3].double().numpy()
        grip = float(td.get(("gripper", "state")).reshape(-1)[0])
        fruit, target = self._perceive(td)
        if fruit is not None:
            self.fruit = fruit
        cfg = self.cfg
        for _ in range(16):
            st = self.stage
            if st == _G.OBSERVE:
                if fruit is None:
                    a = self._observe(ee, td)
                    if a is not None:
                        return a
                    self._fail("not_localized")
                    continue
                if not self._plan(td, fruit, target):
                    continue
                continue
            if st == _G.FOLLOW:
                if cfg.variant == "whole" and fruit is not None and (
                        np.linalg.norm(fruit - self.goal_fruit) > cfg.goal_shift_m
                        or self._rest_of_path_blocked(td, target)):
                    self._plan(td, fruit, target)
                    continue
                while self.index < len(self.waypoints):
                    a = self._move(ee, self.waypoints[self.index])
                    if a is not None:
                        return a
                    self.index += 1
                    self.best, self.stalled = float("inf"), 0
                self._advance(_G.CLOSE if cfg.variant == "whole" else _G.APPROACH)
                continue
            if st == _G.APPROACH:
                a = self._move(ee, self.fruit)
                if a is not None:
                    return a
                self._advance(_G.CLOSE)
                continue
            if st == _G.CLOSE:
                if self._gripper(grip):
                    return CLOSE
                if cfg.variant == "whole" and grip >= cfg.empty_grip:
                    self._fail("grasp_missed")
                    continue
                self._advance(_G.RETREAT if cfg.variant == "whole" else _G.PLACE)
                self.index = len(self.waypoints) - 1 if self.waypoints is not None else -1
                continue
            if st == _G.RETREAT:  # back along the planned path: collision-free in the map it was planned in
                while self.index >= 0:
                    a = self._move(ee, self.waypoints[self.index])
                    if a is not None:
                        return a
                    self.index -= 1
                    self.best, self.stalled = float("inf"), 0
                self._advance(_G.PLACE)
                continue
            if st == _G.PLACE:
                a = self._move(ee, self.bin_pos)
                if a is not None:
                    return a
                self._advance(_G.OPEN)
                self.last_grip = None
                continue
            if st == _G.OPEN:
                if self._gripper(grip):
                    return OPEN
                self._advance(_G.DONE)
                continue
            return OPEN  # DONE or FAILED: no no-op primitive; planner/done ends the episode
        raise RuntimeError(f"GraspRRTPolicy made no progress in stage {self.stage!r}")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.numel() != 1:
            raise ValueError(f"GraspRRTPolicy drives one env, got batch shape {tuple(tensordict.batch_size)}")
        init = tensordict.get("is_init", None)
        if init is not None and bool(init.any()):
            self.reset()
        self._step_charge = 0.0
        action = self.next_action(tensordict)
        bs = tensordict.batch_size
        write_primitive(tensordict, action, self.output)
        failed = self.stage == _G.FAILED
        tensordict.set(("planner", "time_s"), torch.full((*bs, 1), self._step_charge, dtype=torch.float32))
        tensordict.set(("planner", "failed"), torch.full((*bs, 1), failed))
        tensordict.set(("planner", "reason"), torch.full((*bs, 1), REASONS.index(self.reason), dtype=torch.int64))
        tensordict.set(("planner", "n_plans"), torch.full((*bs, 1), self.n_plans, dtype=torch.int64))
        tensordict.set(("planner", "blockers"), torch.as_tensor(self.blockers).expand(*bs, 4).clone())
        tensordict.set(("planner", "done"), torch.full((*bs, 1), failed or self.stage == _G.DONE))
        return tensordict
