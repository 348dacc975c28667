"""Evaluation validity: no evaluated method reads privileged state.

Every method of the evaluator's registry runs one (short) real episode through ``orchard_episode`` with its
policy behind a guard: the policy sees the TensorDict without ``info/*``, and the env's ``task.scene`` (the
simulator's fruit and branches) raises if touched while the policy runs. The metrics still read ``info/*``
afterwards (the record is built from them). The scripted expert is the one method that reads the scene by
design (``PRIVILEGED_METHODS``): the same guard must catch it, which shows the guard works.
"""
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("mujoco")

from pushavoid_trl.evaluation import runner  # noqa: E402
from pushavoid_trl.evaluation import methods as policy_mod  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STEPS = 6  # enough for every policy to act (RRT: look, plan, follow); the guard is on every call


class PrivilegedAccess(AssertionError):
    pass


class _ForbiddenScene:
    def __getattr__(self, name):
        raise PrivilegedAccess(f"policy read task.scene.{name}")


class Guarded(torch.nn.Module):
    """Runs ``inner`` on ``td`` minus ``info/*`` with ``task.scene`` swapped for a trap, then copies the
    policy's outputs back for the env step."""

    def __init__(self, inner, task):
        super().__init__()
        self.inner, self.task, self.calls = inner, task, 0

    def forward(self, td):
        self.calls += 1
        assert "info" in td.keys(), "the env must still provide info/* (the metrics read it)"
        seen = td.exclude("info")
        scene, self.task.scene = self.task.scene, _ForbiddenScene()
        try:
            out = self.inner(seen)
        finally:
            self.task.scene = scene
        return td.update(out.exclude("info") if "info" in out.keys() else out)


def _guarded_loader(calls: list):
    real = policy_mod.load_policy

    def load(method, *, env, checkpoint, seed=0, **kw):
        g = Guarded(real(method, env=env, checkpoint=checkpoint, seed=seed, **kw), env.base_env.task)
        calls.append(g)
        return g
    return load


EVALUATED = [m for m in runner.METHODS if m not in policy_mod.PRIVILEGED_METHODS]


def _spec(method):
    ckpt = str(ROOT / "assets" / "checkpoints" / f"{method}.pt") if method in runner.LEARNED else None
    return runner.EpisodeSpec(method, "hybrid", 0, runner.paired_seed(0, "hybrid", 1), STEPS, ckpt, False, {}, {})


def test_registry_lists_every_method_the_pipeline_knows():
    assert set(runner.METHODS) == set(policy_mod.METHOD_ENV)
    assert set(policy_mod.PRIVILEGED_METHODS) == {"expert"}
    # the default evaluation holds no privileged method
    import yaml

    with open(ROOT / "recipes" / "conf" / "evaluate.yaml") as f:
        default = yaml.safe_load(f)["methods"]
    assert not set(default) & set(policy_mod.PRIVILEGED_METHODS) and "rrt_connect_push" not in default


@pytest.mark.parametrize("method", EVALUATED)
def test_method_runs_without_privileged_state(method, monkeypatch):
    torch.set_num_threads(1)
    calls = []
    monkeypatch.setattr("pushavoid_trl.evaluation.methods.load_policy", _guarded_loader(calls))
    out = runner.orchard_episode(_spec(method))
    (g,) = calls
    assert g.calls >= 1
    r = out.record  # the metrics read info/* after the policy: sim time is there
    assert r.method == method and r.steps >= 1 and np.isfinite(r.time_s) and r.time_s > 0


def test_ae_td3_under_the_low_grasp_runs_without_privileged_state(monkeypatch):
    """The evaluator's option ``low_grasp=[ae_td3]`` wraps AE-TD3 in ``LowGrasp`` (recipes/conf/evaluate.yaml): it
    reads ``proprio`` and the shield's mask, never ``info/*`` or the scene."""
    torch.set_num_threads(1)
    calls = []
    monkeypatch.setattr("pushavoid_trl.evaluation.methods.load_policy", _guarded_loader(calls))
    spec = _spec("ae_td3")
    out = runner.orchard_episode(runner.EpisodeSpec(**{**spec.__dict__, "low_grasp": {"below": 0.005}}))
    (g,) = calls
    assert type(g.inner).__name__ == "LowGrasp" and g.calls >= 1 and out.record.steps >= 1


def test_the_guard_catches_a_privileged_reader(monkeypatch):
    """The expert reads info/fruit_pos and the scene; the old RRT goal (the simulator's fruit, kept only as the
    ``goal_source=simulator`` diagnostic) reads task.scene: both are caught."""
    torch.set_num_threads(1)
    monkeypatch.setattr("pushavoid_trl.evaluation.methods.load_policy", _guarded_loader([]))
    with pytest.raises((PrivilegedAccess, KeyError)):
        runner.orchard_episode(_spec("expert"))
    spec = _spec("rrt_connect_push")
    spec = runner.EpisodeSpec(*[getattr(spec, f) for f in ("method", "scenario", "trial", "seed", "max_steps",
                                                           "checkpoint", "record_video", "options")],
                              planner={"goal_source": "simulator"})
    with pytest.raises(PrivilegedAccess, match="scene.fruit"):
        runner.orchard_episode(spec)


def test_the_expert_runs_through_the_evaluator_shielded():
    """``methods=[expert]`` in the evaluator: the expert's graded preferences go to the shield as ``action``."""
    torch.set_num_threads(1)
    out = runner.orchard_episode(_spec("expert"))
    assert out.record.method == "expert" and out.record.steps == STEPS
