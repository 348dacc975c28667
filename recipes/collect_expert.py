"""Collect push-and-grasp expert demonstrations into a TorchRL ``ReplayBuffer`` on ``LazyMemmapStorage``.

    python recipes/collect_expert.py episodes=600 scenarios=[random] out_dir=data/expert

Two cores, two shards, then one buffer (episode indices and seeds are global, so the merge is the same data
one process would have written)::

    python recipes/collect_expert.py first_episode=0   episodes=300 out_dir=data/expert/random_0 &
    python recipes/collect_expert.py first_episode=300 episodes=600 out_dir=data/expert/random_1
    python recipes/collect_expert.py +merge=[data/expert/random_0,data/expert/random_1] out_dir=data/expert/random

The full pipeline's expert demos run ``num_envs`` (8) envs of one scenario batched in one process
(``pushavoid_trl.make_env(..., num_envs=N)``, one :class:`~pushavoid_trl.modules.expert.BatchedExpert`, a slot
that finishes takes the next episode): the per-step cost of perception, map, render and shield is paid once for
all N. Episode ``i`` is seeded alike either way (scene ``seed + i``, the k-th seeded transform ``seed + i + k``),
so it does not depend on the episodes collected before it or beside it.

Self-imitation demonstrations (``learner=<actor checkpoint> labels=learner``): the learner drives, batched like the
expert, and its own executed preference vector is the label (``expert_index``: the primitive the shield ran).
``explore_eps`` of its steps hand the top preference to a random other feasible Cartesian move
(:class:`~pushavoid_trl.modules.exploration.EpisodeSeededSwitch`, seeded per episode), and ``scene_repeats=K``
runs each scene K times (episode ``i`` plays scene ``seed + i // K``), so that a scene the greedy learner gets wrong
also has explored rollouts. With ``only_successful`` and BC's ``algo.bc.clean_demos_only``, BC then clones the
learner's own clean harvests (filtered BC, or self-imitation, Oh et al. 2018)::

    python recipes/collect_expert.py learner=assets/checkpoints/bc.pt labels=learner explore_eps=0.05 \
        scene_repeats=4 seed=5000000 episodes=400 scenarios=[single_flexible,multi_flexible,rigid,hybrid] \
        out_dir=data/self/lab400

``direct_place=true`` carries each held fruit under :class:`~pushavoid_trl.modules.direct_place.DirectPlace`
(straight to the bin, unexplored), so the demos show the learner's own approach and the short place.
``low_grasp=true`` runs the learner under :class:`~pushavoid_trl.modules.low_grasp.LowGrasp`: its first close on the
fruit waits for the lowering steps, so the demos show the lower close (a rule of ``proprio`` alone, so BC can learn it;
the fine-tune on one such round made 5 more clean harvests of 160 but 6 fewer harvests, docs/agents.md "Session 41").

Each stored transition carries the configured keys plus ``episode`` and ``seed``. The buffer lives in
``out_dir/buffer`` (TorchRL's ``dumps`` layout, refreshed after every stored episode, so an interrupted run keeps
what it finished); ``out_dir/episodes.csv`` has one row per attempted episode (seed, scenario, harvested, steps).
A rerun with ``resume=true`` counts the completed episodes from those files and continues with the next seed.
The success rate goes to a TorchRL ``CSVLogger`` under ``out_dir/logs`` and to the progress bar.

DAgger rounds (``learner=<actor checkpoint>``): the learner drives and the expert labels every visited state
(:class:`~pushavoid_trl.modules.dagger.ExpertLabelledPolicy`; ``expert_share`` of the steps execute the expert).
The stored ``action`` is then the expert's label, not the executed action, and ``expert_executed`` says which
steps executed it: such a folder trains BC (``algo.bc.dagger_paths``), never a critic::

    python recipes/collect_expert.py learner=assets/checkpoints/bc.pt expert_share=0.25 only_successful=false \
        first_episode=1000 episodes=1100 out_dir=data/dagger/round1

Hand-over demonstrations (``learner=<actor checkpoint> handover=[low, high]``): the learner drives for ``k`` steps
(drawn per episode in ``[low, high]``, seeded), then the expert takes over, plans afresh from the state the learner
left (:class:`~pushavoid_trl.modules.dagger.HandoverPolicy`; with its lookahead on, the default, it first rehearses
its variants from that state, ``PushAndGraspExpert.replay_history``) and drives to the end. Only its steps are stored,
each label the action it executed, so BC sees how the expert recovers from the learner's own drift
(``algo.bc.dagger_paths``). ``handover=caged`` hands over instead at the first step a branch is in the finger cage
(:class:`~pushavoid_trl.modules.dagger.TriggeredHandoverPolicy`): demonstrations of what to do once the cage holds a
branch, for an actor with the cage sensor (``cage_sensor=true``)::

    python recipes/collect_expert.py learner=runs/bc/actor.pt handover=[20,300] seed=7000 episodes=80 \
        scenarios=[single_flexible,multi_flexible,rigid,hybrid] out_dir=data/handover/lab80

Noise-injected demonstrations (DART, Laskey et al. 2017; ``perturb_share=p``): the expert drives, but a seeded
share ``p`` of its steps execute a uniformly random Cartesian primitive instead, and every step stores the
expert's label. The expert stays in control (its waypoint tracking is closed-loop on the TCP, so a 1 cm nudge
leaves its plan valid, unlike a learner that drives it off), and BC sees how the expert recovers from the small
errors a cloned actor makes. Such a folder is BC data too (``algo.bc.dagger_paths``); measured, 320 episodes
at p = 0.2 lowered BC's validation harvest (docs/agents.md, "Session 8")::

    python recipes/collect_expert.py perturb_share=0.2 first_episode=3000 episodes=3160 \
        scenarios=[single_flexible,multi_flexible,rigid,hybrid,rigid,hybrid] out_dir=data/dart/lab320_0
"""
from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, ReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

import pushavoid_trl
from pushavoid_trl.algorithms.ae_td3 import DEMO_CAMERA_FILE, check_demo_camera, demo_camera_pitch
from pushavoid_trl.envs import make_orchard_env, orchard_base
from pushavoid_trl.envs.orchard.entities import check_camera_pitch, same_camera_pitch
from pushavoid_trl.envs.orchard.scenarios import MIXTURES, SCENARIOS
from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_actor
from pushavoid_trl.evaluation.runner import episode_queue
from pushavoid_trl.evaluation.seeding import seed_pipeline
from pushavoid_trl.modules.dagger import ExpertLabelledPolicy, HandoverPolicy, TriggeredHandoverPolicy, check_handover
from pushavoid_trl.modules.expert import BatchedExpert, ExpertConfig, PushAndGraspExpert
from pushavoid_trl.modules.direct_place import DirectPlace
from pushavoid_trl.modules.low_grasp import LowGrasp
from pushavoid_trl.modules.exploration import EpisodeSeededSwitch
from pushavoid_trl.modules.random_policy import RandomPolicy
from pushavoid_trl.pipeline import REPLAY_EXCLUDED_KEYS
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY, ENTRAPMENT_KEY, cage_sensor_kind

CSV_FIELDS = ("episode", "seed", "scenario", "harvested", "steps", "entrapment_steps", "severe_entrapment_steps",
              "rigid_contact_steps")
CAGED = "caged"  # handover=caged: the expert takes over at the first step a branch is in the finger cage
NEVER = REPLAY_EXCLUDED_KEYS  # camera/*, gaussians/*, info/*, ...: the one list replay buffers never store


def _key(k: str) -> tuple[str, ...] | str:
    parts = tuple(k.split("/"))
    return parts if len(parts) > 1 else parts[0]


def check_config(cfg) -> None:
    if not isinstance(cfg.episodes, int) or cfg.episodes <= 0:
        raise ValueError(f"episodes must be a positive int, got {cfg.episodes!r}")
    bad = [s for s in cfg.scenarios if s not in SCENARIOS]
    if not cfg.scenarios or bad:
        raise ValueError(f"scenarios: unknown {bad or '(empty)'}; known {list(SCENARIOS)}")
    only = cfg.get("only_scenarios", None)
    if only is not None and (not only or any(s not in cfg.scenarios for s in only)):
        raise ValueError(f"only_scenarios: {list(only)} must be a non-empty subset of scenarios={list(cfg.scenarios)}")
    bad = [k for k in cfg.store_keys if set(str(k).split("/")[:2]) & set(NEVER)]
    if bad:
        raise ValueError(f"store_keys: {bad} must not be stored ({', '.join(NEVER)} stay out of replay buffers)")
    if cfg.pipeline not in ("full", "raw"):
        raise ValueError(f"pipeline must be 'full' (perception + shield) or 'raw' (the bare env), got {cfg.pipeline!r}")
    if _stores_cage_sensor(cfg) and cfg.pipeline != "full":
        raise ValueError("cage_sensor: the sensor is a key of the full pipeline (pipeline=full)")
    if not isinstance(cfg.first_episode, int) or not 0 <= cfg.first_episode < cfg.episodes:
        raise ValueError(f"first_episode must be an int in [0, episodes={cfg.episodes}), got {cfg.first_episode!r}")
    if cfg.get("learner"):
        if not Path(str(cfg.learner)).is_file():
            raise ValueError(f"learner={str(cfg.learner)!r} is not an actor checkpoint file")
        if cfg.pipeline != "full":
            raise ValueError("learner: a DAgger round needs pipeline=full (the learner reads the 425-d observation)")
        if cfg.only_successful and not cfg.get("handover") and cfg.get("labels", "expert") != "learner":
            raise ValueError("learner: a DAgger round keeps every episode (its failures hold the states BC lacks); "
                             "pass only_successful=false")
    if cfg.get("handover") is not None:
        if not cfg.get("learner"):
            raise ValueError("handover: the learner drives until the hand-over; pass learner=<actor checkpoint>")
        if cfg.handover != CAGED:
            try:
                check_handover(cfg.handover)
            except ValueError as e:
                raise ValueError(f"{e}, or {CAGED!r} (the expert takes over when a branch first enters the cage)") \
                    from None
    if not 0.0 <= float(cfg.get("expert_share", 1.0)) <= 1.0:
        raise ValueError(f"expert_share must lie in [0, 1], got {cfg.expert_share!r}")
    perturb = cfg.get("perturb_share", 0.0)
    if not isinstance(perturb, (int, float)) or not 0.0 <= float(perturb) < 1.0:
        raise ValueError(f"perturb_share must lie in [0, 1), got {perturb!r}")
    if perturb and cfg.get("learner"):
        raise ValueError("perturb_share and learner both replace the expert's executed action; pass one of them")
    if perturb and cfg.pipeline != "full":
        raise ValueError("perturb_share: noise-injected demos need pipeline=full (the shield executes the perturbation)")
    n = cfg.get("num_envs", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"num_envs must be a positive int, got {n!r}")
    labels = cfg.get("labels", "expert")
    if labels not in ("expert", "learner"):
        raise ValueError(f"labels must be 'expert' or 'learner', got {labels!r}")
    if labels == "learner" and (not cfg.get("learner") or cfg.get("handover") is not None
                                or float(cfg.get("expert_share", 1.0)) != 1.0):
        raise ValueError("labels=learner: the learner drives and labels itself; pass learner=<actor checkpoint> "
                         "and no handover or expert_share")
    eps = cfg.get("explore_eps", 0.0)
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 <= float(eps) <= 1.0:
        raise ValueError(f"explore_eps must lie in [0, 1], got {eps!r}")
    if eps and labels != "learner":
        raise ValueError("explore_eps: only a learner that labels itself explores (labels=learner)")
    direct_place = cfg.get("direct_place", False)
    if not isinstance(direct_place, bool):
        raise ValueError(f"direct_place must be true or false, got {direct_place!r}")
    if direct_place and labels != "learner":
        raise ValueError("direct_place: only a learner that labels itself places under DirectPlace (labels=learner); "
                         "the expert's own option is expert={place: direct}")
    low_grasp = cfg.get("low_grasp", False)
    if not isinstance(low_grasp, bool):
        raise ValueError(f"low_grasp must be true or false, got {low_grasp!r}")
    if low_grasp and labels != "learner":
        raise ValueError("low_grasp: only a learner that labels itself closes under LowGrasp (labels=learner)")
    repeats = cfg.get("scene_repeats", 1)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"scene_repeats must be a positive int, got {repeats!r}")
    if repeats > 1 and labels != "learner":
        raise ValueError("scene_repeats: a scene replays the same episode unless the learner explores "
                         "(labels=learner explore_eps>0)")
    # before collect() records the camera in out_dir: a bad pitch must not leave a camera.json behind
    pitch = check_camera_pitch(cfg.get("camera_pitch_deg", 0.0))
    if cfg.get("learner"):
        learned = checkpoint_env_options(str(cfg.learner)).get("camera_pitch_deg", 0.0)
        if not same_camera_pitch(learned, pitch):
            raise ValueError(f"camera_pitch_deg={float(pitch):g}, but the learner {str(cfg.learner)!r} was trained "
                             f"with camera_pitch_deg={learned:g}: pass that")
    if cfg.max_transitions < cfg.max_steps:
        raise ValueError(f"max_transitions ({cfg.max_transitions}) must hold at least one episode ({cfg.max_steps})")


def expert_config(cfg) -> ExpertConfig:
    """``cfg.expert``: ExpertConfig fields (``{finger_push: false}`` is the paper's push from below); a field that
    ExpertConfig does not have is named (by ``ExpertConfig.from_mapping``)."""
    expert = cfg.get("expert")
    fields = OmegaConf.to_container(expert) if OmegaConf.is_config(expert) else dict(expert or {})
    try:
        return ExpertConfig.from_mapping(fields)
    except ValueError as e:
        raise ValueError(f"expert: {e}") from None


def make_buffer(path: Path, capacity: int) -> ReplayBuffer:
    return ReplayBuffer(storage=LazyMemmapStorage(capacity, scratch_dir=path / "storage"), batch_size=256)


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(f))


def select(rollout: TensorDict, keys: list, episode: int, seed: int) -> TensorDict:
    """One episode's rows as stored: ``keys`` (:func:`_stored_keys`), the label, the episode and scene seed."""
    if ("next", "shield", "action_index") in rollout.keys(True):  # a self-labelled learner (labels=learner)
        rollout = rollout.clone(False)
        # stored as the expert's index is, one per row, so that both kinds of collection merge
        rollout.set("expert_index", rollout["next", "shield", "action_index"].reshape(rollout.shape))
    out = rollout.select(*keys, strict=True).clone()
    if "expert_executed" in rollout.keys():  # a DAgger round: the stored action is the expert's label
        out.set("action", rollout["expert_action"].clone())
        out.set("expert_executed", rollout["expert_executed"].clone())
    n = rollout.shape[0]
    out.set("episode", torch.full((n,), episode, dtype=torch.int64))
    out.set("seed", torch.full((n,), seed, dtype=torch.int64))
    return out


def episode_scene(cfg, i: int) -> tuple[str, int]:
    """Episode ``i``'s scenario and scene seed: scene ``i // scene_repeats`` of the collection."""
    scene = i // int(cfg.get("scene_repeats", 1))
    return cfg.scenarios[scene % len(cfg.scenarios)], int(cfg.seed) + scene


def exploration_seed(cfg, i: int) -> int:
    """The seed of episode ``i``'s exploration draws (labels=learner): distinct per episode, from the config."""
    return int(np.random.SeedSequence([int(cfg.seed), i]).generate_state(1)[0])


def _self_labelled(cfg) -> bool:
    return cfg.get("labels", "expert") == "learner"


def _env_inputs(cfg) -> dict:
    """What ``make_env`` adds for the stored rows: the learner's own inputs (``checkpoint_env_options``), with
    ``cage_sensor=true`` (or ``geometry``) the oracle cage sensor for an actor that will read it
    (``algo.cage_sensor``), and the
    camera's ``camera_pitch_deg``."""
    inputs = checkpoint_env_options(cfg.get("learner") or None)
    if _stores_cage_sensor(cfg):
        inputs["cage_sensor"] = cfg.cage_sensor
    inputs["camera_pitch_deg"] = _camera_pitch(cfg)  # the camera out_dir/camera.json records
    return inputs


def _camera_pitch(cfg) -> float:
    return float(cfg.get("camera_pitch_deg", 0.0))


def write_demo_camera(out: Path, pitch: float) -> None:
    """Record the camera a folder's observations are seen with (``ae_td3.DEMO_CAMERA_FILE``), or refuse to add to
    a folder seen with another one."""
    if (out / "episodes.csv").exists() or (out / DEMO_CAMERA_FILE).exists():
        check_demo_camera(out, pitch, "out_dir")
    out.mkdir(parents=True, exist_ok=True)
    (out / DEMO_CAMERA_FILE).write_text(json.dumps({"camera_pitch_deg": float(pitch)}) + "\n")


def _stored_keys(cfg) -> list:
    """What the buffer stores of a step: ``store_keys``, and the cage sensor with ``cage_sensor=true``."""
    keys = [_key(k) for k in cfg.store_keys]
    return keys + [CAGE_SENSOR_KEY, ("next", CAGE_SENSOR_KEY)] if _stores_cage_sensor(cfg) else keys


def _stores_cage_sensor(cfg) -> bool:
    """``cage_sensor`` asks for either kind of sensor (a bad value is a ``ValueError`` naming the key)."""
    return cage_sensor_kind(cfg.get("cage_sensor", False)) is not None


def _episode_keys(cfg) -> list:
    """What a step keeps for the buffer: the stored keys, DAgger's labels and the per-step flags logged."""
    keys = _stored_keys(cfg)
    keys += [("next", "info", k) for k in ("harvested", "entrapment", "severe_entrapment", "rigid_contact")]
    if _self_labelled(cfg):  # the label is what the learner executed: the shield's index, written under next
        return [k for k in keys if k != "expert_index"] + [("next", "shield", "action_index")]
    if cfg.get("learner") or cfg.get("perturb_share", 0.0):
        keys += ["expert_action", "expert_executed"]
    return keys


def _seed_episode(env, seed: int) -> None:
    """Seed one unbatched env for an episode as :func:`~pushavoid_trl.evaluation.seeding.seed_slot` seeds a
    batched slot: the next reset draws seed ``seed``'s scene, and the k-th seeded transform gets ``seed + k``
    (detector noise, map subsampling), so a collection does not depend on the episodes before it."""
    orchard_base(env).seed_scene(seed)
    if isinstance(env, TransformedEnv):
        seed_pipeline(env, seed, scene=False)


def _single_env_episodes(cfg, expert_cfg, pending: list[tuple[int, str, int]]) -> Iterator[tuple]:
    """``(episode, scenario, seed, rollout)`` for each pending episode, one unbatched env per scenario: the raw
    pipeline, DAgger rounds and DART (their per-step draws are seeded per episode) and ``num_envs=1``."""
    envs, experts = {}, {}
    try:
        for i, scenario, seed in pending:
            if scenario not in envs:
                if cfg.pipeline == "full":
                    # perception and shield on: the stored observation is the 425-d state the actor sees, and
                    # the expert's graded preference vector is the action that the shield executes
                    envs[scenario] = pushavoid_trl.make_env(scenario, seed=cfg.seed, max_steps=cfg.max_steps,
                                                            shield=True, action="preference", **_env_inputs(cfg))
                    if cfg.get("learner") or cfg.get("perturb_share", 0.0):
                        # DAgger (the learner drives) or DART (random Cartesian steps): the expert labels
                        if cfg.get("learner"):
                            other, share = load_actor(str(cfg.learner), envs[scenario])[0], float(cfg.expert_share)
                        else:
                            other, share = RandomPolicy("one_hot", n=6), 1.0 - float(cfg.perturb_share)
                        if cfg.get("handover") is not None:
                            # the expert plans afresh at the hand-over; its lookahead (if on) rehearses from there
                            expert = PushAndGraspExpert(envs[scenario], action_key="expert_index",
                                                        pref_key="expert_action", config=expert_cfg)
                            if cfg.handover == CAGED:
                                experts[scenario] = TriggeredHandoverPolicy(expert, other, trigger_key=ENTRAPMENT_KEY)
                            else:
                                experts[scenario] = HandoverPolicy(expert, other, seed=int(cfg.seed),
                                                                   handover=check_handover(cfg.handover))
                        else:
                            expert = PushAndGraspExpert(envs[scenario], action_key="expert_index",
                                                        pref_key="expert_action", config=expert_cfg)
                            experts[scenario] = ExpertLabelledPolicy(expert, other, seed=int(cfg.seed),
                                                                     expert_share=share)
                    else:
                        experts[scenario] = PushAndGraspExpert(envs[scenario], action_key="expert_index",
                                                               pref_key="action", config=expert_cfg)
                else:
                    envs[scenario] = make_orchard_env(scenario, seed=cfg.seed, max_steps=cfg.max_steps,
                                                      render_camera=cfg.render_camera,
                                                      camera_pitch_deg=_camera_pitch(cfg))
                    experts[scenario] = PushAndGraspExpert(envs[scenario], config=expert_cfg)
            env, expert = envs[scenario], experts[scenario]
            _seed_episode(env, seed)
            if isinstance(expert, (ExpertLabelledPolicy, HandoverPolicy)):
                expert.manual_seed(seed)  # per episode: a resumed round draws the same steps and perturbations
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                r = env.rollout(cfg.max_steps, expert, break_when_any_done=True)
            yield i, scenario, seed, r.select(*_episode_keys(cfg), strict=False)
    finally:
        for env in envs.values():
            env.close()


def _batched_episodes(cfg, expert_cfg, pending: list[tuple[int, str, int]]) -> Iterator[tuple]:
    """``(episode, scenario, seed, rollout)`` for each pending episode, on one batched pipeline of
    ``min(num_envs, episodes left)`` envs per scenario (``make_env(..., num_envs=n)``, one
    :class:`BatchedExpert`), through ``runner.episode_queue``, the evaluator's queue of batched trials. The
    episodes come out in the order they end, each the same as on its own env."""
    keys = _episode_keys(cfg)
    groups: dict[str, list] = {}
    for ep in pending:
        groups.setdefault(ep[1], []).append(ep)
    for scenario, eps in groups.items():
        n = min(int(cfg.get("num_envs", 1)), len(eps))
        if n == 1 and not _self_labelled(cfg):
            yield from _single_env_episodes(cfg, expert_cfg, eps)
            continue
        on_assign = None
        if _self_labelled(cfg):  # the learner drives, exploring with per-episode draws
            env = pushavoid_trl.make_env(scenario, seed=eps[0][2], max_steps=cfg.max_steps, shield=True,
                                         action="preference", num_envs=n, **_env_inputs(cfg))
            switch = EpisodeSeededSwitch(load_actor(str(cfg.learner), env)[0], float(cfg.explore_eps), n)
            # low_grasp: the first close on the fruit waits for LowGrasp's lowering steps (stored as the labels)
            policy = LowGrasp(switch) if cfg.get("low_grasp", False) else switch
            # direct_place: the held fruit's carry is DirectPlace's, unexplored (its moves are the label to learn)
            policy = DirectPlace(policy) if cfg.get("direct_place", False) else policy
            on_assign = lambda slot, k: switch.reseed(slot, exploration_seed(cfg, eps[k][0]))  # noqa: E731
        else:
            env = pushavoid_trl.make_env(scenario, seed=eps[0][2], max_steps=cfg.max_steps, shield=True,
                                         action="preference", num_envs=n, **_env_inputs(cfg))
            policy = BatchedExpert(env, action_key="expert_index", pref_key="action", config=expert_cfg)
        try:
            for k, rollout in episode_queue(env, policy, [ep[2] for ep in eps], [cfg.max_steps] * len(eps),
                                            lambda td: td.select(*keys, strict=False), on_assign=on_assign):
                yield (*eps[k], rollout)
        finally:
            env.close()


def collect(cfg) -> dict:
    check_config(cfg)
    expert_cfg = expert_config(cfg)  # validated here, at start, with the rest
    out = Path(cfg.out_dir)
    buf_dir, log_path = out / "buffer", out / "episodes.csv"
    rows = read_log(log_path)
    first = int(cfg.first_episode)
    if rows and not cfg.resume:
        raise ValueError(f"{out} already holds {len(rows)} episodes; pass resume=true or another out_dir")
    out.mkdir(parents=True, exist_ok=True)
    write_demo_camera(out, _camera_pitch(cfg))
    rb = make_buffer(buf_dir, cfg.max_transitions)
    if (buf_dir / "storage" / "storage_metadata.json").exists():
        rb.loads(buf_dir)
    # an episode stored but not logged (killed between the buffer refresh and the log row): log it from the buffer
    logged = {int(r["episode"]) for r in rows}
    if len(rb):
        ep, counts = rb["episode"].unique(return_counts=True)
        missing = [(int(e), int(c)) for e, c in zip(ep, counts) if int(e) >= first and int(e) not in logged]
        for e, c in missing:
            scenario, seed = episode_scene(cfg, e)
            rows.append({"episode": e, "seed": seed, "scenario": scenario,
                         "harvested": "True", "steps": c, "entrapment_steps": "", "severe_entrapment_steps": "",
                         "rigid_contact_steps": ""})
            logged.add(e)
        if missing:
            with log_path.open("a", newline="") as f:
                w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
                if f.tell() == 0:
                    w.writeheader()
                w.writerows(rows[-len(missing):])
    # episodes end out of order on a batched env: a resumed run does the ones not logged yet
    pending = [(i, *episode_scene(cfg, i)) for i in range(first, cfg.episodes) if i not in logged]
    if cfg.get("only_scenarios", None) is not None:  # one family's share of a mixture, its episode numbers and scenes
        pending = [p for p in pending if p[1] in cfg.only_scenarios]
    logger = CSVLogger(exp_name="collect_expert", log_dir=str(out / "logs"))
    ours = [r for r in rows if first <= int(r["episode"]) < cfg.episodes]
    successes, attempted = sum(r["harvested"] == "True" for r in ours), len(ours)
    batched = cfg.pipeline == "full" and (_self_labelled(cfg) or (not cfg.get("learner")
                                                                   and not cfg.get("perturb_share", 0.0)))
    episodes = (_batched_episodes if batched else _single_env_episodes)(cfg, expert_cfg, pending)
    new_log = not log_path.exists() or log_path.stat().st_size == 0
    with log_path.open("w" if new_log else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        if new_log:
            writer.writeheader()
        bar = tqdm(total=attempted + len(pending), initial=attempted,
                   desc="self-imitation demonstrations: the learner drives and labels itself" if _self_labelled(cfg)
                   else "hand-over demonstrations: learner drives, expert takes over" if cfg.get("handover")
                   else "DAgger round: learner drives, expert labels" if cfg.get("learner")
                   else "noise-injected expert demonstrations" if cfg.get("perturb_share", 0.0)
                   else "collecting expert demonstrations")
        for i, scenario, seed, r in episodes:
            harvested = bool(r["next", "info", "harvested"][-1])
            # a hand-over episode's demonstrations are the expert's steps only
            stored = r[r["expert_executed"]] if cfg.get("handover") is not None else r
            if (harvested or not cfg.only_successful) and stored.shape[0]:
                if len(rb) + stored.shape[0] > cfg.max_transitions:
                    raise RuntimeError(f"storage full ({len(rb)} of {cfg.max_transitions}); raise max_transitions")
                rb.extend(select(stored, _stored_keys(cfg), i, seed))
                rb.dumps(buf_dir)
            successes += harvested
            attempted += 1
            writer.writerow({"episode": i, "seed": seed, "scenario": scenario, "harvested": harvested,
                             "steps": r.shape[0], "entrapment_steps": int(r["next", "info", "entrapment"].sum()),
                             "severe_entrapment_steps": int(r["next", "info", "severe_entrapment"].sum()),
                             "rigid_contact_steps": int(r["next", "info", "rigid_contact"].sum())})
            f.flush()
            rate = successes / attempted
            logger.log_scalar("success_rate", rate, step=attempted)
            logger.log_scalar("stored_transitions", len(rb), step=attempted)
            bar.update(1)
            bar.set_postfix(success=f"{rate:.2f}", transitions=len(rb))
        bar.close()
    result = {"episodes": cfg.episodes - first, "successes": successes,
              "success_rate": successes / (cfg.episodes - first),
              "transitions": len(rb), "buffer": str(buf_dir)}
    print("expert collection:", " ".join(f"{k}={v}" for k, v in result.items()))
    return result


def check_mergeable(first: TensorDict, row: TensorDict, part: Path) -> None:
    """The rows of ``part`` store the keys the earlier parts do, each of the same per-row shape, or merging
    stops here, naming the key (e.g. a self-labelled collection from before session 23 stored ``expert_index``
    as ``(1,)`` a row; such folders can still be read side by side, as ``algo.bc.dagger_paths``)."""
    a, b = first.keys(True, True), row.keys(True, True)
    if set(a) != set(b):
        raise ValueError(f"merge: {part} stores keys {sorted(map(str, set(b) ^ set(a)))} that the earlier parts "
                         "do not, or lacks them")
    for k in a:
        if first[k].shape[1:] != row[k].shape[1:]:
            raise ValueError(f"merge: {part} stores {k!r} as {tuple(row[k].shape[1:])} a row, the earlier parts as "
                             f"{tuple(first[k].shape[1:])}")


def merge(parts: list[str], out_dir: str, max_transitions: int, only_scenarios: list[str] | None = None) -> dict:
    """Concatenate shard folders (each a finished ``collect`` out_dir) into one buffer and one episodes.csv.
    Shards must not overlap in episode index: they would duplicate demos. ``only_scenarios`` keeps only those
    families' episodes, so that an older mixture's other families can join a family collected again with
    ``only_scenarios`` (merge the older folder alone with it first, then the result with the new shards)."""
    out = Path(out_dir)
    if (out / "episodes.csv").exists():
        raise ValueError(f"merge: {out} already holds a collection; pick an empty out_dir")
    if only_scenarios is not None and (not only_scenarios or any(s not in SCENARIOS for s in only_scenarios)):
        raise ValueError(f"merge: only_scenarios={list(only_scenarios)} must be a non-empty list of {list(SCENARIOS)}")
    rows, seen = [], set()
    rb = make_buffer(out / "buffer", max_transitions)
    pitch = demo_camera_pitch(Path(parts[0])) if parts else 0.0
    for part in map(Path, parts):
        check_demo_camera(part, pitch, f"merge: {parts[0]} and {part}")
        if not (part / "buffer" / "storage" / "storage_metadata.json").exists():
            raise ValueError(f"merge: {part} holds no collected buffer")
        part_rows = read_log(part / "episodes.csv")
        if only_scenarios is not None:
            part_rows = [r for r in part_rows if r["scenario"] in only_scenarios]
        idx = {int(r["episode"]) for r in part_rows}
        if idx & seen:
            raise ValueError(f"merge: {part} repeats episodes {sorted(idx & seen)[:5]}...")
        seen |= idx
        src = make_buffer(part / "buffer", max_transitions)
        src.loads(part / "buffer")
        rows_td = src[: len(src)]
        if only_scenarios is not None:
            episode = rows_td["episode"].reshape(len(rows_td))
            rows_td = rows_td[torch.isin(episode, torch.tensor(sorted(idx), dtype=episode.dtype))]
        if len(rb):
            check_mergeable(rb[:1], rows_td[:1], part)
        rb.extend(rows_td)
        rows += part_rows
    out.mkdir(parents=True, exist_ok=True)
    rb.dumps(out / "buffer")
    write_demo_camera(out, pitch)
    rows.sort(key=lambda r: int(r["episode"]))
    with (out / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    result = {"episodes": len(rows), "successes": sum(r["harvested"] == "True" for r in rows),
              "transitions": len(rb), "buffer": str(out / "buffer")}
    print("merged expert demos:", " ".join(f"{k}={v}" for k, v in result.items()))
    return result


def ensure_expert_demos(cfg: DictConfig) -> Path:
    """Collect ``algo.bc.collect_episodes`` expert demos into ``algo.bc.expert_path`` when it is missing (or a
    collection there was interrupted), through the full pipeline (perception + shield, the 425-d observation the
    actor sees), so that ``recipes/train.py`` runs on a fresh clone. Returns the folder to load."""
    path = Path(str(cfg.algo.bc.expert_path))
    n = int(cfg.algo.bc.get("collect_episodes", 0))
    done = len(read_log(path / "episodes.csv"))
    if n <= 0 or (path.exists() and not (path / "episodes.csv").exists()) or done >= n:
        return path  # a buffer given by the user, or a finished collection: nothing to do
    conf = OmegaConf.load(Path(__file__).parent / "conf" / "collect_expert.yaml")
    conf.pop("hydra", None)
    max_steps = int(cfg.env.max_steps)
    name = str(cfg.scenario.name)  # a mixture (`lab`) collects its families in turn, as reproduce_checkpoints.sh does
    conf.update({"episodes": n, "scenarios": list(MIXTURES.get(name, (name,))), "max_steps": max_steps,
                 "seed": int(cfg.seed), "out_dir": str(path), "resume": True,
                 "only_successful": bool(cfg.algo.bc.collect_only_successful),
                 "camera_pitch_deg": float(cfg.env.get("camera_pitch_deg", 0.0)),
                 "max_transitions": max(int(conf.max_transitions), n * max_steps)})
    what = f"holds {done} of {n}" if done else "is missing"
    print(f"algo.bc.expert_path={str(path)!r} {what} expert demonstrations: collecting {n - done} there "
          f"(algo.bc.collect_episodes={n})", flush=True)
    collect(conf)
    return path


@hydra.main(version_base="1.3", config_path="conf", config_name="collect_expert")
def main(cfg: DictConfig) -> None:
    # small per-step tensors: extra threads only contend. Two shards on 2 cores, each with torch's default pool,
    # ran 44 s an episode; pinned to one thread each, 7-9 s (recipes/train.py's own collection uses num_threads)
    torch.set_num_threads(1)
    if cfg.get("merge"):
        only = cfg.get("only_scenarios", None)
        merge(list(cfg.merge), cfg.out_dir, int(cfg.max_transitions), None if only is None else list(only))
    else:
        collect(cfg)


if __name__ == "__main__":
    main()
