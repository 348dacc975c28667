"""A toy stand-in for the orchard env and the policy loader, keyed as docs/interfaces.md says.

A point "arm" (the first 3 joints are the tool position) moves 1 cm per primitive. The fruit is grasped
when the gripper closes within 1.5 cm of it, and harvested when the gripper opens within 1.5 cm of the bin
while holding it. The map is fixed: a block of flexible-class Gaussians between start and fruit, and one
fruit Gaussian. This lets the real episode loop (`runner.orchard_episode`) run without MuJoCo.
"""
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from pushavoid_trl.perception.classes import FLEXIBLE, FRUIT
from pushavoid_trl.planners.rrt_connect import CLOSE, DIRECTIONS, OPEN, RRTConnectPlanner, RRTConnectPolicy

START = np.array([-0.4, 0.0, 0.0, 0.0])
FRUIT_POS = np.array([0.4, 0.0, 0.0])
PREGRASP = np.array([0.34, 0.0, 0.0, 0.0])
BIN = np.array([-0.3, 0.3, 0.2])
DT = 0.05


def _gaussians():
    r = np.arange(-0.12, 0.121, 0.03)
    g = np.stack(np.meshgrid(r, r, r), -1).reshape(-1, 3)
    n = len(g) + 1
    mean = torch.tensor(np.concatenate([g, FRUIT_POS[None]]), dtype=torch.float32)
    sem = torch.zeros(n, 4)
    sem[:-1, FLEXIBLE] = 1.0
    sem[-1, FRUIT] = 1.0
    return TensorDict(mean=mean, cov=torch.eye(3).expand(n, 3, 3).clone() * 1e-4, sem=sem,
                      valid=torch.ones(n, dtype=torch.bool), batch_size=[n])


def capsules(q):
    a = q[:, None, :3]
    return a, a.clone(), torch.tensor([0.02], dtype=q.dtype)


class ToyOrchardEnv(EnvBase):
    def __init__(self, scenario: str, seed: int, max_steps: int = 600):
        super().__init__()
        self.scenario, self.max_steps = scenario, max_steps
        flag = Unbounded(shape=(1,), dtype=torch.bool)
        n = len(_gaussians())
        self.observation_spec = Composite(
            arm=Composite(ee_pos=Unbounded(shape=(3,)), joint_pos=Unbounded(shape=(4,))),
            gripper=Composite(state=Unbounded(shape=(1,))),
            info=Composite(grasped=flag.clone(), harvested=flag.clone(), rigid_contact=flag.clone(),
                           entrapment=flag.clone(), severe_entrapment=flag.clone(), sim_time=Unbounded(shape=(1,))),
            gaussians=Composite(mean=Unbounded(shape=(n, 3)), cov=Unbounded(shape=(n, 3, 3)),
                                sem=Unbounded(shape=(n, 4)), valid=Unbounded(shape=(n,), dtype=torch.bool),
                                shape=(n,)),
            camera=Composite(depth=Unbounded(shape=(8, 12))),
            gaussian_obs=Unbounded(shape=(4, 10, 10)),
        )
        self.action_spec = Categorical(8, shape=())
        self.reward_spec = Unbounded(shape=(1,))
        self.set_seed(seed)

    def _obs(self):
        q = torch.tensor(self.q, dtype=torch.float32)
        flag = lambda v: torch.tensor([v])  # noqa: E731
        g_obs = torch.zeros(4, 10, 10)
        g_obs[0] = 1.0
        g_obs[1, 4:6, 4:6] = 1.0
        return TensorDict(
            arm=TensorDict(ee_pos=q[:3].clone(), joint_pos=q),
            gripper=TensorDict(state=torch.tensor([self.grip])),
            info=TensorDict(grasped=flag(self.grasped), harvested=flag(self.harvested),
                            rigid_contact=flag(False), entrapment=flag(False), severe_entrapment=flag(False),
                            sim_time=torch.tensor([self.t * DT])),
            gaussians=self.map,
            camera=TensorDict(depth=torch.full((8, 12), 0.8)),
            gaussian_obs=g_obs,
        )

    def _reset(self, td=None):
        self.q, self.grip, self.t = START.copy(), 0.0, 0
        self.grasped = self.harvested = False
        self.map = _gaussians()
        return self._obs()

    def _step(self, td):
        a = int(td["action"])
        self.t += 1
        if a < 6:
            self.q[:3] += 0.01 * DIRECTIONS[a]
        elif a == CLOSE:
            self.grip = min(1.0, self.grip + 0.5)
            self.grasped |= bool(np.linalg.norm(self.q[:3] - FRUIT_POS) < 0.015)
        elif a == OPEN:
            self.grip = max(0.0, self.grip - 0.5)
            self.harvested |= self.grasped and bool(np.linalg.norm(self.q[:3] - BIN) < 0.015)
        out = self._obs()
        done = self.harvested or self.t >= self.max_steps
        out.update(reward=torch.tensor([float(self.harvested)]), done=torch.tensor([done]),
                   terminated=torch.tensor([self.harvested]))
        return out

    def _set_seed(self, seed):
        self.rng = np.random.default_rng(seed)


def make_orchard_env(scenario: str, seed: int, **kw):
    return ToyOrchardEnv(scenario, seed, **kw)


def load_policy(method: str, *, env, checkpoint, seed, planner=None):
    if method != "rrt_connect":
        raise ValueError(f"toy loader has no {method!r}")
    planner = RRTConnectPlanner(capsules, [-0.6] * 3 + [-3.2], [0.6] * 3 + [3.2], time_limit_s=2.0)
    return RRTConnectPolicy(lambda q: q[..., :3], FRUIT_POS, BIN, planner=planner, goal_config=PREGRASP,
                            seed=seed, fixed_planning_charge_s=0.25)
