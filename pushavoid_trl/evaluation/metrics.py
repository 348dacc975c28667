"""Episode records and the paper's four metrics (section 3.3).

Definitions, in the paper's words (section 3.3, items 1-4 and the note below them):

- grasp success   = fruits grasped / fruits localized by the vision system
- harvest success = fruits released into the basket / fruits localized
- collision rate  = harmful collisions (rigid contact, or a severe entanglement that impedes operation:
  ``info/severe_entrapment``, a branch closed into the fingers or trapped for 1 s or more in a row) among the
  successful harvests; benign pushes of flexible foliage, short entrapments included, do not count
- average time    = "the time consumed to execute the entire harvesting process for a target fruit"

Only localized episodes enter any numerator or denominator: a fruit the perception never saw is not an
attempt in the paper's protocol (its lab targets were all identifiable).

Time basis. The paper's wording does not say whether failed attempts count in the average time. Its own
arithmetic does: the pooled times of Figure 12d (RRT 14.83 s, AE-TD3 10.98 s) equal the unweighted means of
the four scenario means of Table 3 (n = 20 per scenario). Averaging over harvested episodes only would weight
the scenarios by their harvest counts and give 14.55 s and 10.90 s instead
(``tests/test_eval_metrics.py::test_time_basis_matches_paper_pooling``). So the default basis is every
localized attempt (``time_basis="localized"``); ``"harvested"`` is available and the evaluator records which
one it used.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pushavoid_trl.conventions.classes import FRUIT

if TYPE_CHECKING:  # records need neither: keep worker processes that only build records light
    import torch
    from tensordict import TensorDictBase

TIME_BASES = ("localized", "harvested")

NestedKey = str | tuple[str, ...]


@dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode, the unit every table and test aggregates.

    ``time_s`` is simulated seconds plus any planning charge (``planning_s``, already included), so
    learned and planning methods are timed on the same clock.
    """

    method: str
    scenario: str
    seed: int
    localized: bool
    grasped: bool
    harvested: bool
    harmful_collision: bool
    time_s: float
    steps: int
    planning_s: float = 0.0

    def __post_init__(self) -> None:
        if self.harvested and not self.grasped:
            raise ValueError(f"episode {self.method}/{self.scenario}/seed={self.seed}: harvested but not grasped")
        if not (self.time_s >= 0.0):
            raise ValueError(f"episode {self.method}/{self.scenario}/seed={self.seed}: time_s={self.time_s} < 0")
        if self.steps < 0:
            raise ValueError(f"episode {self.method}/{self.scenario}/seed={self.seed}: steps={self.steps} < 0")
        if not (0.0 <= self.planning_s <= self.time_s):
            raise ValueError(
                f"episode {self.method}/{self.scenario}/seed={self.seed}: planning_s={self.planning_s} "
                f"must lie in [0, time_s={self.time_s}]"
            )

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class MetricCounts:
    """Counts behind the four metrics of one group of episodes (k/n pairs, and the times)."""

    n_episodes: int
    n_localized: int
    n_grasped: int
    n_harvested: int
    n_harmful: int
    times: tuple[float, ...]
    time_basis: str

    @property
    def grasp(self) -> tuple[int, int]:
        return self.n_grasped, self.n_localized

    @property
    def harvest(self) -> tuple[int, int]:
        return self.n_harvested, self.n_localized

    @property
    def collision(self) -> tuple[int, int]:
        return self.n_harmful, self.n_harvested


def aggregate(records: Iterable[EpisodeRecord], time_basis: str = "localized") -> MetricCounts:
    """Count a group of episodes as the paper defines its metrics (see the module docstring)."""
    if time_basis not in TIME_BASES:
        raise ValueError(f"time_basis={time_basis!r}; expected one of {TIME_BASES}")
    recs = list(records)
    loc = [r for r in recs if r.localized]
    harvested = [r for r in loc if r.harvested]
    timed = loc if time_basis == "localized" else harvested
    return MetricCounts(
        n_episodes=len(recs),
        n_localized=len(loc),
        n_grasped=sum(r.grasped for r in loc),
        n_harvested=len(harvested),
        n_harmful=sum(r.harmful_collision for r in harvested),
        times=tuple(float(r.time_s) for r in timed),
        time_basis=time_basis,
    )


def group_records(
    records: Iterable[EpisodeRecord], by: Sequence[str] = ("method", "scenario")
) -> dict[tuple, list[EpisodeRecord]]:
    """Group records by attribute names, keeping first-seen order."""
    for name in by:
        if name not in {f.name for f in dataclasses.fields(EpisodeRecord)}:
            raise ValueError(f"cannot group by {name!r}: not an EpisodeRecord field")
    out: dict[tuple, list[EpisodeRecord]] = {}
    for r in records:
        out.setdefault(tuple(getattr(r, n) for n in by), []).append(r)
    return out


# --------------------------------------------------------------------------------------------------
# Rollout -> record
# --------------------------------------------------------------------------------------------------


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _lookup(td: TensorDictBase, key: NestedKey, required: bool = True) -> torch.Tensor | None:
    """The value after each step (``("next", *key)``), else the root value; TorchRL rollouts keep both."""
    key = _as_tuple(key)
    for k in (("next", *key), key):
        if k in td.keys(include_nested=True):
            return td.get(k)
    if required:
        raise KeyError(f"rollout has neither {('next', *key)} nor {key}; keys: {sorted(map(str, td.keys(True, True)))}")
    return None


def _per_step(x: torch.Tensor, t: int, name: str) -> torch.Tensor:
    """(T, ...) -> (T, rest) flattened, checking the time dim."""
    if x.shape[0] != t:
        raise ValueError(f"{name}: leading dim {x.shape[0]} != rollout length {t}")
    return x.reshape(t, -1)


def fruit_seen(gaussians: TensorDictBase, fruit_prob: float = 0.5) -> torch.Tensor:
    """Per leading index, whether some valid Gaussian has fruit probability >= ``fruit_prob``.

    ``gaussians`` holds ``valid`` (..., N) and ``sem`` (..., N, 4); the result has shape (...,). The evaluator
    stores this flag per step instead of the map itself (a 600-step map history would not fit in memory).
    """
    for k in ("valid", "sem"):
        if k not in gaussians.keys():
            raise KeyError(f"Gaussian map lacks {k!r}; has {list(gaussians.keys())}")
    return (gaussians["valid"].bool() & (gaussians["sem"][..., FRUIT] >= fruit_prob)).any(-1)


def record_from_rollout(
    td: TensorDictBase,
    *,
    method: str,
    scenario: str,
    seed: int,
    localized_key: NestedKey | None = None,
    fruit_prob: float = 0.5,
    planning_key: NestedKey = ("planner", "time_s"),
) -> EpisodeRecord:
    """Turn one episode's rollout (batch shape ``(T,)``) into an :class:`EpisodeRecord`.

    Reads the privileged ``info/*`` keys of docs/interfaces.md. The rollout is cut at the first
    ``next/done`` (so a rollout that ran on past an episode end is not double counted).

    - ``localized``: ``localized_key`` if given (any step true); otherwise the fruit was seen by perception,
      i.e. some valid Gaussian has fruit probability ``>= fruit_prob`` at some step (``gaussians/valid``,
      ``gaussians/sem``).
    - ``grasped``/``harvested``: any step true. ``harmful_collision``: any ``rigid_contact`` or
      ``severe_entrapment`` at any step of the episode (up to the harvest); a plain ``entrapment`` step is not
      harmful (the paper's benign push).
    - ``time_s``: ``info/sim_time`` at the first harvested step (the harvesting process is over), else at the
      last step; plus the planning charge, the sum of ``planning_key`` if the policy wrote it.
    - ``steps``: steps up to and including that step.
    """
    if td.batch_dims != 1:
        raise ValueError(f"record_from_rollout wants one episode with batch shape (T,), got {tuple(td.batch_size)}")
    t_total = td.batch_size[0]
    if t_total == 0:
        raise ValueError("empty rollout")
    done = _lookup(td, "done", required=False)
    if done is not None:
        d = _per_step(done, t_total, "done").any(-1).nonzero()
        if d.numel():
            td = td[: int(d[0]) + 1]
    t = td.batch_size[0]

    def flag(name: str) -> torch.Tensor:
        return _per_step(_lookup(td, ("info", name)), t, f"info/{name}").bool().any(-1)

    grasped, harvested = flag("grasped"), flag("harvested")
    harmful = flag("rigid_contact") | flag("severe_entrapment")
    sim_time = _per_step(_lookup(td, ("info", "sim_time")), t, "info/sim_time")[:, 0].double()

    if localized_key is not None:
        localized = bool(_per_step(_lookup(td, localized_key), t, str(localized_key)).bool().any())
    else:
        valid = _lookup(td, ("gaussians", "valid"), required=False)
        sem = _lookup(td, ("gaussians", "sem"), required=False)
        if valid is None or sem is None:
            raise KeyError(
                "cannot tell whether the fruit was localized: pass localized_key=... or keep "
                "gaussians/valid and gaussians/sem in the rollout"
            )
        localized = bool((valid.bool() & (sem[..., FRUIT] >= fruit_prob)).any())

    hv = harvested.nonzero()
    end = int(hv[0]) if hv.numel() else t - 1
    planning = _lookup(td, planning_key, required=False)
    planning_s = float(planning.double().sum()) if planning is not None else 0.0
    return EpisodeRecord(
        method=method,
        scenario=scenario,
        seed=int(seed),
        localized=localized,
        grasped=bool(grasped.any()),
        harvested=bool(harvested.any()),
        harmful_collision=bool(harmful[: end + 1].any()),
        time_s=float(sim_time[end]) + planning_s,
        steps=end + 1,
        planning_s=planning_s,
    )


def episode_any(flag: torch.Tensor, done: torch.Tensor, traj_ids: torch.Tensor | None = None) -> torch.Tensor:
    """Per episode that ends in a flat batch of steps (``done`` true), whether ``flag`` held at any of its steps.

    ``flag``, ``done`` and ``traj_ids`` have shape (N,). Steps belong to the episode of their ``traj_ids``
    (TorchRL collectors write ``("collector", "traj_ids")``); without ids the batch is one env's consecutive
    steps, cut after each ``done``. Steps of the episode collected in an earlier batch are not seen: flags
    that must cover a whole episode across batches should be sticky in the env (``info/episode_collision``).
    Returns a bool tensor with one entry per done step, in batch order.
    """
    import torch

    flag, done = flag.reshape(-1).bool(), done.reshape(-1).bool()
    if flag.shape != done.shape:
        raise ValueError(f"flag {tuple(flag.shape)} and done {tuple(done.shape)} must have the same length")
    if traj_ids is None:
        traj_ids = torch.cat([done.new_zeros(1, dtype=torch.long), done[:-1].long().cumsum(0)])
    traj_ids = traj_ids.reshape(-1)
    if traj_ids.shape != done.shape:
        raise ValueError(f"traj_ids {tuple(traj_ids.shape)} and done {tuple(done.shape)} must have the same length")
    _, inv = torch.unique(traj_ids, return_inverse=True)
    per_traj = torch.zeros(int(inv.max()) + 1 if inv.numel() else 0, dtype=torch.long)
    per_traj.scatter_reduce_(0, inv, flag.long(), reduce="amax")
    return per_traj[inv[done]].bool()
