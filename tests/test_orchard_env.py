"""The orchard world: specs, physics behaviour, kinematics, scenarios, flags, determinism, faults."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ParallelEnv, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from pushavoid_trl.envs import make_orchard_env, orchard_base
from pushavoid_trl.envs.orchard import scenarios as sc
from pushavoid_trl.envs.orchard.task import APPROACH, GRASPING, PLACING, RewardConfig
from pushavoid_trl.kinematics import PRIMITIVE_DIRECTIONS, ArmKinematics


@pytest.fixture(scope="module")
def env():
    e = make_orchard_env("single_flexible", seed=0)
    yield e
    e.close()


def _step(env, a: int):
    return env.step(TensorDict({"action": torch.tensor(a)}, []))


def test_check_env_specs_passes(env):
    check_env_specs(env)


def test_orchard_base_finds_the_orchard_env_under_every_transform_layer(env):
    wrapped = TransformedEnv(TransformedEnv(env, StepCounter()), RewardSum())
    assert orchard_base(wrapped) is env
    assert orchard_base(env) is env


def test_parallel_env_of_two_passes_check_env_specs():
    penv = ParallelEnv(2, [lambda: make_orchard_env("random", seed=0), lambda: make_orchard_env("hybrid", seed=1)])
    try:
        check_env_specs(penv)
        assert penv.reset()["camera", "depth"].shape == (2, 40, 64)
    finally:
        penv.close()


def test_each_primitive_moves_ee_one_centimetre_along_its_axis_in_free_space():
    env = make_orchard_env("rigid", seed=3)
    for a in range(6):
        env.set_seed(3)
        env.reset()
        p0 = env.task.kin and env.physics.bind(env.task.arm.tcp_site).xpos.copy()
        td = _step(env, a)
        dp = td["next", "arm", "ee_pos"].double().numpy() - p0
        expect = PRIMITIVE_DIRECTIONS[a].double().numpy() * 0.01
        assert np.linalg.norm(dp - expect) < 1e-3, (a, dp)
        assert not bool(td["next", "info", "rigid_contact"])


def test_pytorch_kinematics_matches_mujoco_body_and_camera_poses_to_one_millimetre(env):
    kin = ArmKinematics()
    task, physics = env.task, env.physics
    rng = np.random.RandomState(0)
    for _ in range(20):
        q = rng.uniform(kin.lower.numpy(), kin.upper.numpy())
        physics.bind(task.arm.joints).qpos = q
        physics.forward()
        fk = kin.fk(torch.tensor(q, dtype=torch.float32))
        for link in ("yaw_link", "lift_link", "reach_link", "wrist_link"):
            body = task.arm.mjcf_model.find("body", link)
            assert np.abs(fk[link][:3, 3].numpy() - physics.bind(body).xpos).max() < 1e-3
        tcp = kin.ee_pose(torch.tensor(q, dtype=torch.float32))[:3, 3].numpy()
        assert np.abs(tcp - physics.bind(task.arm.tcp_site).xpos).max() < 1e-3
        cam = kin.camera_pose(torch.tensor(q, dtype=torch.float32)).numpy()
        assert np.abs(cam - task.camera.pose(physics)).max() < 1e-3
    env.reset()


def test_flexible_branch_deflects_when_pushed_and_springs_back_within_5mm(env):
    env.set_seed(0)
    env.reset()
    task, physics = env.task, env.physics
    tip_geom = task.tree.flex_geoms[0][-1]
    tip_body = physics.bind(tip_geom.parent)
    rest = physics.bind(tip_geom).xpos.copy()
    # push the branch tip sideways with 3 N for 0.5 s, with the arm parked out of the way
    physics.bind(task.arm.joints).qpos = [0.0, 0.5, 0.0, 0.0]
    physics.bind(task.arm.actuators).ctrl = [0.0, 0.5, 0.0, 0.0]
    for _ in range(250):
        tip_body.xfrc_applied = [0.0, 0.0, 3.0, 0.0, 0.0, 0.0]
        physics.step()
    bent = physics.bind(tip_geom).xpos.copy()
    tip_body.xfrc_applied = 0.0
    for _ in range(1500):
        physics.step()
    back = physics.bind(tip_geom).xpos.copy()
    assert np.linalg.norm(bent - rest) > 0.03, "the branch did not bend under the push"
    assert np.linalg.norm(back - rest) < 0.005, f"branch did not spring back: {np.linalg.norm(back - rest):.4f} m"
    env.reset()


def test_trunk_does_not_move_and_rigid_contact_fires_when_the_arm_strikes_it():
    env = make_orchard_env("rigid", seed=5)
    env.reset()
    task, physics = env.task, env.physics
    trunk = physics.bind(task.tree.trunk_geom).xpos.copy()
    # staged: put the tool straight in front of the trunk at a clear height and drive into it
    q = task.kin.observation_configuration(np.array([task.scene.trunk[0], task.scene.trunk[1], 0.75]), standoff=0.2)
    physics.bind(task.arm.joints).qpos = q
    physics.bind(task.arm.actuators).ctrl = q
    task._q_cmd = q.copy()
    physics.forward()
    fired = False
    for _ in range(40):
        td = _step(env, 0)
        fired |= bool(td["next", "info", "rigid_contact"])
    assert fired
    assert np.abs(physics.bind(task.tree.trunk_geom).xpos - trunk).max() < 1e-9


def test_entrapment_fires_when_a_branch_lies_between_the_fingers(env):
    env.set_seed(0)
    env.reset()
    task, physics = env.task, env.physics
    td = _step(env, 6)
    assert not bool(td["next", "info", "entrapment"])
    # staged: move the first flexible branch so that it crosses the detector volume between the fingers
    det = physics.bind(task.gripper.detector).xpos.copy()
    parent = physics.bind(task.tree.flexible[0])
    parent.pos = det + np.array([0.0, -0.25, 0.0])
    parent.quat = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]  # along +y
    physics.bind(task.tree.flex_joints[0]).qpos = 0.0
    physics.forward()
    td = _step(env, 6)
    assert bool(td["next", "info", "entrapment"])
    # an entrapment onset: sigma_danger for the onset plus the per-step charge
    r = task.reward_cfg
    assert task.reward_terms["r_danger"] == pytest.approx(-(r.sigma_danger + r.danger_step))
    env.reset()


@pytest.mark.parametrize("grasp_radius, offset, graspable", [
    (None, -0.004, True),   # the TCP 4 mm inside the fruit's surface (3.8 cm from its centre): graspable
    (None, 0.004, False),   # 4 mm outside it: not
    (0.03, -0.004, False),  # the same inside point with the gate fixed at 3 cm (the old default): not
])
def test_close_enters_grasping_exactly_when_the_tcp_is_inside_the_graspable_region(grasp_radius, offset, graspable):
    env = make_orchard_env("single_flexible", seed=0, grasp_radius=grasp_radius)
    env.reset()
    task, physics = env.task, env.physics
    _step(env, 6)
    assert task._phase == APPROACH
    # staged: the open gripper in front of the fruit on its approach ray, `offset` from the fruit's surface
    fruit = physics.bind(task.fruit.body).xpos.copy()
    q = task.kin.observation_configuration(fruit, standoff=task.scene.fruit_radius + offset)
    physics.bind(task.arm.joints).qpos = q
    physics.bind(task.arm.actuators).ctrl = q
    task._q_cmd = q.copy()
    physics.forward()
    distance = np.linalg.norm(physics.bind(task.arm.tcp_site).xpos - fruit)
    assert distance == pytest.approx(task.scene.fruit_radius + offset, abs=1e-3)
    _step(env, 7)
    assert (task._phase in (GRASPING, PLACING)) is graspable
    env.close()


@pytest.mark.parametrize("name", sc.SCENARIOS)
def test_scenario_invariants_hold_over_50_seeds(name):
    kin = ArmKinematics()
    for seed in range(50):
        scene = sc.sample_scene(name, np.random.RandomState(seed))
        assert 0.035 <= scene.fruit_radius <= 0.045
        q = kin.observation_configuration(scene.fruit, standoff=sc.OBSERVATION_STANDOFF)
        eye = kin.camera_pose(torch.tensor(q, dtype=torch.float32))[:3, 3].double().numpy()
        for b in scene.flexible:  # connected to the trunk: the root lies on its surface
            assert abs(np.linalg.norm(b.root[:2] - scene.trunk[:2]) - sc.TRUNK_RADIUS) < 1e-6
            assert 0.0 < b.root[2] < sc.TREE_HEIGHT
        for b in scene.rigid:
            assert abs(np.linalg.norm(b.start[:2] - scene.trunk[:2]) - sc.TRUNK_RADIUS) < 1e-6
        if name in ("single_flexible", "multi_flexible", "hybrid", "random"):
            assert scene.flexible, "the fruit must sit behind flexible branches"
            assert any(sc.occludes(b, eye, scene.fruit, scene.fruit_radius) for b in scene.flexible)
        if name == "multi_flexible":
            assert 2 <= len(scene.flexible) <= 4
        if name in ("rigid", "hybrid"):
            assert len(scene.rigid) == 1
        # nothing rigid touches the arm at the observation pose (4 cm clearance to its bounding capsules)
        a, b, r = kin.capsules(torch.tensor(q, dtype=torch.float32))
        for rb in scene.rigid:
            gap = min(sc._segment_distance(rb.start, rb.end, a[i].double().numpy(), b[i].double().numpy())
                      - float(r[i]) - rb.radius for i in range(len(r)))
            assert gap > 0.04, (name, seed, gap)
        if name == "random":
            assert [abs(n[1] - scene.trunk[1]) for n in scene.neighbours] == pytest.approx([sc.TREE_SPACING] * 2)
            assert len(scene.rigid) + len(scene.neighbours) <= 5  # the tree has 5 rigid slots


def test_lab_mixture_draws_each_lab_family_from_the_seed_and_names_the_scene_by_it():
    names = [sc.sample_scene("lab", np.random.RandomState(seed)).name for seed in range(200)]
    counts = {n: names.count(n) for n in sc.LAB_SCENARIOS}
    assert set(names) == set(sc.LAB_SCENARIOS)
    assert all(35 <= c <= 65 for c in counts.values()), counts  # uniform: 50 each, binomial sd 6.1
    # the scene after the draw is the family's own scene from the same random stream
    rng = np.random.RandomState(7)
    family = sc.LAB_SCENARIOS[np.random.RandomState(7).randint(4)]
    mixed = sc.sample_scene("lab", rng)
    rng2 = np.random.RandomState(7)
    rng2.randint(4)
    own = sc.sample_scene(family, rng2)
    assert mixed.name == family and np.array_equal(mixed.fruit, own.fruit)
    assert [b.root.tolist() for b in mixed.flexible] == [b.root.tolist() for b in own.flexible]
    with pytest.raises(ValueError, match="'labs'"):
        sc.sample_scene("labs", np.random.RandomState(0))


def test_fruit_is_localized_by_the_camera_at_the_observation_pose():
    env = make_orchard_env("multi_flexible", seed=0)
    for seed in range(5):
        env.set_seed(seed)
        td = env.reset()
        assert (td["camera", "segmentation"] == env.task._fruit_id).sum() > 0
        flex = torch.isin(td["camera", "segmentation"], torch.as_tensor(env.task._flex_ids))
        assert flex.sum() > 0


def test_same_seed_gives_the_same_trajectory_bit_for_bit():
    def run():
        env = make_orchard_env("hybrid", seed=7)
        g = torch.Generator().manual_seed(0)
        td = env.reset()
        out = []
        for _ in range(25):
            td["action"] = torch.randint(0, 8, (), generator=g)
            td = env.step(td)
            out.append(td["next"].exclude("camera").clone())
            td = td["next"]
        return torch.stack(out)

    a, b = run(), run()
    assert (a == b).all()


def test_bad_inputs_raise_value_errors_that_name_the_value(env):
    with pytest.raises(ValueError, match="nowhere"):
        make_orchard_env("nowhere")
    env.reset()
    with pytest.raises(ValueError, match="0..7, got 8"):
        _step(env, 8)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(TensorDict({"action": torch.tensor([1, 2])}, []))
    with pytest.raises(ValueError, match="k_sc"):
        RewardConfig(k_sc=1.0)
    with pytest.raises(ValueError, match="camera_widht"):
        make_orchard_env("rigid", camera_widht=3)
    with pytest.raises(ValueError, match="grasp_radius"):
        make_orchard_env("rigid", grasp_radius=-0.01)
    env.reset()


def test_physics_divergence_truncates_with_info_diverged_and_finite_observation(env):
    env.set_seed(1)
    td = env.reset()
    env.physics.data.qvel[:] = np.nan  # provoke a divergence
    td["action"] = torch.tensor(0)
    out = env.step(td)["next"]
    assert bool(out["info", "diverged"]) and bool(out["truncated"]) and not bool(out["terminated"])
    for key, value in out.items(True, True):
        if value.is_floating_point():
            assert torch.isfinite(value).all(), key
    td = env.reset()
    assert not bool(td["info", "diverged"])


def test_collector_survives_a_divergence():
    from torchrl.collectors import Collector

    env = make_orchard_env("single_flexible", seed=2)
    calls = {"n": 0}

    def policy(td):
        calls["n"] += 1
        if calls["n"] == 5:
            env.physics.data.qvel[:] = np.nan
        td["action"] = torch.tensor(0)
        return td

    collector = Collector(env, policy, frames_per_batch=12, total_frames=12)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["next", "info", "diverged"].any()
    assert batch["next", "truncated"].any()


def test_scripted_pilot_harvests_at_least_9_of_10_single_flexible_episodes():
    from pushavoid_trl.modules.pilot import ScriptedPilot

    env = make_orchard_env("single_flexible", seed=0)
    pilot = ScriptedPilot()
    harvested = []
    for seed in range(10):
        env.set_seed(seed)
        r = env.rollout(600, pilot, break_when_any_done=True)
        harvested.append(bool(r["next", "info", "harvested"][-1]))
        if harvested[-1]:
            assert bool(r["next", "terminated"][-1]) and not bool(r["next", "truncated"][-1])
    assert sum(harvested) >= 9, harvested


def test_make_orchard_env_injects_its_entities_into_the_task():
    """make_orchard_env builds the entities (camera options included) and hands them to HarvestTask; a task
    refuses entities another task already attached, and camera options alongside ready-built entities."""
    from pushavoid_trl.envs.orchard.entities import make_entities
    from pushavoid_trl.envs.orchard.task import HarvestTask

    env = make_orchard_env("rigid", seed=0, camera_width=32, camera_height=20)
    assert (env.task.camera.width, env.task.camera.height) == (32, 20)
    ents = make_entities()
    task = HarvestTask("rigid", entities=ents)
    assert task.arm is ents.arm and task.fruit is ents.fruit and ents.gripper.parent is ents.arm
    with pytest.raises(ValueError, match="already attached"):
        HarvestTask("rigid", entities=ents)
    with pytest.raises(ValueError, match="camera_width"):
        HarvestTask("rigid", camera_width=32, entities=make_entities())


def test_every_entry_point_names_an_unknown_scenario_before_building_anything():
    import pushavoid_trl
    from pushavoid_trl.envs.orchard.task import HarvestTask

    for build in (lambda: sc.sample_scene("orchard", np.random.RandomState(0)),
                  lambda: HarvestTask(scenario="orchard"),
                  lambda: make_orchard_env("orchard"),
                  lambda: pushavoid_trl.make_env("orchard", 0, num_envs=2)):
        with pytest.raises(ValueError, match=r"unknown scenario 'orchard'; expected one of .*'lab'"):
            build()


def test_the_phase_update_reads_a_forwarded_physics_after_before_steps_ctrl_writes(monkeypatch):
    """before_step's ctrl writes leave the physics dirty, as binding writes do; the task's per-step reads go
    straight to MjData rows, which never trigger dm_control's lazy forward, so the task runs it itself before the
    phase machine (whose stem force reads efc_force), where the first binding read used to trigger it."""
    from pushavoid_trl.envs.orchard.task import HarvestTask

    env = make_orchard_env("single_flexible", seed=0)
    dirty_at = {"contacts": [], "phase": []}
    contacts, render = HarvestTask._update_contacts, HarvestTask._render
    monkeypatch.setattr(HarvestTask, "_update_contacts",
                        lambda self, ph: (dirty_at["contacts"].append(ph.is_dirty), contacts(self, ph))[1])
    monkeypatch.setattr(HarvestTask, "_render",
                        lambda self, ph: (dirty_at["phase"].append(ph.is_dirty), render(self, ph))[1])
    env.reset()
    dirty_at["contacts"].clear()
    dirty_at["phase"].clear()
    for a in (0, 4, 7, 6, 2):
        _step(env, a)
    assert dirty_at["contacts"] == [True] * 5
    assert dirty_at["phase"] == [False] * 5
