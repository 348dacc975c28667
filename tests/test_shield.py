"""ActionShield on the toy scene: a point robot among Gaussian obstacles."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical
from torchrl.envs import ActionMask, Compose, SerialEnv, TransformedEnv, check_env_specs
from torchrl.envs.utils import step_mdp
from torchrl.modules import QValueModule

from pushavoid_trl.testing import PointRobotCapsules, PointRobotGaussianEnv, PointRobotPredictor
from pushavoid_trl.transforms.shield import ActionShield

KEYS = dict(ee_pos_key=("robot", "ee_pos"), ee_quat_key=("robot", "ee_quat"), phase_key=("task", "phase"))

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_shield(**kw) -> ActionShield:
    kw = {**KEYS, **kw}
    return ActionShield(PointRobotPredictor(), PointRobotCapsules(0.02), **kw)


def make_env(shield_kw=None, batch_size=(), **env_kw) -> TransformedEnv:
    env = PointRobotGaussianEnv(batch_size=batch_size, **env_kw)
    return TransformedEnv(env, make_shield(**(shield_kw or {})))


class RandomPreferences:
    """Seeded uniform preference vectors in [-1, 1]^8 (a random-preference policy)."""

    def __init__(self, seed: int) -> None:
        self.gen = torch.Generator().manual_seed(seed)

    def __call__(self, td):
        td.set("action", torch.rand(*td.batch_size, 8, generator=self.gen) * 2 - 1)
        return td


def rollout(env, steps, seed, policy_seed):
    env.set_seed(seed)
    return env.rollout(steps, RandomPreferences(policy_seed), break_when_any_done=False)


# -------------------------------------------------------------------------------------------------- safety
def test_shield_keeps_random_policy_out_of_rigid_gaussians():
    """Zero rigid contacts with the shield (no cache; paper's cache; cache with its safety margin), some without."""
    variants = {
        "no cache": {"cache": False},
        "paper cache": {},
        "cache + margin": {"cache_margin": 0.02},
        "swept selection": {"selection": "swept", "max_obstacles": 16},
    }
    steps, seeds = 300, (0, 1)
    hits_off = 0
    for seed in seeds:
        off = rollout(make_env({"enabled": False}, map_seed=seed), steps, seed, 10 + seed)
        hits_off += int(off["next", "info", "rigid_contact"].sum())
        assert not off["next", "shield", "overridden"].any()  # the unshielded run is really unshielded
    assert hits_off > 0, "the unshielded policy never met a rigid Gaussian: the safety test could not fail"
    for name, kw in variants.items():
        for seed in seeds if name == "paper cache" else seeds[:1]:
            on = rollout(make_env(kw, map_seed=seed), steps, seed, 10 + seed)
            assert int(on["next", "info", "rigid_contact"].sum()) == 0, (name, seed)
            assert on["next", "shield", "overridden"].any()  # the shield did intervene


def test_shield_works_on_batched_env():
    env = make_env({}, batch_size=(2,), map_seed=3)
    r = rollout(env, 200, 3, 13)
    assert r.batch_size == (2, 200)
    assert r["next", "action_mask"].shape == (2, 200, 8)
    assert int(r["next", "info", "rigid_contact"].sum()) == 0
    # the two envs go their own ways, so their caches expire at different steps
    rec = r["next", "shield", "recomputed"].squeeze(-1)
    assert (rec[0] != rec[1]).any()


def test_flexible_gaussians_do_not_block():
    env = make_env({}, num_rigid=0, num_flexible=48, map_seed=4)
    r = rollout(env, 300, 4, 14)
    assert r["next", "action_mask"].all() and r["action_mask"].all()
    assert not r["next", "shield", "overridden"].any()
    assert r["next", "info", "flexible_contact"].any()  # it pushed through flexible Gaussians
    # relabel the very same map as rigid: now the shield masks
    env_rigid = make_env({}, num_rigid=48, num_flexible=0, map_seed=4)
    r2 = rollout(env_rigid, 300, 4, 14)
    assert not r2["next", "action_mask"].all()


# -------------------------------------------------------------------------------------------------- cache
def test_cache_never_serves_outside_criteria():
    shield_kw = dict(cache_max_dx=0.02, cache_max_dtheta_deg=5.0, cache_max_steps=10)
    env = make_env(shield_kw, yaw_per_step_deg=2.0, map_seed=5)
    shield = env.transform
    r = rollout(env, 300, 5, 15)
    keys = ("action_mask", ("shield",), ("robot",), ("task",))
    steps = torch.cat([r[0].select(*keys)[None], r["next"].select(*keys)])
    gaussians = r[0].select("gaussians")
    rec = torch.cat([torch.ones(1, dtype=torch.bool), r["next", "shield", "recomputed"].squeeze(-1)])
    served, last = 0, 0
    fired = {"dx": 0, "dtheta": 0, "phase": 0}
    for t in range(1, steps.shape[0]):
        cur, ref = steps[t], steps[last]
        dx = float((cur["robot", "ee_pos"] - ref["robot", "ee_pos"]).norm())
        dq = (cur["robot", "ee_quat"] * ref["robot", "ee_quat"]).sum().abs().clamp(max=1)
        dtheta = math.degrees(2 * math.acos(float(dq)))
        phase_same = bool((cur["task", "phase"] == ref["task", "phase"]).all())
        crit = {"dx": dx <= 0.02, "dtheta": dtheta <= 5.0 + 1e-4, "age": (t - last) <= 10, "phase": phase_same}
        if not all(crit.values()):
            assert rec[t], f"step {t}: mask served outside the criteria {crit}"
            for name in fired:
                fired[name] += int(not crit[name])
        else:
            assert not rec[t], f"step {t}: recomputed although every criterion held"
        if rec[t]:
            last = t
            fresh, _, _ = shield.compute_mask(cur.select(("robot",)).update(gaussians))
            assert torch.equal(fresh, cur["action_mask"])  # a recomputed mask is the current geometry's
        else:
            served += 1
            assert torch.equal(cur["action_mask"], ref["action_mask"])  # served = the cached mask
    assert served > 50 and all(v > 0 for v in fired.values()), fired
    count = r["next", "shield", "recompute_count"][-1].item()
    assert count == int(rec.sum())  # the running count includes the reset's computation


def test_phase_change_forces_recompute():
    env = make_env({"cache_max_steps": 100}, map_seed=6, start_jitter=0.0)
    td = env.reset()
    # gripper primitives: the robot stands still, only the phase flips on close/open
    recomputed = _recomputed_per_step(env, td, [6, 6, 7, 7, 6])
    # open (same phase): cached; close (phase 0 -> 1): recompute; close again: cached; open: recompute
    assert recomputed == [False, False, True, False, True]


def test_cache_break_actions_force_a_recompute_after_those_primitives():
    # the orchard breaks the cache after open/close: they move the fingers, which the pose criteria do not see
    env = make_env({"cache_max_steps": 100, "cache_break_actions": (6,)}, map_seed=6, start_jitter=0.0)
    td = env.reset()
    recomputed = _recomputed_per_step(env, td, [6, 6, 7, 7, 6])
    # open: recompute (a break action) twice; close (phase flips): recompute, close again: cached; open: recompute
    assert recomputed == [True, True, True, False, True]
    with pytest.raises(ValueError, match="cache_break_actions"):
        make_shield(cache_break_actions=(8,))


def test_stale_cache_expires_after_max_steps():
    env = make_env({"cache_max_steps": 10}, map_seed=6, start_jitter=0.0)
    td = env.reset()
    recomputed = []
    for _ in range(23):  # "open" while open: nothing moves, only the age grows
        pref = torch.full((8,), -1.0)
        pref[6] = 1.0
        td["action"] = pref
        td = env.step(td)
        recomputed.append(bool(td["next", "shield", "recomputed"]))
        td = step_mdp(td)
    assert [i + 1 for i, x in enumerate(recomputed) if x] == [11, 22]


# -------------------------------------------------------------------------------------------------- inverse
def _boxed_in_env():
    # a rigid Gaussian right on the start: every primitive (and standing still) is inside its envelope
    return make_env({}, rigid_centers=[[0.01, 0.0, 0.0]], start_jitter=0.0, sigma_range=(0.014, 0.015), map_seed=7)


def test_all_masked_falls_back_to_least_risk_primitive():
    env = _boxed_in_env()
    td = env.reset()
    assert not td["action_mask"].any()
    margin = td["shield", "margin"]
    td["action"] = torch.linspace(1, -1, 8)  # raw argmax 0 = +x, straight into the obstacle
    out = env.step(td)
    nxt = out["next"]
    assert bool(nxt["shield", "all_masked"]) and bool(nxt["shield", "overridden"])
    assert int(nxt["shield", "action_index"]) == int(margin.argmax()) == 1  # -x: away from the obstacle
    assert nxt["robot", "ee_pos"][0] < td["robot", "ee_pos"][0]
    # garbage preferences do not crash it either
    td2 = step_mdp(out)
    td2["action"] = torch.full((8,), float("nan"))
    env.step(td2)


def test_penalty_fires_exactly_when_raw_argmax_is_masked():
    penalty = -0.25
    env = make_env({"penalty": penalty}, map_seed=8)
    r = rollout(env, 300, 8, 18)
    pref, mask = r["action"], r["action_mask"]
    raw = pref.argmax(-1)
    raw_masked = ~mask.gather(-1, raw[:, None]).squeeze(-1)
    overridden = r["next", "shield", "overridden"].squeeze(-1)
    assert torch.equal(overridden, raw_masked)
    assert raw_masked.any() and (~raw_masked).any()
    base = -(r["next", "robot", "ee_pos"] - env.base_env.goal).norm(dim=-1)
    assert torch.allclose(r["next", "reward"].squeeze(-1) - base, penalty * raw_masked.float(), atol=1e-6)
    # the executed index is the masked argmax
    idx = r["next", "shield", "action_index"].squeeze(-1)
    expect = pref.masked_fill(~mask, float("-inf")).argmax(-1)
    all_masked = ~mask.any(-1)
    assert torch.equal(idx[~all_masked], expect[~all_masked])
    assert mask.gather(-1, idx[:, None])[~all_masked].all()


def test_disabled_shield_is_plain_argmax_with_all_true_mask():
    env = make_env({"enabled": False}, map_seed=9)
    r = rollout(env, 100, 9, 19)
    assert r["action_mask"].all() and r["next", "action_mask"].all()
    assert torch.equal(r["next", "shield", "action_index"].squeeze(-1), r["action"].argmax(-1))
    assert not r["next", "shield", "overridden"].any()


# -------------------------------------------------------------------------------------------------- specs
def test_specs_declare_outer_preferences_and_inner_index():
    env = make_env({})
    assert isinstance(env.action_spec, Bounded) and env.action_spec.shape == (8,)
    assert (env.action_spec.space.low == -1).all() and (env.action_spec.space.high == 1).all()
    assert isinstance(env.base_env.action_spec, Categorical) and env.base_env.action_spec.space.n == 8
    assert env.observation_spec["action_mask"].dtype == torch.bool
    check_env_specs(env, seed=0)
    check_env_specs(make_env({}, batch_size=(2,)), seed=0)
    check_env_specs(make_env({"enabled": False}), seed=0)


def test_check_env_specs_on_serial_env_batches():
    def mk():
        return make_env({}, map_seed=1)

    inner = SerialEnv(2, mk)  # shield inside every worker
    check_env_specs(inner, seed=0)
    outer = TransformedEnv(SerialEnv(2, lambda: PointRobotGaussianEnv(map_seed=1)), make_shield())
    check_env_specs(outer, seed=0)  # shield on the batch
    for e in (inner, outer):
        e.close()  # torchrl's batched env raises torch's thread count on close; the fixture resets it


def test_bad_configuration_names_the_key():
    env = PointRobotGaussianEnv()
    with pytest.raises(KeyError, match="no_such"):
        TransformedEnv(env, make_shield(map_keys={"mean": ("gaussians", "no_such")})).observation_spec
    with pytest.raises(ValueError, match="unknown map_keys"):
        make_shield(map_keys={"means": "x"})
    with pytest.raises(ValueError, match=r"\(\.\.\., 8, H, dof\)"):
        bad = ActionShield(lambda td: torch.zeros(3, 4), PointRobotCapsules(), **KEYS)
        bad.compute_mask(PointRobotGaussianEnv().reset())


# -------------------------------------------------------------------------------------------------- DQN
def test_action_mask_feeds_torchrl_action_mask_for_dqn():
    """Index mode + torchrl's ActionMask: random and Q-value actions respect the shield's mask."""
    base = PointRobotGaussianEnv(map_seed=0)
    env = TransformedEnv(base, Compose(make_shield(action_mode="index"), ActionMask()))
    assert isinstance(env.action_spec, Categorical)
    check_env_specs(env, seed=0)
    torch.manual_seed(0)
    r = env.rollout(200)  # random actions sampled from the masked spec
    act = r["action"]
    assert r["action_mask"].gather(-1, act[:, None]).all()
    assert not r["next", "shield", "overridden"].any()
    assert not r["action_mask"].all()  # the mask did bite
    assert int(r["next", "info", "rigid_contact"].sum()) == 0
    # a greedy Q-value head with the same mask never picks a masked primitive
    qv = QValueModule(action_space="categorical", action_mask_key="action_mask")
    td = TensorDict({"action_value": torch.randn(200, 8), "action_mask": r["action_mask"]}, [200])
    picked = qv(td)["action"]
    assert r["action_mask"].gather(-1, picked[:, None]).all()


def test_index_mode_still_replaces_a_masked_index():
    env = TransformedEnv(PointRobotGaussianEnv(map_seed=0), make_shield(action_mode="index"))
    env.set_seed(0)
    gen = torch.Generator().manual_seed(0)

    def policy(td):
        td["action"] = torch.randint(0, 8, (), generator=gen)
        return td

    r = env.rollout(200, policy)
    assert int(r["next", "info", "rigid_contact"].sum()) == 0
    raw_masked = ~r["action_mask"].gather(-1, r["action"][:, None]).squeeze(-1)
    assert torch.equal(r["next", "shield", "overridden"].squeeze(-1), raw_masked) and raw_masked.any()


def test_forward_outside_an_env_recomputes_every_state():
    env = make_env({}, map_seed=2)
    r = rollout(env, 30, 2, 12)
    shield = make_shield()  # a fresh, unattached shield reads stored states
    states = r["next"].exclude("shield", "action_mask")
    out = shield(states.clone())
    assert out["action_mask"].shape == (30, 8)
    for t in (0, 7, 29):
        mask, _, _ = env.transform.compute_mask(states[t])
        assert torch.equal(out["action_mask"][t], mask)


# ------------------------------------------------------------------------------------------- tie-break
_TIE_MARGIN = torch.tensor([-0.5, 0.1, 0.6, 0.3, 0.9, 0.2, 0.4, 0.05])  # primitive 0 masked; 4 is the safest


def _fixed_mask(td):
    batch = td.batch_size
    margin = _TIE_MARGIN.expand(*batch, 8).clone()
    return margin >= 0, margin, torch.zeros(*batch, 1, dtype=torch.int64)


@pytest.mark.parametrize("mode", ["preference", "index"])
def test_masked_preference_with_ties_goes_to_largest_margin(mode):
    env = TransformedEnv(PointRobotGaussianEnv(map_seed=0), make_shield(mask_fn=_fixed_mask, action_mode=mode))
    env.set_seed(0)
    td = env.reset()
    # the expert's old +1/-1 vector (or index 0): its choice is masked and seven entries tie at -1
    td["action"] = torch.tensor([1.0] + [-1.0] * 7) if mode == "preference" else torch.tensor(0)
    nxt = env.step(td)["next"]
    assert bool(nxt["shield", "overridden"])
    assert int(nxt["shield", "action_index"]) == 4  # not the lowest feasible index (1)


def test_graded_preference_falls_to_its_second_choice():
    env = TransformedEnv(PointRobotGaussianEnv(map_seed=0), make_shield(mask_fn=_fixed_mask))
    env.set_seed(0)
    td = env.reset()
    # a ranking: 0 first (masked), 3 second; the margin only breaks ties, it does not override the ranking
    td["action"] = torch.tensor([1.0, -1.0, -0.5, 0.5, -1.0, -1.0, 0.0, -1.0])
    assert int(env.step(td)["next", "shield", "action_index"]) == 3
    # two second choices tied at 0.5: the larger margin (2: 0.6 against 3: 0.3) wins
    td = env.reset()
    td["action"] = torch.tensor([1.0, -1.0, 0.5, 0.5, -1.0, -1.0, 0.0, -1.0])
    assert int(env.step(td)["next", "shield", "action_index"]) == 2


def _recomputed_per_step(env, td, primitives):
    """Step ``env`` with a +1/-1 preference for each primitive in turn; whether the mask was recomputed."""
    recomputed = []
    for a in primitives:
        pref = torch.full((8,), -1.0)
        pref[a] = 1.0
        td["action"] = pref
        td = env.step(td)
        recomputed.append(bool(td["next", "shield", "recomputed"]))
        td = step_mdp(td)
    return recomputed
