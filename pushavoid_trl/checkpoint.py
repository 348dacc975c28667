"""Checkpoints that cannot run code: tensors plus plain containers, written atomically, read with
``torch.load(..., weights_only=True)``.

Two kinds of file (docs/checkpoints.md):

* the *actor* file, ``<run_dir>/actor.pt`` and ``assets/checkpoints/<algo>.pt``: ``format``, ``algo``,
  ``actor`` (a ``state_dict``), ``config`` (the resolved config as a dict), ``git_revision``, ``counters``,
  ``final_eval``; read by :func:`pushavoid_trl.evaluation.methods.load_policy`;
* the *run* checkpoint, ``<run_dir>/checkpoints/frames_<N>/{state.pt, replay_buffer/}`` with a ``latest``
  pointer file: everything a killed run needs to continue (losses, optimisers, schedulers, counters, RNG
  states as tensors/lists); read by the resume path of ``recipes/train.py``.

Why not plain ``torch.load``: with ``weights_only=False`` a ``.pt`` file someone hands a user executes
whatever it pickled the moment it is loaded. Every load here is ``weights_only=True``; a file that needs
arbitrary unpickling is refused with a :class:`CheckpointError` that names it, and one that is not a
checkpoint at all (truncated, text, empty) says so instead of surfacing the unpickler's internals.
"""
from __future__ import annotations

import os
import pickle
import pickletools
import random
import re
import shutil
import subprocess
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "ACTOR_FORMAT",
    "CheckpointError",
    "check_plain",
    "git_revision",
    "latest_checkpoint",
    "load",
    "load_actor_file",
    "load_checkpoint",
    "rng_state",
    "save",
    "save_actor",
    "save_checkpoint",
    "set_rng_state",
]

ACTOR_FORMAT = "pushavoid_trl.actor/1"
STATE_FORMAT = "pushavoid_trl.state/1"
_PLAIN = (bool, int, float, str, bytes, type(None))


class CheckpointError(ValueError):
    """A file that is not a checkpoint, or one that would need arbitrary unpickling; the message names it."""


def check_plain(obj: Any, where: str = "checkpoint") -> None:
    """Raise ``TypeError`` naming the first entry that is not a tensor, a number, a string, ``None`` or a
    list/tuple/dict of those: only such objects load under ``weights_only=True``."""
    if isinstance(obj, (torch.Tensor, torch.Size, *_PLAIN)):
        return
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} is a {type(k).__name__}, not a str/int")
            check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"{where} is a {type(obj).__module__}.{type(obj).__name__}: a checkpoint holds only tensors "
                    "and plain containers (convert it, e.g. config -> dict, numpy -> tensor)")


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def save(obj: Mapping[str, Any], path: str | Path) -> Path:
    """``torch.save`` into a temp file, fsync, then ``os.replace``: a kill leaves the old file or the new one.
    ``obj`` is checked first (:func:`check_plain`) so that nothing is written that ``load`` would refuse."""
    check_plain(obj, str(path))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, lambda f: torch.save(dict(obj), f))
    return path


def load(path: str | Path, *, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """``torch.load(path, weights_only=True)`` with errors that name the file and say what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL (\S+)", str(err))
        names = [found.group(1)] if found else _pickled_globals(path)
        if names:
            raise CheckpointError(
                f"{path} is refused: loading it needs arbitrary unpickling (it references {', '.join(names[:3])}), "
                "which can run code. pushavoid_trl checkpoints hold only tensors and plain containers; if you "
                "made the file yourself, convert it with recipes/convert_checkpoints.py --trust"
            ) from None
        raise CheckpointError(f"{path} is not a checkpoint (torch.load: {_first_line(err)})") from None
    except (EOFError, OSError, RuntimeError, ValueError, KeyError, IndexError) as err:
        raise CheckpointError(f"{path} is not a checkpoint (torch.load: {type(err).__name__}: "
                              f"{_first_line(err) or 'unexpected end of file'})") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} is not a checkpoint: it holds a {type(obj).__name__}, not a dict")
    return obj


def _pickled_globals(path: Path) -> list[str]:
    """The Python objects a pickle would import, read statically (``pickletools`` only parses, it runs
    nothing): for the streams whose opcodes the weights-only unpickler rejects before it reaches the
    import, e.g. a plain ``pickle.dump`` at protocol 4. Empty when the file does not parse as a pickle."""
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                data = z.read(next(n for n in z.namelist() if n.endswith("data.pkl")))
        else:
            data = path.read_bytes()
        names, strings = [], []
        for op, arg, _ in pickletools.genops(data):
            if op.name in ("GLOBAL", "INST"):
                names.append(str(arg).replace(" ", "."))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                names.append(f"{strings[-2]}.{strings[-1]}")
            elif isinstance(arg, str):
                strings.append(arg)
        return names
    except Exception:  # noqa: BLE001 - anything that does not parse is simply not a pickle of objects
        return []


def _first_line(err: BaseException) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    return lines[0][:200] if lines else ""


def save_actor(path: str | Path, actor_state: Mapping[str, Any], *, algo: str, config: Mapping[str, Any],
               **extra: Any) -> Path:
    """Write an actor file (``format``, ``algo``, ``actor``, ``config`` + ``extra``, e.g. ``git_revision``,
    ``counters``, ``final_eval``): what ``load_policy`` needs to rebuild the policy without the run."""
    return save({"format": ACTOR_FORMAT, "algo": str(algo), "actor": dict(actor_state), "config": dict(config),
                 **extra}, path)


def load_actor_file(path: str | Path) -> dict[str, Any]:
    """:func:`load` plus a check that the file is an actor file (and not, e.g., a run's ``state.pt``)."""
    saved = load(path)
    missing = [k for k in ("algo", "actor", "config") if k not in saved]
    if missing or saved.get("format", ACTOR_FORMAT) != ACTOR_FORMAT:
        raise CheckpointError(f"{path} is not an actor checkpoint (format={saved.get('format')!r}, "
                              f"missing {missing}); recipes/train.py writes one as <run_dir>/actor.pt")
    return saved


# ------------------------------------------------------------------------------------------------------
# RNG states as tensors / lists (numpy's state tuple and python's would need unpickling of their own)
# ------------------------------------------------------------------------------------------------------
def rng_state() -> dict[str, Any]:
    """python, numpy and torch generator states in a form ``weights_only=True`` accepts."""
    version, internal, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": [int(version), list(internal), gauss],
        "numpy": {"bit_generator": str(name), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in internal), gauss))
    n = state["numpy"]
    np.random.set_state((n["bit_generator"], n["keys"].numpy().astype(np.uint32), int(n["pos"]),
                         int(n["has_gauss"]), float(n["cached_gaussian"])))
    torch.set_rng_state(state["torch"])


# ------------------------------------------------------------------------------------------------------
# run checkpoints: <ckpt_root>/frames_<N>/{state.pt, replay_buffer/}, pointer file "latest"
# ------------------------------------------------------------------------------------------------------
def save_checkpoint(ckpt_root: Path, state: dict[str, Any], replay_buffer, keep: int = 2) -> Path:
    """Write into a temp folder, then ``os.replace`` it in and move the ``latest`` pointer.

    A SIGKILL at any point leaves either the previous checkpoint or the new one, never half of one.
    """
    ckpt_root = Path(ckpt_root)
    ckpt_root.mkdir(parents=True, exist_ok=True)
    name = f"frames_{int(state['counters']['frames']):012d}"
    tmp = ckpt_root / f".tmp_{name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save({"format": STATE_FORMAT, **state}, tmp / "state.pt")
    if len(replay_buffer):
        replay_buffer.dumps(tmp / "replay_buffer")
    final = ckpt_root / name
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    _write_atomic(ckpt_root / "latest", lambda f: f.write(name.encode()))
    done = sorted(p for p in ckpt_root.glob("frames_*") if p.is_dir())
    for old in done[: max(0, len(done) - max(1, keep))]:
        if old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    for stale in ckpt_root.glob(".tmp_*"):
        shutil.rmtree(stale, ignore_errors=True)
    return final


def latest_checkpoint(ckpt_root: Path) -> Path | None:
    """The folder the ``latest`` pointer names, or ``None`` when there is no complete checkpoint."""
    pointer = Path(ckpt_root) / "latest"
    if not pointer.exists():
        return None
    path = Path(ckpt_root) / pointer.read_text().strip()
    return path if (path / "state.pt").exists() else None


def load_checkpoint(path: Path, replay_buffer) -> dict[str, Any]:
    """Load ``state.pt`` (``weights_only=True``) and refill ``replay_buffer`` from the checkpoint's copy."""
    state = load(Path(path) / "state.pt")
    if (Path(path) / "replay_buffer").exists():
        replay_buffer.loads(Path(path) / "replay_buffer")
    return state


def git_revision() -> str:
    """The commit that produced a run (recorded in actor files); ``"unknown"`` outside a git checkout."""
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
