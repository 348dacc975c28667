"""One-off: rewrite actor checkpoints in the safe form (docs/checkpoints.md) and prove they act the same.

    PYTHONPATH=. python recipes/convert_checkpoints.py                      # assets/checkpoints/*.pt
    PYTHONPATH=. python recipes/convert_checkpoints.py old.pt --trust       # an old file that needs unpickling

For each file: load it (``weights_only=True``; with ``--trust`` a refused file is loaded with full unpickling,
which runs whatever it holds, so only for files you made yourself), turn the config into a plain dict and any
numpy array into a tensor, add ``format``, check that only tensors and plain containers remain, and write it
atomically in place. Before writing, the actor's actions on 64 seeded observations are recorded; after
writing, the file is read back through ``load_actor_file`` and the rebuilt actor must give the same actions
(max |difference| printed). ``--golden`` stores those reference actions, which ``tests/test_checkpoints.py``
compares the committed files against.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded, OneHot

from pushavoid_trl.algorithms import get_algorithm
from pushavoid_trl.checkpoint import ACTOR_FORMAT, CheckpointError, check_plain, load, load_actor_file, save

OBS_DIM, N_PRIMITIVES = 425, 8


def plain(obj: Any) -> Any:
    """Config nodes -> dict/list, numpy -> tensor (or a Python scalar), recursively."""
    if isinstance(obj, DictConfig | ListConfig):
        return OmegaConf.to_container(obj, resolve=True)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj.copy())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(plain(v) for v in obj)
    return obj


def reference_actions(saved: dict[str, Any], n: int = 64, seed: int = 0) -> torch.Tensor:
    """The saved actor's deterministic actions on ``n`` seeded observations (all primitives allowed)."""
    algo = get_algorithm(saved["algo"])
    spec = OneHot(N_PRIMITIVES) if algo.action_space == "discrete" else Bounded(-1.0, 1.0, (N_PRIMITIVES,))
    actor = algo.make_actor(OmegaConf.create(plain(saved["config"])), OBS_DIM, spec)
    actor.load_state_dict(saved["actor"])
    gen = torch.Generator().manual_seed(seed)
    td = TensorDict(observation=torch.randn(n, OBS_DIM, generator=gen),
                    action_mask=torch.ones(n, N_PRIMITIVES, dtype=torch.bool), batch_size=[n])
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(td)["action"].float()


def convert(path: Path, trust: bool) -> tuple[dict[str, Any], torch.Tensor]:
    try:
        saved = load(path)
    except CheckpointError:
        if not trust:
            raise
        saved = torch.load(path, map_location="cpu", weights_only=False)  # the user vouched for this file
    before = reference_actions(saved)
    new = {"format": ACTOR_FORMAT, **plain(saved)}
    new["actor"] = dict(new["actor"])
    check_plain(new, str(path))
    save(new, path)
    after = reference_actions(load_actor_file(path))
    diff = float((after - before).abs().max())
    print(f"{path}: {saved['algo']} rewritten ({ACTOR_FORMAT}); max |action difference| = {diff:.3g}")
    if diff != 0.0:
        raise SystemExit(f"{path}: the rewritten actor acts differently (max difference {diff})")
    return new, before


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", type=Path)
    ap.add_argument("--trust", action="store_true", help="load refused files with full unpickling (runs code)")
    ap.add_argument("--golden", type=Path, default=None, help="write {algo: reference actions} here")
    args = ap.parse_args()
    paths = args.paths or sorted(Path("assets/checkpoints").glob("*.pt"))
    golden = {}
    for p in paths:
        saved, actions = convert(p, args.trust)
        golden[f"{p.stem}"] = actions
    if args.golden:
        save(golden, args.golden)
        print(f"reference actions of {len(golden)} checkpoints -> {args.golden}")


if __name__ == "__main__":
    main()
