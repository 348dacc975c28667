"""The evaluation's episode video on the real pipeline (short rollouts): frame count and size, the overlay's
content, the GIF fallback, and the path without OpenGL (one warning, no third-person panel, no broken file)."""
import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from pushavoid_trl.evaluation.video import (
    PANEL_H,
    TEXT_H,
    EpisodeVideoWriter,
    FrameInfo,
    ThirdPersonCamera,
    ThirdPersonUnavailable,
    compose_frame,
    read_video,
    video_extension,
)

ROOT = Path(__file__).resolve().parents[1]
STEPS = 5
# 320 (third person) + 4 + 6 * 64 (depth) + 4 + 24 * 10 (map) = 952 -> 960; without the view 628 -> 640
W_FULL, W_NO_VIEW, H = 960, 640, PANEL_H + TEXT_H


def box(frame: np.ndarray, i: int) -> np.ndarray:
    """Mean colour inside the overlay's box of primitive ``i`` (green feasible, red masked, grey shield off)."""
    return frame[PANEL_H + 45: PANEL_H + 60, 100 + i * 56 + 10: 100 + i * 56 + 42].reshape(-1, 3).mean(0)


def evaluate(tmp_path, *overrides):
    from pushavoid_trl.evaluation.runner import run_evaluation

    with initialize_config_dir(config_dir=str(ROOT / "recipes" / "conf"), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[
            "trials=1", "methods=[ae_td3]", "reference=ae_td3", "scenarios=[rigid]", f"max_steps={STEPS}",
            f"checkpoints_dir={ROOT / 'assets' / 'checkpoints'}", *overrides])
    return run_evaluation(OmegaConf.to_container(cfg, resolve=True), tmp_path)


def test_evaluation_video_has_one_frame_per_step_with_the_third_person_view(tmp_path, one_torch_thread):
    paths = evaluate(tmp_path)
    ext = video_extension()
    frames = read_video(paths[f"videos/ae_td3_rigid{ext}"])
    (row,) = list(csv.DictReader(open(tmp_path / "records.csv")))
    assert int(row["steps"]) == STEPS and frames.shape == (STEPS, H, W_FULL, 3)
    tp = frames[:, 20:PANEL_H, :320].astype(float)  # below the label: the scene, not a black panel
    assert tp.std() > 20 and tp.mean() > 30
    assert (tmp_path / "videos/ae_td3_rigid_map.ply").stat().st_size > 0
    assert not list((tmp_path / "videos").glob("*.part*"))


def test_without_opengl_the_evaluation_skips_the_view_with_one_warning(tmp_path, monkeypatch, one_torch_thread):
    from pushavoid_trl.envs.orchard.task import HarvestTask

    def no_gl(self, physics, width=320, height=240):  # what dm_control raises with no OpenGL backend
        raise RuntimeError("No OpenGL rendering backend is available.")

    monkeypatch.setattr(HarvestTask, "render_overview", no_gl)
    monkeypatch.setattr(ThirdPersonCamera, "_warned", set())
    with pytest.warns(ThirdPersonUnavailable, match="needs OpenGL") as caught:
        paths = evaluate(tmp_path, "methods=[ae_td3,td3]")
    assert sum(issubclass(w.category, ThirdPersonUnavailable) for w in caught) == 1  # one for both episodes
    for m in ("ae_td3", "td3"):
        frames = read_video(paths[f"videos/{m}_rigid{video_extension()}"])
        assert frames.shape == (STEPS, H, W_NO_VIEW, 3)
        assert f"videos/{m}_rigid_map.ply" in paths
        spread = np.ptp(np.stack([box(frames[-1], i) for i in range(8)]), axis=1)  # per box, max - min channel
        if m == "td3":  # unshielded baseline: grey boxes, "shield off"
            assert spread.max() < 30, spread
        else:  # AE-TD3's shield: every box green or red
            assert spread.min() > 60, spread
    assert not list((tmp_path / "videos").glob("*.part*"))


def info(step=1, **kw):
    return FrameInfo("ae_td3", "rigid", step, "approach", 2, (True, False) * 4, -0.25, **kw)


def test_overlay_draws_the_mask_and_the_executed_primitive():
    depth, g = np.full((40, 64), 0.8), np.zeros((4, 10, 10))
    a = compose_frame(None, depth, g, info())
    assert a.shape == (H, W_NO_VIEW, 3) and a.dtype == np.uint8
    assert box(a, 0)[1] > box(a, 0)[0] + 60  # +x feasible: green
    assert box(a, 1)[0] > box(a, 1)[1] + 60  # -x masked: red
    b = compose_frame(None, depth, g, FrameInfo("ae_td3", "rigid", 1, "approach", 4, (True, False) * 4, -0.25))
    assert not np.array_equal(a, b)  # the outline moves with the executed primitive
    c = compose_frame(None, depth, g, info(step=2))
    assert not np.array_equal(a[PANEL_H:], c[PANEL_H:]) and np.array_equal(a[:PANEL_H], c[:PANEL_H])
    with pytest.raises(ValueError, match="third_person"):
        compose_frame(np.zeros((240, 320)), depth, g, info())


def test_gif_fallback_and_a_failed_episode_leaves_no_file(tmp_path):
    frames = [compose_frame(None, np.full((40, 64), 0.3 + 0.1 * i), np.zeros((4, 10, 10)), info(i)) for i in range(3)]
    with EpisodeVideoWriter(tmp_path / "ep.gif", fps=5) as w:
        for f in frames:
            w.append(f)
    back = read_video(tmp_path / "ep.gif")
    assert back.shape == (3, H, W_NO_VIEW, 3)
    for suffix in (".gif", video_extension()):
        with pytest.raises(RuntimeError, match="boom"), EpisodeVideoWriter(tmp_path / f"bad{suffix}") as w:
            w.append(frames[0])
            raise RuntimeError("boom")
        with pytest.raises(ValueError, match="differs from the first"), EpisodeVideoWriter(tmp_path / f"bad{suffix}") as w:
            w.append(frames[0])
            w.append(frames[0][:, :320])
        assert EpisodeVideoWriter(tmp_path / f"none{suffix}").close() is None  # no frame: no file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.gif"]
    with pytest.raises(ValueError, match="suffix"):
        EpisodeVideoWriter(tmp_path / "x.avi")


def test_third_person_camera_sees_the_scene(one_torch_thread):
    """The fixed camera's frame is the 320x240 RGB the video uses, and it changes as the arm moves."""
    from pushavoid_trl.envs import make_orchard_env

    env = make_orchard_env("rigid", seed=1, render_camera=False)
    cam = ThirdPersonCamera(env)
    td = env.reset()
    first = cam()
    assert cam.available and first.shape == (240, 320, 3) and first.dtype == np.uint8
    for _ in range(15):
        td = env.step(td.set("action", torch.tensor(0)))["next"]  # +x: the arm reaches towards the tree
    assert np.abs(cam().astype(int) - first.astype(int)).mean() > 0.5
    env.close()


def test_with_opengl_off_the_camera_warns_once_and_gives_no_frame():
    """A real process with ``MUJOCO_GL=off`` (dm_control loads no GL backend; the eye-in-hand camera is off)."""
    import os
    import subprocess
    import sys

    code = (
        "import warnings; warnings.simplefilter('always')\n"
        "from pushavoid_trl.envs import make_orchard_env\n"
        "from pushavoid_trl.evaluation.video import ThirdPersonCamera\n"
        "env = make_orchard_env('rigid', seed=0, render_camera=False); env.reset()\n"
        "cam = ThirdPersonCamera(env)\n"
        "print('frames', cam(), cam(), cam.available)\n"
    )
    env = {**os.environ, "MUJOCO_GL": "off", "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "frames None None False" in out.stdout
    assert out.stderr.count("ThirdPersonUnavailable: third-person view skipped: RGB rendering needs OpenGL") == 1
