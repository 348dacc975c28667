"""`make pilot` saves its video, map PLY and map figure; the map figure; the README pictures' command."""
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest
from plyfile import PlyData

from pushavoid_trl.evaluation.figures import map_figure
from pushavoid_trl.gaussians import empty_map, read_ply

ROOT = Path(__file__).resolve().parents[1]


def test_pilot_saves_video_map_ply_and_map_figure(tmp_path, one_torch_thread):
    from pushavoid_trl.evaluation.video import read_video
    from pushavoid_trl.run import main

    out = main([f"out={tmp_path}", "max_steps=8", "scenario=rigid"])
    assert out["steps"] == 8 and out["truncated"]
    assert read_video(out["video"]).shape == (8, 320, 960, 3)  # one frame a step, third-person view in it
    vertices = PlyData.read(out["map"])["vertex"].data
    assert len(vertices) == out["gaussians"] > 0
    back = read_ply(out["map"])
    assert set(back["sem"].argmax(-1).tolist()) <= {1, 2, 3}  # the map holds fruit/flexible/rigid only
    assert iio.imread(out["map_figure"]).shape[0] > 300
    with pytest.raises(SystemExit, match="frame_every"):
        main([f"out={tmp_path}", "frame_every=0"])


def test_map_figure_draws_two_views_and_an_empty_map(tmp_path):
    from test_gaussian_ply import random_map

    m = random_map(40, 48)
    m["mean"][:40] *= 0.2
    img = iio.imread(map_figure(m, tmp_path / "map.png", dpi=60))
    assert img.shape[1] > 1.5 * img.shape[0]  # two panels side by side
    assert img[..., :3].std() > 10
    empty = iio.imread(map_figure(empty_map((), 8), tmp_path / "empty.png", dpi=60))
    assert empty.shape == img.shape
    with pytest.raises(ValueError, match="views"):
        map_figure(m, tmp_path / "x.png", views=("top", "back"))


def test_visuals_recipe_makes_a_still_and_a_map_figure_from_saved_files(tmp_path):
    from pushavoid_trl.evaluation.video import EpisodeVideoWriter
    from pushavoid_trl.gaussians import export_ply
    from test_gaussian_ply import random_map

    video = tmp_path / "ep.gif"
    with EpisodeVideoWriter(video, fps=5) as w:
        for i in range(4):
            w.append(np.full((32, 48, 3), 60 * i, np.uint8))
    ply = export_ply(random_map(10, 12), tmp_path / "m.ply")
    script = str(ROOT / "recipes" / "visuals.py")
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    subprocess.run([sys.executable, script, "still", str(video), str(tmp_path / "s.png"), "--frame", "2"],
                   check=True, env=env)
    assert (iio.imread(tmp_path / "s.png") == 120).all()
    subprocess.run([sys.executable, script, "map", str(ply), str(tmp_path / "f.png")], check=True, env=env)
    assert (tmp_path / "f.png").stat().st_size > 1000
