"""Tables, Figure 12 and the side-by-side video, on records that reproduce the paper's Table 3."""
import imageio.v3 as iio
import numpy as np
import pandas as pd
import pytest

from _paper_table3 import METHODS, SCENARIOS, TABLE3, paper_records
from pushavoid_trl.evaluation.figures import (
    figure12, render_gaussian_obs, side_by_side, video_extension, write_episode_video, colorize_depth,
)
from pushavoid_trl.evaluation.tables import pooled_table, scenario_table, write_tables


@pytest.fixture(scope="module")
def records():
    return paper_records()


def test_table3_reproduces_the_paper(records):
    t3 = scenario_table(records, METHODS, SCENARIOS)
    assert list(t3["scenario"].unique()) == list(SCENARIOS)
    for row in t3.itertuples():
        g, h, c, t = TABLE3[row.scenario][row.method]
        assert round(100 * row.grasp_rate, 1) == g
        assert round(100 * row.harvest_rate, 1) == h
        assert round(100 * row.collision_rate, 1) == c
        assert round(row.time_mean, 1) == t
        assert row.grasp_lo < row.grasp_rate < row.grasp_hi and row.time_lo < row.time_mean < row.time_hi


def test_pooled_table_matches_section_33(records):
    df = pooled_table(records, METHODS, reference="ae_td3").set_index("method")
    pct = lambda m, k: round(100 * df.loc[m, f"{k}_rate"], 1)  # noqa: E731
    assert pct("ae_td3", "harvest") == 81.2 and pct("rrt_connect", "harvest") == 53.8
    assert pct("ae_td3", "grasp") == 87.5 and pct("rrt_connect", "grasp") == 66.2 and pct("td3", "grasp") == 75.0
    assert pct("ae_td3", "collision") == 12.3 and pct("rrt_connect", "collision") == 27.9
    # 10.975 and 14.825 exactly, printed as 10.98 and 14.83 (binary floats sit either side of the 5)
    assert df.loc["ae_td3", "time_mean"] == pytest.approx(10.975) and df.loc["rrt_connect", "time_mean"] == pytest.approx(14.825)
    assert [round(df.loc[m, "p_holm"], 5) for m in ("rrt_connect", "dqn", "td3")] == [0.00061, 0.01670, 0.02043]
    assert pd.isna(df.loc["ae_td3", "p_holm"]) and bool(df.loc["td3", "significant"])


def test_write_tables_all_formats(records, tmp_path, capsys):
    paths = write_tables(records, tmp_path, METHODS, SCENARIOS)
    assert sorted(paths) == sorted(f"{n}.{e}" for n in ("table3", "pooled") for e in ("md", "csv", "tex"))
    assert all(p.stat().st_size > 0 for p in paths.values())
    md = paths["pooled.md"].read_text()
    assert "81.2 (65/80)" in md and "0.00061 *" in md
    tex = paths["table3.tex"].read_text()
    assert tex.startswith("\\begin{table}") and "Grasp success (\\%)" in tex and "ae\\_td3" in tex
    ptex = paths["pooled.tex"].read_text()
    assert "95\\% CIs" in ptex and "95% CIs" not in ptex  # an unescaped % would comment out the caption's rest
    assert pd.read_csv(paths["table3.csv"]).shape[0] == 16
    assert "Table 3 equivalent" in capsys.readouterr().out


def test_figure12(records, tmp_path):
    t3 = scenario_table(records, METHODS, SCENARIOS)
    pooled = pooled_table(records, METHODS)
    path = figure12(t3, pooled, tmp_path / "figure12.png", METHODS, SCENARIOS, dpi=50)
    img = iio.imread(path)
    assert img.shape[0] == 400 and img.shape[1] == 600 and img[..., :3].std() > 10


def test_video_side_by_side(tmp_path):
    rng = np.random.default_rng(0)
    cams = [colorize_depth(rng.uniform(0.2, 1.5, (40, 64))) for _ in range(3)]
    maps = []
    for _ in range(3):
        g = np.zeros((4, 10, 10))
        g[0] = rng.uniform(0.3, 1.0, (10, 10))
        g[1, 2:4, 2:4] = 1.0
        g[3, 6:, :] = 1.0
        maps.append(render_gaussian_obs(g))
    r, g, b = (int(v) for v in maps[0][2, 2])
    assert r > g + 50 and r > b + 50 and maps[0][0, 0].sum() == 0  # fruit red, empty black
    frame = side_by_side(cams[0], maps[0])
    assert frame.shape == (40, 64 + 2 + 40, 3) and np.array_equal(frame[:, :64], cams[0])
    ext = video_extension()
    assert ext in (".gif", ".mp4")
    path = write_episode_video(cams, maps, tmp_path / "episode.gif", fps=5)
    back = iio.imread(path, index=None)
    assert back.shape[0] == 3 and back.shape[1:3] == (40, 106)
    with pytest.raises(ValueError, match="as many"):
        write_episode_video(cams, maps[:2], tmp_path / "x.gif")
    with pytest.raises(ValueError, match="suffix"):
        write_episode_video(cams, maps, tmp_path / "x.avi")


def test_figure12_draws_degenerate_intervals_without_failing(tmp_path):
    """All-success, all-failure and identical-time cells (CI bounds at or a rounding error past the estimate)."""
    from pushavoid_trl.evaluation.figures import figure12
    from pushavoid_trl.evaluation.metrics import EpisodeRecord
    from pushavoid_trl.evaluation.tables import pooled_table, scenario_table

    recs = []
    for s in ("rigid", "hybrid"):
        for i in range(5):
            recs.append(EpisodeRecord("ae_td3", s, i, True, False, False, False, 30.0, 600))
            recs.append(EpisodeRecord("rrt_connect", s, i, True, True, True, True, 12.0 + 0.1 * i, 250))
    methods, scenarios = ["ae_td3", "rrt_connect"], ["rigid", "hybrid"]
    t3 = scenario_table(recs, methods, scenarios, "localized")
    pooled = pooled_table(recs, methods=methods, reference="ae_td3", alpha=0.05, time_basis="localized")
    out = figure12(t3, pooled, tmp_path / "figure12.png", methods, scenarios)
    assert out.is_file() and out.stat().st_size > 1000
