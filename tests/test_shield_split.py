"""The shield's three transforms composed by hand on the toy scene: one job each, public declared keys only."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import ActionMask, Compose, TransformedEnv
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import step_mdp

from pushavoid_trl.testing import PointRobotCapsules, PointRobotGaussianEnv, PointRobotPredictor
from pushavoid_trl.transforms.shield import ActionShield, MaskedArgmax, OverridePenalty, ShieldMask, make_shield

KEYS = dict(ee_pos_key=("robot", "ee_pos"), ee_quat_key=("robot", "ee_quat"), phase_key=("task", "phase"))

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class KeySpy(Transform):
    """Records every key it sees on the step's input (inverse and step) and in ``next``; changes nothing."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set = set()

    def _record(self, td):
        self.seen |= set(td.keys(True, True))

    def _inv_call(self, tensordict):
        self._record(tensordict)
        return tensordict

    def _step(self, tensordict, next_tensordict):
        self._record(tensordict)
        self._record(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        self._record(tensordict_reset)
        return tensordict_reset


def by_hand(spies=False, penalty=-0.25, **mask_kw):
    parts = [
        ShieldMask(PointRobotPredictor(), PointRobotCapsules(0.02), **{**KEYS, **mask_kw}),
        MaskedArgmax(8),
        OverridePenalty(penalty),
    ]
    if not spies:
        return Compose(*parts), []
    s = [KeySpy(), KeySpy()]
    return Compose(parts[0], s[0], parts[1], s[1], parts[2]), s


def prefs(seed):
    """Seeded uniform preference vectors, one step in five turned into a +1/-1 vector (ties for the margin)."""
    gen = torch.Generator().manual_seed(seed)

    def policy(td):
        p = torch.rand(*td.batch_size, 8, generator=gen) * 2 - 1
        if float(torch.rand((), generator=gen)) < 0.2:
            p = torch.where(p == p.amax(-1, keepdim=True), 1.0, -1.0)
        td.set("action", p)
        return td

    return policy


def declared(env) -> set:
    specs = [env.full_observation_spec, env.full_action_spec, env.full_reward_spec, env.full_done_spec,
             env.full_state_spec]
    return {k for s in specs for k in s.keys(True, True)}


def test_hand_composed_parts_equal_the_default_and_pass_only_declared_keys():
    kw = dict(cache_break_actions=(6, 7))
    hand, spies = by_hand(spies=True, **kw)
    env_hand = TransformedEnv(PointRobotGaussianEnv(map_seed=8), hand)
    env_default = TransformedEnv(PointRobotGaussianEnv(map_seed=8),
                                 make_shield(PointRobotPredictor(), PointRobotCapsules(0.02), penalty=-0.25,
                                             **KEYS, **kw))
    assert isinstance(env_default.transform, Compose)
    runs = []
    for env in (env_hand, env_default):
        env.set_seed(8)
        runs.append(env.rollout(300, prefs(18), break_when_any_done=False))
    a, b = runs
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for k in a.keys(True, True):
        assert torch.equal(a[k], b[k]), k  # bit for bit
    assert a["next", "shield", "overridden"].any() and (~a["next", "shield", "recomputed"]).any()
    # nothing crosses between the parts but keys the env's specs declare, and no private entry at all
    public = declared(env_hand)
    seen = spies[0].seen | spies[1].seen
    crossing = {k for k in seen if k != "next" and not (isinstance(k, tuple) and k[0] == "next")}
    assert not [k for k in crossing if any(str(p).startswith("_") for p in (k if isinstance(k, tuple) else (k,)))]
    assert crossing <= public, sorted(map(str, crossing - public))
    for key in (("shield", "overridden"), ("shield", "all_masked"), ("shield", "action_index"), "action_mask",
                ("shield", "margin")):
        assert key in env_hand.observation_spec.keys(True, True), key
    assert set(a.keys(True, True)) - {"next"} <= public | {("next", k) if isinstance(k, str) else ("next", *k)
                                                           for k in public}


def test_the_inverse_leaves_the_callers_observation_alone():
    env = TransformedEnv(PointRobotGaussianEnv(rigid_centers=[[0.01, 0.0, 0.0]], start_jitter=0.0,
                                               sigma_range=(0.014, 0.015), map_seed=7), by_hand()[0])
    td = env.reset()
    assert not bool(td["shield", "overridden"])
    td["action"] = torch.linspace(1, -1, 8)  # boxed in: every primitive is masked
    out = env.step(td)
    assert bool(out["next", "shield", "overridden"]) and bool(out["next", "shield", "all_masked"])
    assert not bool(out["shield", "overridden"]) and int(out["shield", "action_index"]) == -1  # the step's input
    assert out["action"].shape == (8,)  # the caller still holds its preference vector
    assert torch.isclose(out["next", "reward"] - (-(out["next", "robot", "ee_pos"] - env.base_env.goal).norm()),
                         torch.tensor(-0.25)).all()
    step_mdp(out)


def test_each_part_has_one_job():
    base = PointRobotGaussianEnv(map_seed=0)
    # the mask alone feeds torchrl's ActionMask (index actions, nothing replaced, no penalty)
    env = TransformedEnv(base, Compose(ShieldMask(PointRobotPredictor(), PointRobotCapsules(0.02), **KEYS),
                                       ActionMask()))
    torch.manual_seed(0)
    r = env.rollout(100)
    assert r["action_mask"].gather(-1, r["action"][:, None]).all() and not r["action_mask"].all()
    assert ("shield", "overridden") not in r["next"].keys(True, True)
    # the penalty refuses to run without a declared shield/overridden
    with pytest.raises(KeyError, match="overridden"):
        TransformedEnv(PointRobotGaussianEnv(), Compose(
            ShieldMask(PointRobotPredictor(), PointRobotCapsules(0.02), **KEYS), OverridePenalty())).observation_spec
    # and the argmax without a mask before it
    with pytest.raises(KeyError, match="action_mask"):
        TransformedEnv(PointRobotGaussianEnv(), MaskedArgmax(8)).observation_spec


def test_compat_actionshield_is_the_composition_and_switches_both_parts():
    shield = ActionShield(PointRobotPredictor(), PointRobotCapsules(0.02), penalty=-0.3, **KEYS)
    assert [type(t) for t in shield.transforms] == [ShieldMask, MaskedArgmax, OverridePenalty]
    assert shield.penalty == -0.3 and shield.k_sigma == 2.0 and shield.action_mode == "preference"
    shield.enabled = False
    assert not shield.mask.enabled and not shield.argmax.enabled
    with pytest.raises(ValueError, match="action_mode"):
        ActionShield(PointRobotPredictor(), PointRobotCapsules(0.02), action_mode="greedy", **KEYS)


def test_a_cloned_shield_keeps_its_type_and_behaviour():
    shield = ActionShield(PointRobotPredictor(), PointRobotCapsules(0.02), penalty=-0.25, **KEYS)
    twin = shield.clone()
    assert type(twin) is ActionShield and twin.penalty == -0.25 and twin.mask is not shield.mask
    runs = []
    for t in (shield, twin):
        env = TransformedEnv(PointRobotGaussianEnv(map_seed=8), t)
        env.set_seed(8)
        runs.append(env.rollout(60, prefs(18), break_when_any_done=False))
    assert (runs[0] == runs[1]).all()
