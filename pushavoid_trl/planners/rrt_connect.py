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

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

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


def gaussian_bounding_radii(cov: torch.Tensor, k_sigma: float) -> torch.Tensor:
    """k * sqrt(largest eigenvalue): the radius of a sphere that holds the k-sigma ellipsoid."""
    return k_sigma * torch.linalg.eigvalsh(cov)[..., -1].clamp_min(0.0).sqrt()


def _capsules_hit_gaussians(
    a: torch.Tensor, b: torch.Tensor, radius: torch.Tensor, mean: torch.Tensor, bound: torch.Tensor
) -> torch.Tensor:
    """Batched capsule-vs-Gaussian test: (B,C,3), (B,C,3), (C,), (N,3), (N,) -> (B,) bool, True = collides.

    Each Gaussian is replaced by the sphere around its k-sigma ellipsoid (``bound``), so the test is
    conservative (never misses a k-sigma contact) at the price of inflating flat Gaussians. It is kept private
    and small on purpose so that the exact test of ``pushavoid_trl.gaussians.collision`` can replace it.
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
    """Joint-space RRT-Connect over a Gaussian map with every valid Gaussian as an obstacle."""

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
    ) -> None:
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        if lower.shape != (4,) or upper.shape != (4,) or np.any(lower >= upper):
            raise ValueError(f"joint bounds must be 4 values each with lower < upper, got {lower} and {upper}")
        self.capsule_fn = capsule_fn
        self.lower, self.upper = lower, upper
        self.k_sigma = float(k_sigma)
        self.resolution = float(resolution)  # fraction of the space's extent between motion checks
        self.time_limit_s = float(time_limit_s)
        self.simplify = simplify
        self.planner_range = float(planner_range)  # 0 = OMPL's default

    def obstacles(self, gaussians: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Valid means and bounding radii of a ``gaussians/*`` map; the semantics are ignored on purpose."""
        for k in ("mean", "cov", "valid"):
            if k not in gaussians.keys():
                raise KeyError(f"Gaussian map lacks {k!r}; has {list(gaussians.keys())}")
        valid = gaussians["valid"].bool()
        mean = gaussians["mean"][valid].double()
        return mean, gaussian_bounding_radii(gaussians["cov"][valid].double(), self.k_sigma)

    def collides(self, q: torch.Tensor, mean: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
        """(B,4) -> (B,) bool, batched (for tests and for callers that check many configurations)."""
        a, b, r = self.capsule_fn(q)
        return _capsules_hit_gaussians(a.double(), b.double(), r.double(), mean, bound)

    def plan(
        self,
        start: Sequence[float],
        goal: Sequence[float],
        gaussians: TensorDictBase,
        seed: int,
        time_limit_s: float | None = None,
    ) -> PlanResult:
        from ompl import base as ob
        from ompl import geometric as og

        start, goal = np.asarray(start, float).reshape(-1), np.asarray(goal, float).reshape(-1)
        for name, q in (("start", start), ("goal", goal)):
            if q.shape != (4,):
                raise ValueError(f"{name} configuration must have 4 joints, got shape {q.shape}")
        mean, bound = self.obstacles(gaussians)
        _silenced_seed(seed)

        space = ob.RealVectorStateSpace(4)
        bounds = ob.RealVectorBounds(4)
        for i in range(4):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        n_checks = [0]
        q_buf = torch.zeros(1, 4, dtype=torch.float64)

        def is_valid(state) -> bool:
            n_checks[0] += 1
            for i in range(4):
                q_buf[0, i] = state[i]
            with torch.inference_mode():
                return not bool(self.collides(q_buf.to(torch.get_default_dtype()), mean, bound)[0])

        ss.setStateValidityChecker(is_valid)
        ss.getSpaceInformation().setStateValidityCheckingResolution(self.resolution)
        s, g = space.allocState(), space.allocState()
        for i in range(4):
            s[i], g[i] = float(start[i]), float(goal[i])
        ss.setStartAndGoalStates(s, g)
        planner = og.RRTConnect(ss.getSpaceInformation())
        if self.planner_range > 0:
            planner.setRange(self.planner_range)
        ss.setPlanner(planner)

        for name, q in (("start", start), ("goal", goal)):
            if np.any(q < self.lower) or np.any(q > self.upper):
                return PlanResult(False, f"invalid {name}: outside joint bounds", None, 0.0, 0, len(mean))
        from ompl import util as ou

        level = ou.getLogLevel()
        ou.setLogLevel(ou.LOG_WARN)  # OMPL's per-plan Info lines would flood the evaluator's output
        try:
            t0 = time.perf_counter()
            status = ss.solve(self.time_limit_s if time_limit_s is None else time_limit_s)
            exact = ss.haveExactSolutionPath()
            path = None
            if exact:
                if self.simplify:
                    ss.simplifySolution()  # duration 0: OMPL's simplifyMax, deterministic under the seed
                p = ss.getSolutionPath()
                path = np.array([[p.getState(i)[j] for j in range(4)] for i in range(p.getStateCount())])
            planning_s = time.perf_counter() - t0
        finally:
            ou.setLogLevel(level)
        return PlanResult(bool(exact), str(status), path, planning_s, n_checks[0], len(mean))


# --------------------------------------------------------------------------------------------------
# Path following policy
# --------------------------------------------------------------------------------------------------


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
        if self.output == "index":
            tensordict.set("action", torch.full(bs, action, dtype=torch.int64))
        else:
            pref = -torch.ones(*bs, 8)
            pref[..., action] = 1.0
            tensordict.set("action", pref)
        tensordict.set(("planner", "time_s"), torch.full((*bs, 1), charge, dtype=torch.float32))
        tensordict.set(("planner", "failed"), torch.full((*bs, 1), st.stage == _Stage.FAILED))
        tensordict.set(("planner", "done"), torch.full((*bs, 1), st.stage in (_Stage.DONE, _Stage.FAILED)))
        return tensordict
