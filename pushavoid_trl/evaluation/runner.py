"""The evaluation loop behind ``recipes/evaluate.py``: paired trials, episodes, every output file.

Episodes come from an *episode function* ``EpisodeSpec -> EpisodeOutcome``. The default,
:func:`orchard_episode`, runs the real orchard env with the method's policy; it fails with an error that names
what is missing when the env or the agents cannot be imported, so the evaluator never makes up results. Tests
plug their own function (``episode_fn=module:function`` in the config, or the ``episode_fn`` argument).
"""
from __future__ import annotations

import csv
import importlib
import zlib
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import multiprocessing as mp
import numpy as np

from pushavoid_trl.algorithms import LEARNED as _ALGORITHMS
from pushavoid_trl.evaluation.methods import RRT_METHODS  # these take the config's ``planner.<method>`` block
from pushavoid_trl.evaluation.metrics import TIME_BASES, EpisodeRecord, fruit_seen, record_from_rollout

LEARNED = _ALGORITHMS  # these load a checkpoint; the registry (pushavoid_trl.algorithms) lists them
# rrt_connect_push: the earlier RRT baseline (planned pre-grasp, straight final approach), an extra; not default
METHODS = (*LEARNED, "rrt_connect", "expert", "rrt_connect_push")
SCENARIOS = ("single_flexible", "multi_flexible", "rigid", "hybrid")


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


def make_specs(cfg: Mapping) -> list[EpisodeSpec]:
    """Every (method, scenario, trial) episode; trial i of a scenario has the same scene for all methods."""
    ckpt_dir = Path(cfg.get("checkpoints_dir", "assets/checkpoints"))
    overrides = dict(cfg.get("checkpoints") or {})
    specs = []
    for s in cfg["scenarios"]:
        for i in range(int(cfg["trials"])):
            seed = paired_seed(int(cfg["seed"]), s, i)
            for m in cfg["methods"]:
                ckpt = overrides.get(m) or (str(ckpt_dir / f"{m}.pt") if m in LEARNED else None)
                specs.append(EpisodeSpec(m, s, i, seed, int(cfg["max_steps"]), ckpt,
                                         bool(cfg.get("video", True)) and i == 0, dict(cfg.get("episode") or {}),
                                         planner=dict((cfg.get("planner") or {}).get(m) or {}) if m in RRT_METHODS else {},
                                         video_fps=float(cfg.get("video_fps", 10))))
    return specs


def _run_one(args: tuple[str, EpisodeSpec]) -> EpisodeOutcome:
    fn_path, spec = args
    return _checked(resolve(fn_path)(spec), spec)


def _checked(out: EpisodeOutcome, spec: EpisodeSpec) -> EpisodeOutcome:
    r = out.record
    if (r.method, r.scenario, r.seed) != (spec.method, spec.scenario, spec.seed):
        raise ValueError(
            f"episode function returned a record for {(r.method, r.scenario, r.seed)}, "
            f"asked for {(spec.method, spec.scenario, spec.seed)}"
        )
    return out


def _run_on_ray(fn_path: str, specs: list[EpisodeSpec], workers: int, address: str | None, bar) -> list[EpisodeOutcome]:
    """Fan the episodes out over Ray tasks (a local instance, or the cluster at ``address``), at most
    ``workers`` at a time; results come back in spec order."""
    try:
        import ray
    except ImportError as e:
        raise RuntimeError(f"backend='ray' needs ray (pip install -e .[distributed]): {e}") from e
    from pushavoid_trl.distributed import ray_runtime_env

    runtime_env = ray_runtime_env(fn_path.split(":")[0])  # py_modules: the workers import the driver's code
    if not ray.is_initialized():
        kw = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(runtime_env=runtime_env, ignore_reinit_error=True, **kw)
    task = ray.remote(num_cpus=1)(_run_one)
    pending, results, nxt = {}, {}, 0
    while nxt < len(specs) or pending:
        while nxt < len(specs) and len(pending) < workers:
            pending[task.remote((fn_path, specs[nxt]))] = nxt
            nxt += 1
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            results[pending.pop(ref)] = ray.get(ref)
            bar.update()
    return [results[i] for i in range(len(specs))]


def write_records(records: Sequence[EpisodeRecord], path: Path) -> Path:
    fields = list(records[0].as_dict())
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in records:
            w.writerow(r.as_dict())
    return path


def run_evaluation(cfg: Mapping, run_dir: str | Path, episode_fn: EpisodeFn | None = None) -> dict[str, Path]:
    """Run every episode, then write records.csv, the tables, figure12.png and the videos into ``run_dir``.

    ``episode_fn`` overrides ``cfg["episode_fn"]`` (a ``module:function`` path). With ``workers > 1`` the
    episodes run in spawned processes, which need the path form.
    """
    from tqdm.auto import tqdm

    from pushavoid_trl.evaluation.figures import figure12
    from pushavoid_trl.evaluation.tables import pooled_table, scenario_table, write_tables

    check_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    specs = make_specs(cfg)
    workers = int(cfg.get("workers", 1))
    fn_path = str(cfg.get("episode_fn", "pushavoid_trl.evaluation.runner:orchard_episode"))
    bar = tqdm(total=len(specs), desc="episodes", unit="ep")
    outcomes: list[EpisodeOutcome] = []
    backend = str(cfg.get("backend", "process"))
    if backend not in ("process", "ray"):
        raise ValueError(f"backend={backend!r}; expected 'process' or 'ray'")
    if workers == 1 or episode_fn is not None:
        fn = episode_fn or resolve(fn_path)
        for spec in specs:
            outcomes.append(_checked(fn(spec), spec))
            bar.update()
    elif backend == "ray":
        outcomes = _run_on_ray(fn_path, specs, workers, cfg.get("ray_address"), bar)
    else:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for out in ex.map(_run_one, [(fn_path, s) for s in specs]):  # map keeps the spec order
                outcomes.append(out)
                bar.update()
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


def orchard_episode(spec: EpisodeSpec) -> EpisodeOutcome:
    """One episode of ``spec.method`` in the orchard scenario, seeded by ``spec.seed``.

    The env is ``pushavoid_trl.evaluation.methods.make_method_env(method, scenario, seed, **episode options)``: the
    whole pipeline, shielded or not as the method runs in the paper; the policy is
    ``pushavoid_trl.evaluation.methods.load_policy(method, env=, checkpoint=, seed=)`` (learned actors from their
    checkpoints; RRT-Connect and the expert built for the episode). The episode ends at the env's done, at
    ``max_steps``, or when the policy writes ``planner/done``.
    """
    import tempfile

    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from pushavoid_trl.evaluation.seeding import seed_pipeline
    from pushavoid_trl.evaluation.video import EpisodeRecorder, video_extension
    from pushavoid_trl.gaussians.ply import valid_gaussians

    make_env = _import("pushavoid_trl.evaluation.methods", "make_method_env", "the pipeline for each method")
    load_policy = _import("pushavoid_trl.evaluation.methods", "load_policy", "the agents' policy loader")
    if spec.checkpoint is not None and not Path(spec.checkpoint).is_file():
        raise FileNotFoundError(f"{spec.method}: checkpoint {spec.checkpoint} does not exist")
    env = make_env(spec.method, spec.scenario, spec.seed, **dict(spec.options))
    extra = {"planner": dict(spec.planner)} if spec.method in RRT_METHODS else {}
    policy = load_policy(spec.method, env=env, checkpoint=spec.checkpoint, seed=spec.seed, **extra)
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
                # keep the info flags, not the map: a 600-step history of a 16k-Gaussian map would not fit
                keep = TensorDict(
                    next=TensorDict(info=nxt["info"].clone(), done=nxt["done"].clone(),
                                    eval=TensorDict(localized=fruit_seen(nxt["gaussians"]).reshape(1))),
                )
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
                                 seed=spec.seed, localized_key=("eval", "localized"))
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
