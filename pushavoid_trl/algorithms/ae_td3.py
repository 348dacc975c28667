"""AE-TD3 (paper section 2.6): TD3 + a decaying BC term on expert demos, run behind the action shield.

Everything but the loss is TD3's; ``AETD3Loss`` is a thin subclass of ``TD3Loss`` (see
``pushavoid_trl.objectives.ae_td3``) and ``td3.make_update`` already steps its BC counter.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.objectives import LossModule, SoftUpdate

from pushavoid_trl.algorithms import td3
from pushavoid_trl.algorithms.base import Agent, Algorithm, ConfigError, check_positive
from pushavoid_trl.envs.orchard.entities import check_camera_pitch, same_camera_pitch
from pushavoid_trl.modules.loop_break import lattice_state
from pushavoid_trl.objectives import AETD3Loss
from pushavoid_trl.objectives.bc import CRITERIA as BC_CRITERIA
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY, cage_sensor_option
from pushavoid_trl.transforms.perception import PROPRIO_DIM, PROPRIO_SLOTS
from pushavoid_trl.transforms.previous_primitive import (
    PREVIOUS_PRIMITIVE_KEY,
    episode_starts,
    previous_primitive_from_transitions,
    primitive_history_from_transitions,
)


def make_loss(cfg: DictConfig, agent: Agent, env: EnvBase) -> tuple[LossModule, SoftUpdate]:
    loss = AETD3Loss(agent.actor, agent.qvalue, lambda_0=cfg.algo.bc.lambda_0, decay=cfg.algo.bc.decay,
                     q_normalize=bool(cfg.algo.get("q_normalize", False)),
                     bc_criterion=str(cfg.algo.bc.get("criterion", "l2")),
                     bc_temperature=float(cfg.algo.bc.get("temperature", 0.1)),
                     bc_gripper_weight=float(cfg.algo.bc.get("gripper_weight", 1.0)), **td3.loss_kwargs(cfg, env))
    return td3.with_target_updater(cfg, loss)


def hard_sync_target_actor(loss: LossModule) -> None:
    """After BC pre-training the target actor must start from the pre-trained actor too."""
    target = getattr(loss, "_modules", {}).get("target_actor_network_params")
    if target is not None:
        target.data.update_(loss.actor_network_params.data)


def check_bc_config(cfg: DictConfig) -> None:
    """Up front, naming the key: the BC settings (``algo.bc.*``) and the demo paths (:func:`check_expert_paths`)."""
    check_positive(cfg, "algo.bc.pretrain_steps", allow_zero=True)
    check_positive(cfg, "algo.bc.batch_size")
    if cfg.algo.bc.lambda_0 < 0 or cfg.algo.bc.decay < 0:
        raise ConfigError("algo.bc.lambda_0 and algo.bc.decay must be >= 0")
    if cfg.algo.bc.get("criterion", "l2") not in BC_CRITERIA:
        raise ConfigError(f"algo.bc.criterion={cfg.algo.bc.criterion!r} is not one of {BC_CRITERIA}")
    check_positive(cfg, "algo.bc.temperature", integer=False)
    check_positive(cfg, "algo.bc.gripper_weight", integer=False)
    init = cfg.algo.bc.get("init_actor", None)
    if init and not Path(str(init)).is_file():
        raise ConfigError(f"algo.bc.init_actor={str(init)!r} is not an actor file (recipes/train.py writes one as "
                          "<run_dir>/actor.pt)")
    check_expert_paths(cfg)


def load_init_actor(cfg: DictConfig, actor: torch.nn.Module) -> bool:
    """``algo.bc.init_actor``: load that file's actor weights into ``actor`` (before the loss takes its
    parameters), refusing one whose layers do not match, naming the file and the mismatch. Returns whether it did."""
    init = cfg.algo.bc.get("init_actor", None)
    if not init:
        return False
    from pushavoid_trl.checkpoint import load_actor_file

    saved = load_actor_file(Path(str(init)))
    state = dict(saved["actor"])
    if td3.reads_cage_sensor(cfg):  # a file saved without the sensor is its width short: widened
        state = with_cage_sensor_input(state, actor, td3.cage_sensor_width(cfg))
    try:
        actor.load_state_dict(state)
    except RuntimeError as e:
        raise ConfigError(f"algo.bc.init_actor={str(init)!r}: its {saved['algo']} actor does not fit this run's "
                          f"actor ({' '.join(str(e).split())[:300]})") from None
    return True


def with_cage_sensor_input(state: dict[str, torch.Tensor], actor: torch.nn.Module,
                           width: int = 1) -> dict[str, torch.Tensor]:
    """An actor file saved without ``algo.cage_sensor``, made to fit an actor that reads it: the first layer gets
    ``width`` zero weight columns for the sensor (its last inputs), so the widened actor acts exactly as the saved
    one until training moves them. A state that is not ``width`` inputs short is returned unchanged (and refused
    on load)."""
    first = next(k for k, v in state.items() if k.endswith("weight") and v.dim() == 2)
    target = actor.state_dict()[first]
    if target.shape[0] == state[first].shape[0] and target.shape[1] == state[first].shape[1] + width:
        state[first] = torch.cat([state[first], state[first].new_zeros(state[first].shape[0], width)], dim=1)
    return state


def check_cage_sensor_rows(cfg: DictConfig, data: TensorDictBase, key: str, path: str | Path) -> None:
    """Demo rows for an actor that reads the cage sensor hold it, as wide as ``algo.cage_sensor`` says; else a
    ``ConfigError`` naming ``key`` (the folder's option) and how to collect it."""
    option = str(cage_sensor_option(td3.cage_sensor(cfg))).lower()  # as written on the command line
    if CAGE_SENSOR_KEY not in data.keys():
        raise ConfigError(f"algo.cage_sensor={option}: {key}={str(path)!r} has no {CAGE_SENSOR_KEY!r} entry "
                          f"(collect it with recipes/collect_expert.py cage_sensor={option})")
    width, want = data[CAGE_SENSOR_KEY].shape[-1], td3.cage_sensor_width(cfg)
    if width != want:
        raise ConfigError(f"algo.cage_sensor={option}: {key}={str(path)!r} holds a {CAGE_SENSOR_KEY!r} {width} wide, "
                          f"not {want} (another kind of sensor; collect it with cage_sensor={option})")


DEMO_CAMERA_FILE = "camera.json"  # a recipes/collect_expert.py out_dir's camera: {"camera_pitch_deg": ...}


def demo_camera_pitch(path: Path) -> float:
    """The camera pitch a demo folder's observations were seen with (``DEMO_CAMERA_FILE``; folders written before
    the option existed, or without the file, saw the shipped mount: 0)."""
    f = Path(path) / DEMO_CAMERA_FILE
    return float(json.loads(f.read_text())["camera_pitch_deg"]) if f.is_file() else 0.0


def check_demo_camera(path: Path, pitch: float, key: str) -> None:
    """A demo folder seen with another camera than this run's (``env.camera_pitch_deg`` in training, the collection's
    ``camera_pitch_deg``) is refused, naming both: its observations would be another sensor's."""
    seen = demo_camera_pitch(path)
    if not same_camera_pitch(seen, pitch):
        raise ConfigError(f"{key}={str(path)!r} was collected with camera_pitch_deg={seen:g}, but this run's "
                          f"camera_pitch_deg={float(pitch):g}: its observations come from another camera")


def check_expert_paths(cfg: DictConfig) -> None:
    """Up front, before anything is built: the demos exist (or ``algo.bc.collect_episodes`` > 0 collects them) and
    so does every DAgger round in ``algo.bc.dagger_paths``, each seen with the run's camera."""
    path = cfg.algo.bc.expert_path
    if not path or (not Path(str(path)).exists() and int(cfg.algo.bc.get("collect_episodes", 0)) <= 0):
        raise ConfigError(
            f"algo.bc.expert_path={path!r} does not exist: {cfg.algo.name} needs an expert buffer "
            "(write one with recipes/collect_expert.py, set algo.bc.collect_episodes>0, or point it at one)"
        )
    try:
        pitch = check_camera_pitch(cfg.env.get("camera_pitch_deg", 0.0))
    except ValueError as e:
        raise ConfigError(f"env.{e}") from None
    if Path(str(path)).exists():
        check_demo_camera(Path(str(path)), pitch, "algo.bc.expert_path")
    for i, p in enumerate(cfg.algo.bc.get("dagger_paths", None) or []):
        if not Path(str(p)).exists():
            raise ConfigError(f"algo.bc.dagger_paths[{i}]={str(p)!r} does not exist (a DAgger round is written by "
                              "recipes/collect_expert.py learner=...)")
        check_demo_camera(Path(str(p)), pitch, f"algo.bc.dagger_paths[{i}]")


def read_buffer_folder(path: Path, key: str) -> TensorDict:
    """The transitions in a ``ReplayBuffer.dumps`` folder (what ``recipes/collect_expert.py`` writes, directly or
    as an out_dir with ``buffer/``) or a ``TensorDict.memmap`` folder, flat, in RAM. ``key`` names the config
    entry in errors."""
    if not path.exists():
        raise ConfigError(f"{key}={str(path)!r} does not exist")
    if (path / "buffer" / "storage").is_dir():  # a recipes/collect_expert.py out_dir: its buffer lives in buffer/
        path = path / "buffer"
    if (path / "storage").is_dir():
        with open(path / "storage" / "storage_metadata.json") as f:
            n = int(json.load(f)["len"])
        if n == 0:
            raise ConfigError(f"{key}={str(path)!r} holds an empty buffer")
        # the dumped storage keeps its full capacity on disk; only the first ``len`` rows hold data
        data = TensorDict.load_memmap(path / "storage")[:n].clone()
    else:
        data = TensorDict.load_memmap(path).reshape(-1)
    for k in ("observation", "action"):
        if k not in data.keys():
            raise ConfigError(f"{key}={str(path)!r}: the buffer has no {k!r} entry")
    return data


def _in_ram_buffer(data: TensorDict, batch_size: int, seed: int) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(data.numel()), batch_size=batch_size,
                                generator=torch.Generator().manual_seed(seed))
    rb.extend(data)
    return rb


def _episode_rows(path: Path, key: str) -> list[dict[str, str]]:
    """The rows of a ``recipes/collect_expert.py`` out_dir's ``episodes.csv``, with the collision counts that
    ``key`` filters on."""
    log = path / "episodes.csv"
    if not log.is_file():
        raise ConfigError(f"{key}: algo.bc.expert_path={str(path)!r} has no episodes.csv "
                          "(a recipes/collect_expert.py out_dir has one)")
    with log.open() as f:
        rows = list(csv.DictReader(f))
    if rows and "severe_entrapment_steps" not in rows[0]:
        raise ConfigError(f"{key}: {str(log)!r} has no severe_entrapment_steps column "
                          "(collected before session 14: collect the demos again)")
    return rows


def _is_harmful(row: dict[str, str]) -> bool:
    # a row recovered from the buffer after a kill logs no counts: it cannot be called clean
    return (not row["severe_entrapment_steps"] or int(row["severe_entrapment_steps"]) > 0
            or not row["rigid_contact_steps"] or int(row["rigid_contact_steps"]) > 0)


def _is_clean_harvest(row: dict[str, str]) -> bool:
    return row["harvested"] == "True" and not _is_harmful(row)


def harmful_episodes(path: Path, key: str = "algo.bc.clean_demos_only") -> set[int]:
    """The episodes of a ``recipes/collect_expert.py`` out_dir whose ``episodes.csv`` row logs a severe
    entrapment or a rigid contact: the paper's harmful collision (docs/learning_signal.md). ``key``: the option that
    asks, named in errors."""
    return {int(r["episode"]) for r in _episode_rows(path, key) if _is_harmful(r)}


def episode_index(data: TensorDict, path: Path, key: str) -> torch.Tensor:
    """Each row's ``episode`` (the index ``episodes.csv`` rows carry), or an error naming the option ``key`` that
    needs it and the folder that lacks it."""
    if "episode" not in data.keys():
        raise ConfigError(f"{key}: {str(path)!r} stores no 'episode' index to match episodes.csv against")
    return data["episode"].reshape(-1)


def drop_harmful_episodes(data: TensorDict, path: Path, key: str) -> TensorDict:
    """``data``'s rows less those of the episodes ``harmful_episodes(path)`` names (``key``: the option, for errors)."""
    episodes = episode_index(data, path, key)
    harmful = torch.tensor(sorted(harmful_episodes(path, key)), dtype=episodes.dtype)
    return data[~torch.isin(episodes, harmful)]


def shortest_clean_harvests(path: Path, k: int) -> set[int]:
    """Each scene's (``episodes.csv`` ``seed``) ``k`` shortest clean harvests, ties to the earlier episode: with
    several rollouts of a scene (``scene_repeats``), BC then clones the quickest clean way through it only
    (best-of-K rejection sampling)."""
    by_scene: dict[str, list[tuple[int, int]]] = {}
    for r in _episode_rows(path, "algo.bc.shortest_per_scene"):
        if _is_clean_harvest(r):
            by_scene.setdefault(r["seed"], []).append((int(r["steps"]), int(r["episode"])))
    return {episode for runs in by_scene.values() for _, episode in sorted(runs)[:k]}


def contested_clean_harvests(path: Path) -> set[int]:
    """The clean harvests of the scenes (``episodes.csv`` ``seed``) whose rollouts disagree: at least one other
    rollout of the scene failed or collided. A scene every rollout passes cleanly teaches the actor nothing it
    does not already do; where they disagree, the clean rollout is the deviation that avoided the harm (the
    positive part of a per-scene baseline, as in advantage-weighted regression; not in the paper)."""
    by_scene: dict[str, list[tuple[bool, int]]] = {}
    for r in _episode_rows(path, "algo.bc.contested_scenes_only"):
        by_scene.setdefault(r["seed"], []).append((_is_clean_harvest(r), int(r["episode"])))
    return {episode for runs in by_scene.values() if not all(c for c, _ in runs) for clean, episode in runs if clean}


def loop_erased_steps(states: list[tuple[int, ...]]) -> list[int]:
    """The steps an episode keeps once its loops are erased (chronological loop erasure): from the first step, jump
    to the last visit of the current state, keep that step, and go on from the step after it. Each kept step is a
    real (observation, action) pair, the action the demonstrator finally left that state with."""
    last = {s: k for k, s in enumerate(states)}
    kept, k = [], 0
    while k < len(states):
        k = last[states[k]]
        kept.append(k)
        k += 1
    return kept


def erase_loops(data: TensorDict, path: Path, gripper_step: float = 0.0, key: str = "algo.bc.loop_erase") -> TensorDict:
    """``data`` at :func:`loop_erased_rows`."""
    return data[loop_erased_rows(data, path, gripper_step, key)]


def loop_erased_rows(data: TensorDict, path: Path, gripper_step: float = 0.0,
                     key: str = "algo.bc.loop_erase") -> torch.Tensor:
    """The rows of ``data`` that are not a step its episode later comes back from: a revisited state (the TCP's lattice
    cell, the gripper open or closed and the phase, as :class:`~pushavoid_trl.modules.loop_break.LoopBreak` reads
    them from the observation's ``proprio`` tail) keeps only the step that finally left it. Why: the learner's own
    rollouts dither (two opposite moves, a close held while the fingers travel), about 10% of the steps of its clean
    harvests, which BC clones as part of the way. Measured worse (docs/agents.md "Session 41"): the loops mostly sit
    where the shield masks the way around a rigid limb, and the clone without them harvests less, no faster, so the
    option is off by default. ``gripper_step`` > 0 also tells the fingers' closure apart on that grid, so that a
    held 'close' or 'open' while the fingers travel is progress, not a loop. Rows of an episode must be contiguous
    and in order, as ``recipes/collect_expert.py`` stores them."""
    episodes = episode_index(data, path, key)
    if data.numel() == 0:
        return torch.zeros(0, dtype=torch.long)
    starts = episode_starts(data).nonzero().reshape(-1).tolist()
    ends = [*starts[1:], episodes.numel()]
    if len(set(episodes[starts].tolist())) != len(starts):
        raise ConfigError(f"{key}: {str(path)!r} stores an episode's rows apart from each other: loops are erased "
                          "per episode, in step order")
    # the observation ends with proprio (transforms/perception.py: CatTensors([render, proprio]))
    proprio = data["observation"][:, -PROPRIO_DIM:].double().numpy()
    if gripper_step > 0:
        travel = np.rint(proprio[:, PROPRIO_SLOTS["gripper"].start] / gripper_step).astype(np.int64).tolist()
        states = [(*lattice_state(p), g) for p, g in zip(proprio, travel)]
    else:
        states = [lattice_state(p) for p in proprio]
    keep = []
    for a, b in zip(starts, ends):
        keep += [a + k for k in loop_erased_steps(states[a:b])]
    return torch.tensor(keep, dtype=torch.long)


def load_expert_buffer(cfg: DictConfig) -> TensorDictReplayBuffer:
    """The expert demos at ``algo.bc.expert_path``, in RAM, sampled with a generator seeded from ``seed + 1``.
    Real expert transitions: BC, the critic warm-up and the demo share of online batches read them.
    ``algo.bc.clean_demos_only`` drops the episodes with a harmful collision, so BC clones only harvests
    that never trap a branch severely or touch a rigid limb (filtered BC; not in the paper);
    ``algo.bc.shortest_per_scene=k`` keeps only each scene's k shortest of those, and
    ``algo.bc.contested_scenes_only`` only those of scenes where another rollout failed or collided;
    ``algo.bc.loop_erase`` then drops every step an episode later comes back from (:func:`erase_loops`)."""
    path = Path(str(cfg.algo.bc.expert_path))
    data = read_buffer_folder(path, "algo.bc.expert_path")
    shortest = int(cfg.algo.bc.get("shortest_per_scene", 0) or 0)
    contested = bool(cfg.algo.bc.get("contested_scenes_only", False))
    clean_only = cfg.algo.bc.get("clean_demos_only", False)
    if shortest < 0 or (shortest and not clean_only):
        raise ConfigError(f"algo.bc.shortest_per_scene={shortest} keeps each scene's k >= 1 shortest clean "
                          "harvests: it needs algo.bc.clean_demos_only=true (0: off)")
    if contested and (shortest or not clean_only):
        raise ConfigError("algo.bc.contested_scenes_only=true keeps clean harvests: it needs "
                          "algo.bc.clean_demos_only=true and algo.bc.shortest_per_scene=0")
    if clean_only:
        if shortest or contested:
            key = "algo.bc.shortest_per_scene" if shortest else "algo.bc.contested_scenes_only"
            episodes = episode_index(data, path, key)
            picked = shortest_clean_harvests(path, shortest) if shortest else contested_clean_harvests(path)
            kept = torch.tensor(sorted(picked), dtype=episodes.dtype)
            data = data[torch.isin(episodes, kept)]
        else:
            data = drop_harmful_episodes(data, path, "algo.bc.clean_demos_only")
        if data.numel() == 0:
            raise ConfigError(f"algo.bc.clean_demos_only: every episode in {str(path)!r} has a harmful collision")
    if td3.reads_previous_primitive(cfg) and PREVIOUS_PRIMITIVE_KEY not in data.keys():
        if "action_mask" not in data.keys():
            raise ConfigError(f"algo.bc.expert_path={str(cfg.algo.bc.expert_path)!r} has neither "
                              f"{PREVIOUS_PRIMITIVE_KEY!r} nor the 'action_mask' to rebuild it from, which "
                              "algo.previous_primitive=true needs (collect the demos again, or set it false)")
        previous_primitive_from_transitions(data)  # demos collected before the key existed
    history = td3.primitive_history_length(cfg)
    if history > 1:  # what make_env(primitive_history=K) writes, rebuilt per episode
        primitive_history_from_transitions(data, history)
    if td3.reads_cage_sensor(cfg):
        check_cage_sensor_rows(cfg, data, "algo.bc.expert_path", cfg.algo.bc.expert_path)
    loop_erase = cfg.algo.bc.get("loop_erase", False)
    if not isinstance(loop_erase, bool):
        raise ConfigError(f"algo.bc.loop_erase must be true or false, got {loop_erase!r}")
    check_positive(cfg, "algo.bc.loop_erase_gripper_step", allow_zero=True, integer=False)
    if loop_erase:  # after the memory inputs are rebuilt: they come from the steps as they ran
        data = erase_loops(data, path, float(cfg.algo.bc.loop_erase_gripper_step))
    return _in_ram_buffer(data, int(cfg.algo.bc.batch_size), int(cfg.seed) + 1)


def load_bc_buffer(cfg: DictConfig, expert_buffer: TensorDictReplayBuffer) -> TensorDictReplayBuffer:
    """What the BC term clones: the demos plus every DAgger round in ``algo.bc.dagger_paths`` (states the learner
    visited, labelled by the expert; ``recipes/collect_expert.py learner=...``), sampled uniformly over all rows
    with a generator seeded from ``seed + 2``. DAgger rows carry the expert's label, not the executed action, so
    they never reach the critic. No rounds: the expert buffer itself."""
    paths = list(cfg.algo.bc.get("dagger_paths", None) or [])
    if not paths:
        return expert_buffer
    memory = td3.memory_key(cfg)
    keys = ("observation", "action") + ((memory,) if memory is not None else ())
    if td3.reads_cage_sensor(cfg):
        keys = keys + (CAGE_SENSOR_KEY,)
    if cfg.algo.bc.get("criterion", "l2") == "cross_entropy":
        keys = keys + ("action_mask",)  # what the cloned choice ranks among
    parts = [expert_buffer[: len(expert_buffer)].select(*keys)]
    for i, p in enumerate(paths):
        data = read_buffer_folder(Path(str(p)), f"algo.bc.dagger_paths[{i}]")
        if "action_mask" in keys and "action_mask" not in data.keys():
            raise ConfigError(f"algo.bc.dagger_paths[{i}]={str(p)!r} has no 'action_mask', which "
                              "algo.bc.criterion=cross_entropy needs")
        if memory is not None and PREVIOUS_PRIMITIVE_KEY not in data.keys():
            # a round's stored action is the expert's label, not what ran, so it cannot be rebuilt from the rows
            raise ConfigError(f"algo.bc.dagger_paths[{i}]={str(p)!r} has no {PREVIOUS_PRIMITIVE_KEY!r} entry, "
                              "which algo.previous_primitive=true needs (collect the round again)")
        if memory is not None and memory != PREVIOUS_PRIMITIVE_KEY and memory not in data.keys():
            primitive_history_from_transitions(data, td3.primitive_history_length(cfg))
        if td3.reads_cage_sensor(cfg):
            check_cage_sensor_rows(cfg, data, f"algo.bc.dagger_paths[{i}]", p)
        if cfg.algo.bc.get("clean_dagger_paths", False):
            data = drop_harmful_episodes(data, Path(str(p)), f"algo.bc.clean_dagger_paths (dagger_paths[{i}])")
        if data["observation"].shape[-1] != parts[0]["observation"].shape[-1]:
            raise ConfigError(f"algo.bc.dagger_paths[{i}]={str(p)!r}: observation width "
                              f"{data['observation'].shape[-1]} != the demos' {parts[0]['observation'].shape[-1]}")
        parts.append(data.select(*keys))
    return _in_ram_buffer(torch.cat(parts), int(cfg.algo.bc.batch_size), int(cfg.seed) + 2)


TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
                   ("next", "terminated"))


def mixed_batch(online, demos, batch_size: int, demo_share: float) -> TensorDict:
    """DDPGfD-style batch: ``round(batch_size * demo_share)`` demo transitions and the rest from the online
    buffer, every batch (a kept share, so the critic keeps seeing harvest rewards however large the online
    buffer grows). Two buffers in a fixed ratio rather than torchrl's ``ReplayBufferEnsemble``: the ensemble
    samples whole sub-batches per buffer too, but needs equal key sets, and the two buffers store different
    extras (``episode``/``seed`` against ``step_count``/``episode_reward``); only the TD keys are kept."""
    if not 0.0 <= float(demo_share) < 1.0:
        raise ConfigError(f"algo.demo_share={demo_share!r} must be in [0, 1)")
    n_demo = int(round(batch_size * float(demo_share)))
    if demos is None or n_demo == 0:
        return online.sample(batch_size)
    online_part, demo_part = online.sample(batch_size - n_demo), demos.sample(n_demo)
    for name, part in (("online", online_part), ("demo", demo_part)):
        missing = [k for k in TRANSITION_KEYS if k not in part.keys(True)]
        if missing:
            raise KeyError(f"the {name} batch lacks {missing}: a demo-share batch needs {TRANSITION_KEYS}")
    keys = [k for k in online_part.keys(True, True) if k in demo_part.keys(True, True) and k != "index"]
    return torch.cat([online_part.select(*keys), demo_part.select(*keys).to(online_part.device)])


ALGORITHM = Algorithm(
    name="ae_td3", shielded=True, action_space="continuous", uses_expert=True, make_actor=td3.make_actor,
    make_agent=td3.make_agent, make_loss=make_loss, make_optimizers=td3.make_optimizers,
    make_update=td3.make_update,
)
