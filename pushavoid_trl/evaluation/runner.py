"""The evaluation loop behind ``recipes/evaluate.py``: paired trials, episodes, every output file.

Episodes come from an *episode function* ``EpisodeSpec -> EpisodeOutcome``. The default,
:func:`orchard_episode`, runs the real orchard env with the method's policy; it fails with an error that names
what is missing when the env or the agents cannot be imported, so the evaluator never makes up results. Tests
plug their own function (``episode_fn=module:function`` in the config, or the ``episode_fn`` argument).
With the default function, the learned methods' episodes without video run on batched envs instead
(:func:`orchard_episodes`, ``envs_per_worker`` envs a process), with the same records.
"""
from __future__ import annotations

import csv
import importlib
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import multiprocessing as mp
import numpy as np

from pushavoid_trl.algorithms import LEARNED as _ALGORITHMS
from pushavoid_trl.evaluation.methods import METHOD_ENV, RRT_METHODS  # RRT_METHODS take the ``planner.<method>`` block
from pushavoid_trl.evaluation.metrics import TIME_BASES, EpisodeRecord, fruit_seen, record_from_rollout

if TYPE_CHECKING:
    from tensordict import TensorDict, TensorDictBase

LEARNED = _ALGORITHMS  # these load a checkpoint; the registry (pushavoid_trl.algorithms) lists them
# rrt_connect_push: the earlier RRT baseline (planned pre-grasp, straight final approach), an extra; not default
METHODS = (*LEARNED, "rrt_connect", "expert", "rrt_connect_push")
SCENARIOS = ("single_flexible", "multi_flexible", "rigid", "hybrid")
LOW_GRASP_BELOW = 0.005  # m: the ``low_grasp_below`` a config without the key gets (recipes/conf/evaluate.yaml)


@dataclass(frozen=True)
class EpisodeSpec:
    method: str
    scenario: str
    trial: int
    seed: int  # the scene's seed: the same for every method in a trial (paired design)
    max_steps: int
    checkpoint: str | None
    record_video: bool
    options: Mapping = field(default_factory=dict)  # the config's ``episode`` block, passed through
    planner: Mapping = field(default_factory=dict)  # RRT methods: the config's ``planner.<method>`` block
    video_fps: float = 10.0
    low_grasp: Mapping | None = None  # a shielded learned method under ``LowGrasp``: its keyword arguments
    direct_place: bool = False  # a shielded learned method under ``DirectPlace`` (its defaults: the expert's)
    loop_break: Mapping | None = None  # a shielded learned method under ``LoopBreak``: its keyword arguments


@dataclass
class EpisodeOutcome:
    record: EpisodeRecord
    camera_frames: list | None = None  # (H, W, 3) uint8 images (e.g. figures.colorize_depth), one per step
    map_frames: list | None = None  # (h, w, 3) uint8 map renders (figures.render_gaussian_obs), one per step
    planner: dict | None = None  # RRT methods: failed, reason, n_plans at the episode's end (planner.csv)
    # orchard_episode's video: the encoded file (evaluation.video, bytes travel back from any worker), its
    # suffix, why the third-person view is missing (None if it is there), and the last step's map (valid
    # Gaussians only) that run_evaluation saves as PLY beside the video
    video: bytes | None = None
    video_suffix: str | None = None
    video_note: str | None = None
    final_map: object | None = None


EpisodeFn = Callable[[EpisodeSpec], EpisodeOutcome]
DEFAULT_EPISODE_FN = "pushavoid_trl.evaluation.runner:orchard_episode"


def paired_seed(seed: int, scenario: str, trial: int) -> int:
    """Scene seed of one trial, independent of the method and of the order of the scenario list."""
    return int(np.random.SeedSequence([int(seed), zlib.crc32(scenario.encode()), int(trial)]).generate_state(1)[0])


def resolve(path: str) -> Callable:
    """``"package.module:function"`` -> the function (the form the config and worker processes use)."""
    if ":" not in path:
        raise ValueError(f"episode_fn={path!r}: expected 'package.module:function'")
    mod, name = path.split(":", 1)
    try:
        return getattr(importlib.import_module(mod), name)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"episode_fn={path!r} cannot be loaded: {e}") from e


def check_config(cfg: Mapping) -> None:
    """Fail at start, naming the bad key or value."""
    for key in ("methods", "scenarios", "trials", "seed", "reference", "time_basis", "max_steps"):
        if key not in cfg:
            raise KeyError(f"evaluate config lacks {key!r}")
    bad = [m for m in cfg["methods"] if m not in METHODS]
    if bad:
        raise ValueError(f"methods: unknown {bad}; known {list(METHODS)}")
    bad = [s for s in cfg["scenarios"] if s not in SCENARIOS]
    if bad:
        raise ValueError(f"scenarios: unknown {bad}; known {list(SCENARIOS)}")
    if len(set(cfg["methods"])) != len(cfg["methods"]) or len(set(cfg["scenarios"])) != len(cfg["scenarios"]):
        raise ValueError(f"methods/scenarios must not repeat: {list(cfg['methods'])}, {list(cfg['scenarios'])}")
    if int(cfg["trials"]) < 1:
        raise ValueError(f"trials={cfg['trials']}: need at least 1")
    if cfg["reference"] not in cfg["methods"]:
        raise ValueError(f"reference={cfg['reference']!r} is not among methods {list(cfg['methods'])}")
    if cfg["time_basis"] not in TIME_BASES:
        raise ValueError(f"time_basis={cfg['time_basis']!r}; expected one of {TIME_BASES}")
    bad = [m for m in (cfg.get("checkpoints") or {}) if m not in LEARNED]
    if bad:
        raise ValueError(f"checkpoints: {bad} are not learned methods; known {list(LEARNED)}")
    if int(cfg.get("workers", 1)) < 1:
        raise ValueError(f"workers={cfg['workers']}: need at least 1")
    n = cfg.get("envs_per_worker", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"envs_per_worker={n!r}: need a positive int (1 = one env per episode)")
    for wrapper in ("low_grasp", "direct_place", "loop_break"):  # the scripted wrappers read the shield's mask
        listed = cfg.get(wrapper) or []
        if isinstance(listed, str) or not all(isinstance(m, str) for m in listed):
            raise ValueError(f"{wrapper}={listed!r}: expected a list of methods")
        bad = [m for m in listed if m not in LEARNED or not METHOD_ENV[m]["shield"]]
        if bad:
            shielded = [m for m in LEARNED if METHOD_ENV[m]["shield"]]
            raise ValueError(f"{wrapper}: {bad} are not shielded learned methods {shielded}")
    below = cfg.get("low_grasp_below", LOW_GRASP_BELOW)
    if isinstance(below, bool) or not isinstance(below, (int, float)) or not below >= 0:
        raise ValueError(f"low_grasp_below={below!r}: need a distance >= 0 (m)")
    revisits = cfg.get("loop_break_revisits")  # absent: LoopBreak's default
    if revisits is not None and (isinstance(revisits, bool) or not isinstance(revisits, int) or revisits < 1):
        raise ValueError(f"loop_break_revisits={revisits!r}: need an int >= 1 (earlier visits let through)")
    video = cfg.get("video", True)
    if not isinstance(video, bool):
        if isinstance(video, str) or not all(isinstance(m, str) for m in video):
            raise ValueError(f"video={video!r}: expected true, false or a list of methods")
        bad = [m for m in video if m not in cfg["methods"]]
        if bad:
            raise ValueError(f"video: {bad} are not among methods {list(cfg['methods'])}")


def video_methods(cfg: Mapping) -> tuple[str, ...]:
    """The methods whose trial 0 is filmed: ``video`` true (all), false (none) or a list of methods."""
    video = cfg.get("video", True)
    if isinstance(video, bool):
        return tuple(cfg["methods"]) if video else ()
    return tuple(video)


def make_specs(cfg: Mapping) -> list[EpisodeSpec]:
    """Every (method, scenario, trial) episode; trial i of a scenario has the same scene for all methods."""
    ckpt_dir = Path(cfg.get("checkpoints_dir", "assets/checkpoints"))
    overrides = dict(cfg.get("checkpoints") or {})
    filmed = video_methods(cfg)
    low_grasp_methods = tuple(cfg.get("low_grasp") or ())
    low_grasp = {"below": float(cfg.get("low_grasp_below", LOW_GRASP_BELOW))}
    direct_place = tuple(cfg.get("direct_place") or ())
    loop_break_methods = tuple(cfg.get("loop_break") or ())
    loop_break = {} if cfg.get("loop_break_revisits") is None else {"revisits": int(cfg["loop_break_revisits"])}
    specs = []
    for s in cfg["scenarios"]:
        for i in range(int(cfg["trials"])):
            seed = paired_seed(int(cfg["seed"]), s, i)
            for m in cfg["methods"]:
                ckpt = overrides.get(m) or (str(ckpt_dir / f"{m}.pt") if m in LEARNED else None)
                specs.append(EpisodeSpec(m, s, i, seed, int(cfg["max_steps"]), ckpt,
                                         m in filmed and i == 0, dict(cfg.get("episode") or {}),
                                         planner=dict((cfg.get("planner") or {}).get(m) or {}) if m in RRT_METHODS else {},
                                         video_fps=float(cfg.get("video_fps", 10)),
                                         low_grasp=low_grasp if m in low_grasp_methods else None,
                                         direct_place=m in direct_place,
                                         loop_break=loop_break if m in loop_break_methods else None))
    return specs


def _run_one(args: tuple[str, EpisodeSpec]) -> EpisodeOutcome:
    fn_path, spec = args
    return _checked(resolve(fn_path)(spec), spec)


# a job: (episode function path, its specs, num_envs); num_envs None = one spec through the episode function,
# else the specs of one learned method and scenario through orchard_episodes on a batched env of num_envs envs
Job = tuple[str, tuple[EpisodeSpec, ...], "int | None"]


def _run_job(job: Job) -> list[EpisodeOutcome]:
    fn_path, specs, num_envs = job
    if num_envs is None:
        return [_run_one((fn_path, s)) for s in specs]
    return [_checked(o, s) for o, s in zip(orchard_episodes(list(specs), num_envs), specs)]


def batchable(spec: EpisodeSpec) -> bool:
    """Whether ``spec`` can run on a batched env: a learned method (a stateless deterministic actor), no video."""
    return spec.method in LEARNED and not spec.record_video


def make_jobs(specs: Sequence[EpisodeSpec], fn_path: str, envs_per_worker: int, workers: int) -> list[Job]:
    """Group the batchable specs by (method, scenario, checkpoint, options), one job per group on a batched
    env of up to ``envs_per_worker`` envs (a queue: more specs than envs reuse the slots); fewer groups than
    ``workers`` are split in parts so every worker has one. Every other spec (videos, the expert, RRT) is a
    job of its own. Jobs are in the spec order of their first spec; ``run_evaluation`` puts the outcomes back
    in spec order."""
    singles: list[tuple[int, Job]] = []
    groups: dict[tuple, list[EpisodeSpec]] = {}
    first: dict[tuple, int] = {}
    for i, s in enumerate(specs):
        if envs_per_worker > 1 and batchable(s):
            key = (s.method, s.scenario, s.checkpoint, repr(sorted(dict(s.options).items())))
            groups.setdefault(key, []).append(s)
            first.setdefault(key, i)
        else:
            singles.append((i, (fn_path, (s,), None)))
    batched: list[tuple[int, Job]] = []
    parts = -(-max(1, workers) // max(1, len(groups)))  # ceil(workers / groups)
    for key, group in groups.items():
        size = -(-len(group) // parts)
        for k in range(0, len(group), size):
            chunk = tuple(group[k: k + size])
            batched.append((first[key], (fn_path, chunk, min(envs_per_worker, len(chunk)))))
    return [j for _, j in sorted(singles + batched, key=lambda t: t[0])]


def dispatch_order(jobs: Sequence[Job]) -> list[Job]:
    """Longest jobs first, so that no worker is left running a long job alone at the end (LPT scheduling): the
    batched jobs by number of episodes, then the filmed single episodes (unbatched, rendered), then the rest (the
    planners' short episodes), each group in its original order. Only the dispatch changes: outcomes go back to
    spec order."""
    def rank(job: Job) -> tuple[int, int]:
        _, specs, num_envs = job
        if num_envs is not None:
            return 0, -len(specs)
        return (1, 0) if any(s.record_video for s in specs) else (2, 0)
    return sorted(jobs, key=rank)  # stable


def _checked(out: EpisodeOutcome, spec: EpisodeSpec) -> EpisodeOutcome:
    r = out.record
    if (r.method, r.scenario, r.seed) != (spec.method, spec.scenario, spec.seed):
        raise ValueError(
            f"episode function returned a record for {(r.method, r.scenario, r.seed)}, "
            f"asked for {(spec.method, spec.scenario, spec.seed)}"
        )
    return out


def _run_on_ray(fn_path: str, jobs: list[Job], workers: int, address: str | None, bar) -> list[list[EpisodeOutcome]]:
    """Fan the jobs out over Ray tasks (a local instance, or the cluster at ``address``), at most
    ``workers`` at a time; results come back in job order."""
    try:
        import ray
    except ImportError as e:
        raise RuntimeError(f"backend='ray' needs ray (pip install -e .[distributed]): {e}") from e
    from pushavoid_trl.distributed import ray_runtime_env

    runtime_env = ray_runtime_env(fn_path.split(":")[0])  # py_modules: the workers import the driver's code
    if not ray.is_initialized():
        kw = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(runtime_env=runtime_env, ignore_reinit_error=True, **kw)
    task = ray.remote(num_cpus=1)(_run_job)
    pending, results, nxt = {}, {}, 0
    while nxt < len(jobs) or pending:
        while nxt < len(jobs) and len(pending) < workers:
            pending[task.remote(jobs[nxt])] = nxt
            nxt += 1
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            k = pending.pop(ref)
            results[k] = ray.get(ref)
            bar.update(len(results[k]))
    return [results[i] for i in range(len(jobs))]


def write_records(records: Sequence[EpisodeRecord], path: Path) -> Path:
    fields = list(records[0].as_dict())
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in records:
            w.writerow(r.as_dict())
    return path


def read_records(path: Path) -> list[EpisodeRecord]:
    """The inverse of :func:`write_records`: a ``records.csv`` back to ``EpisodeRecord`` rows."""
    b = lambda v: v == "True"  # noqa: E731  (csv writes bools as True/False)
    with open(path, newline="") as f:
        return [EpisodeRecord(r["method"], r["scenario"], int(r["seed"]), b(r["localized"]), b(r["grasped"]),
                              b(r["harvested"]), b(r["harmful_collision"]), float(r["time_s"]), int(r["steps"]),
                              float(r["planning_s"])) for r in csv.DictReader(f)]


def run_evaluation(cfg: Mapping, run_dir: str | Path, episode_fn: EpisodeFn | None = None) -> dict[str, Path]:
    """Run every episode, then write records.csv, the tables, figure12.png and the videos into ``run_dir``.

    ``episode_fn`` overrides ``cfg["episode_fn"]`` (a ``module:function`` path). With ``workers > 1`` the
    episodes run in spawned processes, which need the path form. With the default episode function and
    ``envs_per_worker > 1``, the learned methods' episodes without video run batched (:func:`orchard_episodes`,
    the same records as one env per episode); a custom episode function always runs per spec.
    """
    from tqdm.auto import tqdm

    from pushavoid_trl.evaluation.figures import figure12
    from pushavoid_trl.evaluation.tables import pooled_table, scenario_table, write_tables

    check_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    specs = make_specs(cfg)
    workers = int(cfg.get("workers", 1))
    fn_path = str(cfg.get("episode_fn", DEFAULT_EPISODE_FN))
    bar = tqdm(total=len(specs), desc="episodes", unit="ep")
    outcomes: list[EpisodeOutcome] = []
    backend = str(cfg.get("backend", "process"))
    if backend not in ("process", "ray"):
        raise ValueError(f"backend={backend!r}; expected 'process' or 'ray'")
    # batching is orchard_episode's, on a batched env: a custom episode function keeps one call per spec
    default_fn = episode_fn is None and fn_path == DEFAULT_EPISODE_FN
    jobs = dispatch_order(make_jobs(specs, fn_path, int(cfg.get("envs_per_worker", 1)) if default_fn else 1, workers))
    if episode_fn is not None:
        for spec in specs:
            outcomes.append(_checked(episode_fn(spec), spec))
            bar.update()
    else:
        if workers == 1:
            results = []
            for job in jobs:
                results.append(_run_job(job))
                bar.update(len(results[-1]))
        elif backend == "ray":
            results = _run_on_ray(fn_path, jobs, workers, cfg.get("ray_address"), bar)
        else:
            results = []
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
                for out in ex.map(_run_job, jobs):  # map keeps the job order
                    results.append(out)
                    bar.update(len(out))
        by_spec = {id(s): o for job, outs in zip(jobs, results) for s, o in zip(job[1], outs)}
        outcomes = [by_spec[id(s)] for s in specs]  # back in spec order: records.csv as before
    bar.close()

    records = [o.record for o in outcomes]
    methods, scenarios = list(cfg["methods"]), list(cfg["scenarios"])
    paths = {"records.csv": write_records(records, run_dir / "records.csv")}
    rows = [dict(method=s.method, scenario=s.scenario, trial=s.trial, seed=s.seed, **o.planner)
            for s, o in zip(specs, outcomes) if o.planner is not None]
    if rows:  # why each RRT episode ended: no path versus a path and a missed grasp (docs/rrt_connect.md)
        with open(run_dir / "planner.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        paths["planner.csv"] = run_dir / "planner.csv"
    kw = dict(methods=methods, reference=cfg["reference"], alpha=float(cfg.get("alpha", 0.05)),
              time_basis=cfg["time_basis"])
    paths |= write_tables(records, run_dir, scenarios=scenarios, **kw)
    t3 = scenario_table(records, methods, scenarios, cfg["time_basis"])
    pooled = pooled_table(records, **kw)
    paths["figure12.png"] = figure12(t3, pooled, run_dir / "figure12.png", methods, scenarios)
    paths |= _write_episode_files(specs, outcomes, run_dir, fps=float(cfg.get("video_fps", 10)))
    return paths


def _write_episode_files(specs: Sequence[EpisodeSpec], outcomes: Sequence[EpisodeOutcome], run_dir: Path,
                         fps: float) -> dict[str, Path]:
    """``videos/<method>_<scenario>.{mp4,gif}`` and ``videos/<method>_<scenario>_map.ply`` (the final map) of
    every video episode; one warning for all episodes whose third-person view was skipped."""
    import os

    from pushavoid_trl.evaluation.figures import video_extension, write_episode_video
    from pushavoid_trl.evaluation.video import warn_once
    from pushavoid_trl.gaussians.ply import export_ply

    paths, notes = {}, []
    for spec, out in zip(specs, outcomes):
        if not spec.record_video:
            continue
        stem = f"videos/{spec.method}_{spec.scenario}"
        if out.video is not None:
            name = stem + str(out.video_suffix)
            target, tmp = run_dir / name, run_dir / f"{stem}.part{out.video_suffix}"
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(out.video)
            os.replace(tmp, target)  # a complete file or none
            paths[name] = target
        elif out.camera_frames:  # an episode function that returns frames (two-panel video)
            name = stem + video_extension()
            paths[name] = write_episode_video(out.camera_frames, out.map_frames, run_dir / name, fps=fps)
        if out.final_map is not None:
            paths[stem + "_map.ply"] = export_ply(out.final_map, run_dir / f"{stem}_map.ply")
        if out.video_note and out.video_note not in notes:
            notes.append(out.video_note)
    for note in notes:
        warn_once(note)
    return paths


# --------------------------------------------------------------------------------------------------
# The real episode: orchard env + the method's policy
# --------------------------------------------------------------------------------------------------


def _import(module: str, name: str, what: str):
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise RuntimeError(
            f"the evaluation needs {what} ({module}.{name}), which cannot be imported: {e}. "
            "The evaluator does not make up results; plug an episode function with episode_fn=module:function."
        ) from e


LOCALIZED_KEY = ("eval", "localized")  # a kept step's flag: the map holds the fruit (the paper counts those trials)


def kept_step(nxt: TensorDictBase) -> TensorDict:
    """What an evaluation keeps of a step's ``next`` for the episode's record (``record_from_rollout``): the info
    flags, ``done`` and ``eval/localized``, not the map (a 600-step history of a 16k-Gaussian map would not fit).
    Any batch size; the tensors are the step's own, so clone the result to keep it past the step."""
    from tensordict import TensorDict

    b = nxt.batch_size
    localized = TensorDict(localized=fruit_seen(nxt["gaussians"]).reshape(*b, 1), batch_size=b)
    return TensorDict(next=TensorDict(info=nxt["info"], done=nxt["done"], eval=localized, batch_size=b),
                      batch_size=b)


def policy_options(spec: EpisodeSpec) -> dict:
    """What ``load_policy`` takes beside the method, env and checkpoint for ``spec``: an RRT method's planner block,
    a method's ``LowGrasp`` arguments, whether it places directly (``DirectPlace``), its ``LoopBreak`` arguments."""
    out = {"planner": dict(spec.planner)} if spec.method in RRT_METHODS else {}
    if spec.low_grasp is not None:
        out["low_grasp"] = dict(spec.low_grasp)
    if spec.direct_place:
        out["direct_place"] = True
    if spec.loop_break is not None:
        out["loop_break"] = dict(spec.loop_break)
    return out


def orchard_episode(spec: EpisodeSpec) -> EpisodeOutcome:
    """One episode of ``spec.method`` in the orchard scenario, seeded by ``spec.seed``.

    The env is ``pushavoid_trl.evaluation.methods.make_method_env(method, scenario, seed, **episode options)``: the
    whole pipeline, shielded or not as the method runs in the paper, plus what the checkpoint's actor reads
    (``methods.checkpoint_env_options(checkpoint)``, e.g. ``primitive_history``); the policy is
    ``pushavoid_trl.evaluation.methods.load_policy(method, env=, checkpoint=, seed=)`` (learned actors from their
    checkpoints; RRT-Connect and the expert built for the episode). The episode ends at the env's done, at
    ``max_steps``, or when the policy writes ``planner/done``.
    """
    import tempfile

    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from pushavoid_trl.evaluation.seeding import seed_pipeline
    from pushavoid_trl.evaluation.video import EpisodeRecorder, video_extension
    from pushavoid_trl.gaussians.ply import valid_gaussians

    make_env = _import("pushavoid_trl.evaluation.methods", "make_method_env", "the pipeline for each method")
    load_policy = _import("pushavoid_trl.evaluation.methods", "load_policy", "the agents' policy loader")
    if spec.checkpoint is not None and not Path(spec.checkpoint).is_file():
        raise FileNotFoundError(f"{spec.method}: checkpoint {spec.checkpoint} does not exist")
    actor_options = _import("pushavoid_trl.evaluation.methods", "checkpoint_env_options", "the actor's env inputs")
    env = make_env(spec.method, spec.scenario, spec.seed, **{**actor_options(spec.checkpoint), **dict(spec.options)})
    policy = load_policy(spec.method, env=env, checkpoint=spec.checkpoint, seed=spec.seed, **policy_options(spec))
    steps, video, nxt = [], {}, None
    tmp = tempfile.TemporaryDirectory(prefix="episode_video_") if spec.record_video else None
    recorder = (EpisodeRecorder(env, Path(tmp.name) / f"episode{video_extension()}", method=spec.method,
                                scenario=spec.scenario, fps=spec.video_fps,
                                warn=False) if spec.record_video else None)
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            seed_pipeline(env, spec.seed, scene=False)  # detector noise, map subsampling: the trial's, per method
            td = env.reset()
            for _ in range(spec.max_steps):
                td = env.step(policy(td))
                nxt = td["next"]
                keep = kept_step(nxt).clone()
                if ("planner", "time_s") in td.keys(True):
                    keep["planner"] = td["planner"].clone()
                steps.append(keep)
                if recorder is not None:
                    recorder.add(td, nxt, len(steps))
                if bool(nxt["done"].any()) or bool(td.get(("planner", "done"), torch.zeros(1)).any()):
                    break
                td = step_mdp(td)
        if recorder is not None:
            path = recorder.close()
            video = dict(video=path.read_bytes() if path else None, video_suffix=path.suffix if path else None,
                         video_note=recorder.reason,
                         final_map=valid_gaussians(nxt["gaussians"]) if nxt is not None else None)
    finally:
        if recorder is not None:
            recorder.abort()
            tmp.cleanup()
        env.close()
    rollout = torch.stack(steps)
    record = record_from_rollout(rollout, method=spec.method, scenario=spec.scenario,
                                 seed=spec.seed, localized_key=LOCALIZED_KEY)
    info = None
    if ("planner", "reason") in rollout.keys(True):
        from pushavoid_trl.planners.rrt_connect import REASONS

        last = rollout[-1]["planner"]
        info = dict(failed=bool(last["failed"].any()), reason=REASONS[int(last["reason"].reshape(-1)[0])] or "none",
                    n_plans=int(last["n_plans"].reshape(-1)[0]), planning_s=float(rollout["planner", "time_s"].sum()))
        if "blockers" in last.keys():  # Gaussians blocking the goal set, per map class (a diagnostic)
            info |= dict(zip(("block_other", "block_fruit", "block_flexible", "block_rigid"),
                             (int(v) for v in last["blockers"].reshape(-1)[:4])))
    return EpisodeOutcome(record, planner=info, **video)


def episode_queue(env, policy, seeds: Sequence[int], max_steps: Sequence[int], keep: Callable,
                  on_assign: Callable[[int, int], None] | None = None) -> Iterator[tuple[int, TensorDictBase]]:
    """Run episode ``k`` (seed ``seeds[k]``, at most ``max_steps[k]`` steps) for every ``k`` on one batched env,
    ``env.batch_size[0]`` at a time, and yield ``(k, its steps stacked)`` as each ends.

    A queue: each env slot takes the next episode, is seeded for it (``seeding.seed_slot``) and reset alone (a
    ``_reset`` mask); all slots step together under ``policy``; a slot whose episode ends (done, or its
    ``max_steps``) yields it and takes the next. Slots with no episode left step on, ignored, and are reset when
    done, so no done env is ever stepped. ``keep(td)`` picks, once per step for all envs, what a step keeps of the
    stepped TensorDict (batch ``(n,)``); row ``i`` of it goes to env ``i``'s episode. The evaluator's batched
    trials and the expert's batched demos (``recipes/collect_expert.py``) both run through it. ``on_assign(i, k)``,
    if given, is called when env slot ``i`` takes episode ``k``, before its reset (a policy with per-episode random
    state reseeds slot ``i`` there).
    """
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from pushavoid_trl.evaluation.seeding import seed_slot

    n = int(env.batch_size[0])
    slot: list[int | None] = [None] * n  # the episode each env runs, None once the queue is empty
    steps: list[list] = [[] for _ in range(n)]
    queue = iter(range(len(seeds)))

    def assign(i: int) -> None:
        slot[i] = next(queue, None)
        steps[i] = []
        if slot[i] is not None:
            seed_slot(env, i, seeds[slot[i]])
            if on_assign is not None:
                on_assign(i, slot[i])

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(n):
            assign(i)
        td = env.reset()
        while any(k is not None for k in slot):
            td = env.step(policy(td))
            done = td["next", "done"].reshape(n, -1).any(-1)
            kept = keep(td)
            reset = torch.zeros(n, dtype=torch.bool)
            for i in range(n):
                if slot[i] is None:
                    reset[i] = bool(done[i])  # an idle env: only never step it while done
                    continue
                steps[i].append(kept[i].clone())
                if bool(done[i]) or len(steps[i]) >= max_steps[slot[i]]:
                    yield slot[i], torch.stack(steps[i])
                    assign(i)
                    reset[i] = True
            if not any(k is not None for k in slot):
                break
            td = step_mdp(td)
            if bool(reset.any()):
                td["_reset"] = reset[:, None]
                td = env.reset(td)


def orchard_episodes(specs: Sequence[EpisodeSpec], num_envs: int) -> list[EpisodeOutcome]:
    """The episodes of ``specs`` (one learned method, one scenario, no video) on one batched env of
    ``min(num_envs, len(specs))`` envs: the same records as :func:`orchard_episode` run on each spec.

    The specs run through :func:`episode_queue` under the one policy (a stateless deterministic actor, so
    batching it changes nothing but float rounding). Outcomes come back in the order of ``specs``.
    """
    specs = list(specs)
    if not specs:
        return []
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
    s0 = specs[0]
    for s in specs:
        if not batchable(s):
            raise ValueError(f"orchard_episodes runs learned methods without video; got {s.method!r} "
                             f"(record_video={s.record_video}): use orchard_episode")
        if (s.method, s.scenario, s.checkpoint, dict(s.options), s.low_grasp, s.direct_place, s.loop_break) != (
                s0.method, s0.scenario, s0.checkpoint, dict(s0.options), s0.low_grasp, s0.direct_place,
                s0.loop_break):
            raise ValueError(f"orchard_episodes wants one method, scenario, checkpoint, options, low_grasp, "
                             f"direct_place and loop_break; got "
                             f"{(s0.method, s0.scenario)} and {(s.method, s.scenario)}")
    if s0.checkpoint is not None and not Path(s0.checkpoint).is_file():
        raise FileNotFoundError(f"{s0.method}: checkpoint {s0.checkpoint} does not exist")
    make_env = _import("pushavoid_trl.evaluation.methods", "make_method_env", "the pipeline for each method")
    load_policy = _import("pushavoid_trl.evaluation.methods", "load_policy", "the agents' policy loader")
    n = min(num_envs, len(specs))
    actor_options = _import("pushavoid_trl.evaluation.methods", "checkpoint_env_options", "the actor's env inputs")
    env = make_env(s0.method, s0.scenario, s0.seed, num_envs=n,
                   **{**actor_options(s0.checkpoint), **dict(s0.options)})
    policy = load_policy(s0.method, env=env, checkpoint=s0.checkpoint, seed=s0.seed, **policy_options(s0))
    outcomes: list[EpisodeOutcome | None] = [None] * len(specs)

    try:
        for k, rollout in episode_queue(env, policy, [s.seed for s in specs], [s.max_steps for s in specs],
                                        lambda td: kept_step(td["next"])):
            spec = specs[k]
            outcomes[k] = EpisodeOutcome(record_from_rollout(rollout, method=spec.method, scenario=spec.scenario,
                                                             seed=spec.seed, localized_key=LOCALIZED_KEY))
    finally:
        env.close()
    return outcomes  # type: ignore[return-value]
