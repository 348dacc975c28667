"""The ActionShield on the orchard arm: IK look-ahead, FK capsules, ground-truth Gaussian map, perception off."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv, check_env_specs

from pushavoid_trl.envs import make_orchard_env
from pushavoid_trl.kinematics import PRIMITIVE_DIRECTIONS, STEP, ArmKinematics
from pushavoid_trl.testing.orchard_gt_map import GroundTruthGaussianMap
from pushavoid_trl.testing.policies import FruitSeekingRandomPreferences
from pushavoid_trl.transforms.orchard_shield import ArmCapsuleModel, ArmPrimitivePredictor, make_orchard_shield


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_predictor_and_capsules_match_the_env_kinematics():
    kin = ArmKinematics()
    pred, caps = ArmPrimitivePredictor(kin, horizon=3), ArmCapsuleModel(kin)
    q = torch.tensor([[0.1, 1.2, 0.2, 0.0], [-0.2, 1.0, 0.1, 0.3]])
    td = TensorDict({"arm": {"joint_pos": q}, "gripper": {"state": torch.tensor([[0.3], [0.0]])}}, [2])
    cfg = pred(td)
    assert cfg.shape == (2, 8, 3, 5)
    step1 = kin.ik_step(q.unsqueeze(1).expand(2, 8, 4), (PRIMITIVE_DIRECTIONS * STEP).expand(2, 8, 3))
    assert torch.allclose(cfg[..., 0, :4], step1, atol=1e-6)
    assert (cfg[:, 6, :, 4] == 0).all() and (cfg[:, 7, :, 4] == 1).all() and (cfg[0, :6, :, 4] == 0.3).all()
    a, b, r = caps(cfg)
    assert a.shape == (2, 8, 3, 5, 3) and r.shape == (5,)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["rigid", "hybrid"])
def test_orchard_random_policy_zero_rigid_contact_with_shield_some_without(scenario):
    shield = make_orchard_shield()
    env = TransformedEnv(make_orchard_env(scenario, seed=0, render_camera=False),
                         Compose(GroundTruthGaussianMap(), shield))
    if scenario == "rigid":
        check_env_specs(env, seed=0)
    hits = {}
    for enabled in (False, True):  # the same env and seeds, shield off then on
        shield.enabled = enabled
        env.set_seed(0)
        r = env.rollout(300, FruitSeekingRandomPreferences(1), break_when_any_done=False)
        hits[enabled] = int(r["next", "info", "rigid_contact"].sum())
        if enabled:
            assert r["next", "shield", "overridden"].any()
            assert int(r["next", "shield", "n_local"].max()) <= shield.max_obstacles  # nothing truncated
    assert hits[False] > 0, "the unshielded run never touched a rigid branch: the test could not fail"
    assert hits[True] == 0


@pytest.mark.slow
def test_gaussian_mask_never_allows_what_the_physics_lookahead_finds_in_rigid_contact():
    """200 seeded states (100 rigid, 100 hybrid), perception off: the Gaussian mask vs MuJoCo's own collision
    detection on the predicted configurations. Zero unsafe disagreements; the agreement rate is reported.
    The states come from an unshielded fruit-seeking walk, so many lie within a look-ahead of rigid contact."""
    from torchrl.envs.utils import step_mdp

    from pushavoid_trl.transforms.orchard_shield import PhysicsLookahead

    unsafe, agree, total, blocked = 0, 0, 0, 0
    for scenario in ("rigid", "hybrid"):
        shield = make_orchard_shield()
        env = TransformedEnv(make_orchard_env(scenario, seed=2, render_camera=False),
                             Compose(GroundTruthGaussianMap(), shield))
        physics = PhysicsLookahead(env, shield.predictor)
        shield.enabled = False  # walk unshielded; the masks are computed explicitly below
        env.set_seed(2)
        td = env.reset()
        policy = FruitSeekingRandomPreferences(3, bias=0.7)
        for _ in range(100):
            gauss, _, _ = shield.compute_mask(td)
            truth, _, _ = physics(td)
            unsafe += int((gauss & ~truth).sum())
            agree += int((gauss == truth).sum())
            total += gauss.numel()
            blocked += int((~truth).sum())
            td = step_mdp(env.step(policy(td)))
    print(f"agreement {agree / total:.1%} over {total} primitive checks, physics-blocked {blocked}, unsafe {unsafe}")
    assert blocked > 100, "few states had a rigid contact within the look-ahead: the comparison could not fail"
    assert blocked > 0, "no state had a rigid contact within the look-ahead: the comparison could not fail"
    assert unsafe == 0


def test_physics_lookahead_mode_runs_as_the_shield():
    env = make_orchard_env("rigid", seed=4, render_camera=False)
    shield = make_orchard_shield(physics_lookahead=env)
    tenv = TransformedEnv(env, Compose(GroundTruthGaussianMap(), shield))
    tenv.set_seed(4)
    r = tenv.rollout(60, FruitSeekingRandomPreferences(5, bias=0.7), break_when_any_done=False)
    assert int(r["next", "info", "rigid_contact"].sum()) == 0
    assert r["next", "shield", "recomputed"].any() and r["action_mask"].dtype == torch.bool
