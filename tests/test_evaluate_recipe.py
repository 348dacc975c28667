"""The evaluator end to end with a stand-in episode function: every output file, paired seeds, and a clear
failure when the real env cannot be imported."""
import csv
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from _fake_episodes import fake_episode
from pushavoid_trl.evaluation.figures import video_extension
from pushavoid_trl.evaluation.runner import check_config, make_specs, run_evaluation
from pushavoid_trl.evaluation.video import ThirdPersonCamera, ThirdPersonUnavailable, read_video
from pushavoid_trl.gaussians import read_ply

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "recipes" / "conf"


def config(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def test_defaults_are_the_papers_protocol():
    cfg = config()
    assert cfg["methods"] == ["ae_td3", "td3", "dqn", "rrt_connect"]
    assert cfg["scenarios"] == ["single_flexible", "multi_flexible", "rigid", "hybrid"]
    assert cfg["trials"] == 20 and cfg["reference"] == "ae_td3"
    specs = make_specs(cfg)
    assert len(specs) == 4 * 4 * 20
    by_trial = {}
    for s in specs:
        by_trial.setdefault((s.scenario, s.trial), set()).add(s.seed)
    assert all(len(v) == 1 for v in by_trial.values())  # paired: one scene per trial for all methods
    assert len({next(iter(v)) for v in by_trial.values()}) == len(by_trial)  # distinct scenes
    ck = {s.method: s.checkpoint for s in specs}
    assert ck["ae_td3"].endswith("assets/checkpoints/ae_td3.pt") and ck["rrt_connect"] is None


def test_one_trial_smoke_writes_every_file(tmp_path, capsys):
    cfg = config("trials=1")
    paths = run_evaluation(cfg, tmp_path, episode_fn=fake_episode)
    expected = {"records.csv", "figure12.png"} | {f"{n}.{e}" for n in ("table3", "pooled") for e in ("md", "csv", "tex")}
    ext = video_extension()  # .mp4 with imageio-ffmpeg (a dependency), .gif without
    expected |= {f"videos/{m}_{s}{ext}" for m in cfg["methods"] for s in cfg["scenarios"]}
    assert set(paths) == expected
    for name in expected:
        assert (tmp_path / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(tmp_path / "records.csv")))
    assert len(rows) == 16 and {r["method"] for r in rows} == set(cfg["methods"])
    out = capsys.readouterr().out
    assert "Table 3 equivalent" in out and "p (Holm)" in out


def test_documented_checkpoint_override_needs_no_plus():
    """``checkpoints.td3=/path.pt`` (the README's form) works, as do ``+`` and ``++``; a typo is named."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("evaluate_recipe", ROOT / "recipes" / "evaluate.py")
    evaluate = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(evaluate)
    for form in ("checkpoints.td3=/x/td3.pt", "+checkpoints.td3=/x/td3.pt", "++checkpoints.td3=/x/td3.pt"):
        cfg = config(*evaluate.open_overrides([form, "trials=1"]))
        assert {s.method: s.checkpoint for s in make_specs(cfg)}["td3"] == "/x/td3.pt", form
    with pytest.raises(ValueError, match="td4"):
        check_config(config(*evaluate.open_overrides(["checkpoints.td4=/x.pt"])))


def test_bad_config_names_the_value():
    with pytest.raises(ValueError, match="foo"):
        check_config(config("methods=[ae_td3,foo]"))
    with pytest.raises(ValueError, match="reference"):
        check_config(config("methods=[td3,dqn]"))
    with pytest.raises(ValueError, match="time_basis"):
        check_config(config("time_basis=median"))


def test_video_list_films_trial_zero_of_the_listed_methods_only():
    specs = make_specs(config("trials=2", "video=[ae_td3]"))
    filmed = {(sp.method, sp.scenario) for sp in specs if sp.record_video}
    assert filmed == {("ae_td3", s) for s in config()["scenarios"]}
    assert all(sp.trial == 0 for sp in specs if sp.record_video)
    assert sum(sp.record_video for sp in make_specs(config("trials=2"))) == 4 * 4  # true: every method
    assert not any(sp.record_video for sp in make_specs(config("trials=2", "video=false")))
    with pytest.raises(ValueError, match="sac"):
        check_config(config("video=[ae_td3,sac]"))
    with pytest.raises(ValueError, match="video"):
        check_config(config("video=ae_td3"))


def test_real_episode_without_env_fails_clearly(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pushavoid_trl.evaluation.methods", types.ModuleType("pushavoid_trl.evaluation.methods"))
    with pytest.raises(RuntimeError, match="make_method_env.*does not make up results"):
        run_evaluation(config("trials=1", "methods=[ae_td3]", "scenarios=[rigid]"), tmp_path)
    assert not (tmp_path / "table3.md").exists()


def test_hydra_entry_with_workers(tmp_path):
    """The Hydra entry point in a fresh process, with episodes in 2 spawned workers."""
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{ROOT / 'tests'}", MPLBACKEND="Agg")
    cmd = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), "trials=2", "methods=[ae_td3,rrt_connect]",
           "scenarios=[rigid]", f"run_dir={tmp_path}", "episode_fn=_fake_episodes:fake_episode", "workers=2",
           f"hydra.run.dir={tmp_path / 'hydra'}", f"checkpoints.ae_td3={tmp_path / 'mine.pt'}"]  # documented form
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert (tmp_path / "config.yaml").exists() and (tmp_path / "figure12.png").exists()
    assert OmegaConf.load(tmp_path / "config.yaml").checkpoints.ae_td3 == str(tmp_path / "mine.pt")
    rows = list(csv.DictReader(open(tmp_path / "records.csv")))
    assert len(rows) == 4
    # the same records as an in-process run: workers change nothing
    again = tmp_path / "inproc"
    run_evaluation(config("trials=2", "methods=[ae_td3,rrt_connect]", "scenarios=[rigid]"), again,
                   episode_fn=fake_episode)
    assert (again / "records.csv").read_text() == (tmp_path / "records.csv").read_text()


def test_real_episode_loop_on_a_toy_env(tmp_path, monkeypatch):
    """orchard_episode itself (reset, policy, step, step_mdp, record, video) on a toy env that has the
    interface keys; RRT-Connect plans around the flexible block it cannot tell from a rigid one."""
    import _toy_orchard

    envs = types.ModuleType("pushavoid_trl.evaluation.methods")
    envs.make_method_env = lambda method, scenario, seed, **o: _toy_orchard.make_orchard_env(
        scenario=scenario, seed=seed, **o)
    envs.load_policy = _toy_orchard.load_policy
    envs.checkpoint_env_options = lambda checkpoint: {}  # the toy's policies read no primitive history
    monkeypatch.setitem(sys.modules, "pushavoid_trl.evaluation.methods", envs)
    cfg = config("trials=1", "methods=[rrt_connect]", "reference=rrt_connect", "scenarios=[rigid]", "max_steps=400")
    monkeypatch.setattr(ThirdPersonCamera, "_warned", set())
    with pytest.warns(ThirdPersonUnavailable, match="no task.render_overview") as caught:
        paths = run_evaluation(cfg, tmp_path)
    assert sum(issubclass(w.category, ThirdPersonUnavailable) for w in caught) == 1
    (row,) = list(csv.DictReader(open(tmp_path / "records.csv")))
    assert row["localized"] == row["grasped"] == row["harvested"] == "True"
    assert float(row["planning_s"]) == 0.25
    steps = int(row["steps"])
    assert 100 < steps < 400 and float(row["time_s"]) == pytest.approx(steps * _toy_orchard.DT + 0.25)
    frames = read_video(paths[f"videos/rrt_connect_rigid{video_extension()}"])
    assert frames.shape[0] == int(row["steps"])  # one frame per step: depth and map panels, overlay, no 3rd person
    back = read_ply(paths["videos/rrt_connect_rigid_map.ply"])
    assert len(back) == len(_toy_orchard._gaussians())  # the final map, every Gaussian of it


def test_low_grasp_wraps_only_the_listed_shielded_methods_and_bad_entries_are_named():
    assert config()["low_grasp"] == []  # off by default: the paper's protocol
    assert not any(s.low_grasp for s in make_specs(config("trials=1")))
    specs = make_specs(config("trials=1", "low_grasp=[ae_td3]", "low_grasp_below=0.01"))
    assert {s.method: s.low_grasp for s in specs} == {"ae_td3": {"below": 0.01}, "td3": None, "dqn": None,
                                                       "rrt_connect": None}
    assert not any(s.low_grasp for s in make_specs(config("trials=1", "low_grasp=[]")))
    check_config(config("methods=[bc]", "reference=bc"))  # a listed method that is not run is no error
    assert [s.low_grasp for s in make_specs(config("trials=1", "methods=[bc]", "reference=bc", "low_grasp=[bc]"))][0]
    for bad, name in [("low_grasp=[td3]", "td3"), ("low_grasp=[rrt_connect]", "rrt_connect"),
                      ("low_grasp=ae_td3", "low_grasp"), ("low_grasp_below=-1", "low_grasp_below")]:
        with pytest.raises(ValueError, match=name):
            check_config(config(bad))


@pytest.mark.parametrize("wrapper,extra,on,off,also_bad", [
    ("direct_place", [], True, False, []),
    ("loop_break", ["loop_break_revisits=4"], {"revisits": 4}, None, [("loop_break_revisits=0", "loop_break_revisits")]),
])
def test_direct_place_and_loop_break_wrap_only_the_listed_shielded_methods_and_bad_entries_are_named(
        wrapper, extra, on, off, also_bad):
    assert config()[wrapper] == []  # off by default: the paper's protocol
    assert not any(getattr(s, wrapper) for s in make_specs(config("trials=1")))
    specs = make_specs(config("trials=1", f"{wrapper}=[ae_td3]", *extra))
    assert {s.method: getattr(s, wrapper) for s in specs} == {"ae_td3": on, "td3": off, "dqn": off,
                                                                "rrt_connect": off}
    for bad, name in [(f"{wrapper}=[dqn]", "dqn"), (f"{wrapper}=[expert]", "expert"),
                      (f"{wrapper}=ae_td3", wrapper), *also_bad]:
        with pytest.raises(ValueError, match=name):
            check_config(config(bad))


def test_load_policy_puts_the_committed_actor_under_low_grasp_direct_place_and_loop_break():
    from pushavoid_trl.evaluation.methods import load_policy, make_method_env
    from pushavoid_trl.modules.direct_place import DirectPlace
    from pushavoid_trl.modules.loop_break import LoopBreak
    from pushavoid_trl.modules.low_grasp import LowGrasp

    ckpt = ROOT / "assets" / "checkpoints" / "ae_td3.pt"
    env = make_method_env("ae_td3", "single_flexible", 0, max_steps=5)
    try:
        policy = load_policy("ae_td3", env=env, checkpoint=ckpt, low_grasp={"below": 0.01})
        assert isinstance(policy, LowGrasp) and policy.below == 0.01
        both = load_policy("ae_td3", env=env, checkpoint=ckpt, low_grasp={}, direct_place=True)
        assert isinstance(both, DirectPlace) and isinstance(both.policy, LowGrasp)
        inner = load_policy("ae_td3", env=env, checkpoint=ckpt, direct_place=True, loop_break={"revisits": 3})
        assert isinstance(inner, DirectPlace) and isinstance(inner.policy, LoopBreak)  # the actor's own choices
        assert inner.policy.revisits == 3
        with pytest.raises(ValueError, match="loop_break: td3 runs unshielded"):
            load_policy("td3", env=env, checkpoint=ROOT / "assets" / "checkpoints" / "td3.pt", loop_break={})
        with pytest.raises(ValueError, match="direct_place: td3 runs unshielded"):
            load_policy("td3", env=env, checkpoint=ROOT / "assets" / "checkpoints" / "td3.pt", direct_place=True)
        with pytest.raises(ValueError, match="td3 runs unshielded"):
            load_policy("td3", env=env, checkpoint=ROOT / "assets" / "checkpoints" / "td3.pt", low_grasp={})
    finally:
        env.close()
