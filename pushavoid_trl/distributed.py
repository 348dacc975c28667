"""How Ray workers get this package: ``runtime_env={"py_modules": [...]}``, for the recipes' ``RayCollector``
and the evaluator's Ray backend alike.

Why not ``PYTHONPATH``: a path computed from ``__file__`` points at the driver's checkout, which a cluster node
does not have, and it silently picks another copy where one is installed. ``py_modules`` ships the very
packages the driver imported (Ray zips and uploads them once per job), so every worker runs the driver's code.
"""
from __future__ import annotations

import importlib
import os
from typing import Any

__all__ = ["ray_init_config", "ray_runtime_env"]


def ray_runtime_env(*packages: str) -> dict[str, Any]:
    """``runtime_env`` that ships ``pushavoid_trl`` and ``packages`` (top-level names, e.g. ``"recipes"`` or the
    env factory's package). Packages installed into site-packages are skipped: the workers share that
    environment. A namespace package (``recipes/``, ``tests/``) has no ``__file__``; Ray reads its ``__path__``."""
    names = dict.fromkeys(["pushavoid_trl", *(p.split(".")[0] for p in packages if p)])
    shipped = []
    for name in names:
        try:
            module = importlib.import_module(name)
        except ImportError:  # not importable here: nothing to ship (the worker reports it if it needs it)
            continue
        portions = [str(p) for p in getattr(module, "__path__", [])]
        if len(portions) > 1:  # a namespace package spread over several folders: Ray takes one folder path
            shipped += [p for p in portions if "-packages" not in p][:1]
        elif "-packages" not in _location(module):
            shipped.append(module)
    # MUJOCO_GL only when the caller set it: the default ray-cast camera needs no GL in the workers
    env_vars = {**{k: os.environ[k] for k in ("MUJOCO_GL",) if k in os.environ}, "OMP_NUM_THREADS": "1"}
    return {"py_modules": shipped, "env_vars": env_vars}


def _location(module) -> str:
    where = getattr(module, "__file__", None)
    return str(where) if where else str(next(iter(getattr(module, "__path__", [])), ""))


def ray_init_config(num_workers: int, address: str | None = None, packages: tuple[str, ...] = ()) -> dict[str, Any]:
    """``ray.init`` keywords: join the cluster at ``address``, or start a local instance sized to the workers."""
    init: dict[str, Any] = {"runtime_env": ray_runtime_env(*packages), "ignore_reinit_error": True}
    if address:
        return {**init, "address": str(address)}
    return {**init, "num_cpus": max(int(num_workers), 1), "include_dashboard": False}
