"""The ray-cast camera (mj_multiRay) sees what the GL renderer sees, and the pipeline needs no OpenGL at all."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from pushavoid_trl.envs import make_orchard_env

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _egl_or_skip(env):
    cam = env.task.camera
    try:
        cam.render_depth(env.physics)
    except Exception as e:  # no GL platform here: nothing to compare against
        pytest.skip(f"GL rendering unavailable ({type(e).__name__}: {e})")
    return cam


@pytest.mark.parametrize("scenario, seed", [("hybrid", 3), ("random", 11)])
def test_raycast_depth_and_ids_match_the_rendered_ones(scenario, seed):
    env = make_orchard_env(scenario, seed=seed)
    cam = _egl_or_skip(env)
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    errs, same, valid = [], [], []
    for _ in range(8):
        td["action"] = torch.randint(0, 6, (), generator=g)
        td = env.step(td)["next"]
        d_ray, id_ray = cam.raycast(env.physics)
        d_gl, id_gl = cam.render_depth(env.physics), cam.render_segmentation(env.physics)
        assert d_ray.shape == d_gl.shape == (40, 64) and d_ray.dtype == np.float32 and id_ray.dtype == np.int32
        both = (d_ray > 0) & (d_gl > 0)
        errs.append(np.abs(d_ray - d_gl)[both])
        same.append((id_ray == id_gl).mean())
        valid.append(((d_ray > 0) == (d_gl > 0)).mean())
    err = np.concatenate(errs)
    assert err.size > 500, "too few returns to compare: the test could not fail"
    assert np.median(err) < 0.5e-3 and np.percentile(err, 95) < 2e-3  # depth buffer quantisation, not geometry
    assert min(same) > 0.995 and min(valid) > 0.995  # only silhouette pixels may differ
    env.close()


def test_the_env_observes_the_raycast_frame_by_default():
    env = make_orchard_env("hybrid", seed=3)
    assert env.task.camera.backend == "raycast"
    td = env.reset()
    d, ids = env.task.camera.raycast(env.physics)
    assert np.array_equal(td["camera", "depth"].numpy(), d)
    assert np.array_equal(td["camera", "segmentation"].numpy(), ids)
    assert (ids == env.task._fruit_id).any()  # hybrid seed 3 starts with the fruit in view
    env.close()


def test_unknown_camera_backend_is_named():
    with pytest.raises(ValueError, match="opengl"):
        make_orchard_env("hybrid", seed=0, camera_backend="opengl")


_NO_GL = """
import mujoco
def _no_gl(*a, **k):
    raise RuntimeError("OpenGL was used")
mujoco.Renderer = mujoco.GLContext = _no_gl
"""


def _run_without_gl(code: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", _NO_GL + textwrap.dedent(code)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_pipeline_runs_with_mujoco_gl_unset():
    out = _run_without_gl("""
        import torch
        torch.set_num_threads(1)
        import pushavoid_trl
        env = pushavoid_trl.make_env("random", seed=0)
        r = env.rollout(5)
        assert torch.isfinite(r["next", "observation"]).all()
        assert (r["next", "camera", "depth"] > 0).any()
        print("OK", r.shape)
    """)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


@pytest.mark.slow
def test_evaluate_recipe_runs_with_mujoco_gl_unset(tmp_path):
    out = _run_without_gl(f"""
        import runpy, sys
        sys.argv = ["recipes/evaluate.py", "methods=[td3]", "reference=td3", "scenarios=[single_flexible]", "trials=1",
                    "max_steps=15", "video=true", "run_dir={tmp_path}", "hydra.run.dir={tmp_path / 'hydra'}"]
        runpy.run_path("recipes/evaluate.py", run_name="__main__")
    """)
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "records.csv").stat().st_size > 0
