"""FastSubstepEnvironment: the control step without composer's per-substep plumbing steps exactly as composer does."""
from __future__ import annotations

import pytest
import torch
from dm_control import composer

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.envs.orchard.environment import FastSubstepEnvironment

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# arm moves, a close and an open (the gripper primitives), more moves; max_steps=12 makes the env reset once
ACTIONS = [0, 0, 4, 2, 7, 1, 6, 3, 5, 0, 2, 2, 4, 1, 0, 3]


def _rollout(env) -> list:
    td = env.reset()
    out = []
    for a in ACTIONS:
        td["action"] = torch.tensor(a)
        stepped, td = env.step_and_maybe_reset(td)
        out.append(stepped.clone())
    return out


def test_fast_control_step_is_bit_identical_to_composers(monkeypatch):
    fast = _rollout(make_orchard_env("hybrid", seed=3, max_steps=12))
    monkeypatch.setattr(FastSubstepEnvironment, "step", composer.Environment.step)
    slow = _rollout(make_orchard_env("hybrid", seed=3, max_steps=12))
    for t, (a, b) in enumerate(zip(fast, slow)):
        differ = [k for k in b.keys(True, True) if not torch.equal(a[k], b[k])]
        assert not differ, f"step {t}: {differ} differ from composer's step"
    assert any(bool(td["next", "done"]) for td in fast), "the rollout must cross a reset"


def test_an_extra_substep_hook_gets_composers_own_loop():
    env = make_orchard_env("single_flexible", seed=0)
    calls = []
    env._env.add_extra_hook("after_substep", lambda physics, random_state: calls.append(1))
    assert not env._env._substeps_are_plain()
    td = env.reset()
    td["action"] = torch.tensor(0)
    env.step(td)
    assert len(calls) == env._env._n_sub_steps


def test_the_orchards_observables_are_read_directly_and_a_buffered_one_gets_composers_updater(monkeypatch):
    env = make_orchard_env("single_flexible", seed=0)
    env.reset()
    assert env._env._observables_are_plain(), "every orchard observable is plain: the direct read must be taken"
    updates = []
    monkeypatch.setattr(type(env._env._observation_updater), "update",
                        lambda self, _orig=type(env._env._observation_updater).update: updates.append(1) or _orig(self))
    td = env.reset()
    td["action"] = torch.tensor(0)
    env.step(td)
    assert not updates, "the direct read must not run composer's updater"

    buffered = make_orchard_env("single_flexible", seed=0)._env  # the composer env: its spec may change
    buffered.task.observables["arm/joint_pos"].buffer_size = 2  # composer's updater keeps two entries
    buffered.reset()
    assert not buffered._observables_are_plain()
    obs = buffered.step(0).observation
    assert obs["arm/joint_pos"].shape == (2, 4) and updates, "a buffered observable is composer's to update"
