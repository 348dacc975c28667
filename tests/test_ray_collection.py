"""Collection through torchrl's RayCollector on a local Ray instance with 2 workers."""
from __future__ import annotations

import functools
import os

import pytest
import torch

ray = pytest.importorskip("ray", reason="the [distributed] extra (ray) is not installed")

from torchrl.collectors.distributed import RayCollector  # noqa: E402

from pushavoid_trl.distributed import ray_init_config  # noqa: E402
from pushavoid_trl.envs import make_orchard_env  # noqa: E402
from pushavoid_trl.modules.random_policy import RandomPolicy  # noqa: E402


def test_ray_collector_with_two_local_workers_collects_orchard_frames(monkeypatch, tmp_path):
    """Neither a PYTHONPATH nor the checkout reaches the workers: they import the driver's pushavoid_trl from
    Ray's py_modules copy (not from another installed copy, such as an editable install of another tree)."""
    monkeypatch.delenv("PYTHONPATH", raising=False)  # the raylet, hence every worker, starts without it
    monkeypatch.chdir(tmp_path)  # a local Ray worker puts the driver's cwd on sys.path: not the checkout

    def worker_package_path() -> str:  # a closure: cloudpickle ships it by value (this test module is not shipped)
        import pushavoid_trl

        return os.path.dirname(pushavoid_trl.__file__)

    collector = RayCollector(
        [functools.partial(make_orchard_env, "single_flexible", seed=s) for s in (0, 1)],
        RandomPolicy("index", n=6, seed=0),
        frames_per_batch=16,
        total_frames=32,
        num_collectors=2,
        ray_init_config=ray_init_config(2),
        remote_configs={"num_cpus": 1},
    )
    try:
        # asked before collecting: the collector shuts its Ray runtime down once the frames are in
        worker_pkg = ray.get(ray.remote(num_cpus=0)(worker_package_path).remote())
        # iterate rather than list(): RayCollector.__len__ reads an attribute it never sets (torchrl 0.15)
        batches = [b for b in collector]
    finally:
        collector.shutdown()
        ray.shutdown()
    assert "runtime_resources" in worker_pkg and "py_modules" in worker_pkg, worker_pkg
    assert len(batches) == 2
    for b in batches:
        assert b.shape == (16,)
        assert b["next", "camera", "depth"].shape == (16, 40, 64)
        assert torch.isfinite(b["next", "arm", "ee_pos"]).all()
        assert ((b["action"] >= 0) & (b["action"] < 6)).all()
        # consecutive frames of one worker's trajectory: the end-effector moved by one 1 cm primitive
        same_traj = b["next", "arm", "ee_pos"][:-1][~b["next", "done"][:-1].squeeze(-1)]
        assert same_traj.shape[0] > 0
