"""The oracle cage sensor (``make_env(cage_sensor=True)``, ``algo.cage_sensor``): the task's entrapment detector as
an actor input, the actors that read it, and the demos they need."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

import pushavoid_trl
from pushavoid_trl.algorithms import ConfigError, td3
from pushavoid_trl.algorithms.ae_td3 import with_cage_sensor_input
from pushavoid_trl.kinematics import OPEN
from pushavoid_trl.transforms.cage_sensor import CAGE_SENSOR_KEY
from tests.test_severe_entrapment import _palm_frame, _place_branch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _actor_cfg(sensor: bool):
    return OmegaConf.create({"model": {"num_cells": [32, 32], "activation": "relu"},
                             "algo": {"previous_primitive": True, "cage_sensor": sensor}})


def test_the_sensor_is_the_entrapment_detector_as_a_float_at_reset_and_every_step():
    env = pushavoid_trl.make_env("single_flexible", seed=0, cage_sensor=True)
    check_env_specs(env)
    td = env.reset()
    assert td[CAGE_SENSOR_KEY].dtype == torch.float32 and td[CAGE_SENSOR_KEY].shape == (1,)
    assert float(td[CAGE_SENSOR_KEY]) == float(td["info", "entrapment"]) == 0.0
    p, R = _palm_frame(env.base_env)
    _place_branch(env.base_env, p + R @ np.array([0.08, 0.0, 0.0]), R[:, 1])  # across the cage, between the fingers
    readings = []
    for _ in range(3):
        td["action"] = torch.nn.functional.one_hot(torch.tensor(OPEN), 8).float() * 2 - 1
        nxt = env.step(td)["next"]
        assert float(nxt[CAGE_SENSOR_KEY]) == float(nxt["info", "entrapment"])
        readings.append(float(nxt[CAGE_SENSOR_KEY]))
        td = nxt
    assert readings[0] == 1.0, readings  # the staged branch is in the cage, and the sensor says so
    env.close()
    with pytest.raises(ValueError, match="cage_sensor"):
        pushavoid_trl.make_env("single_flexible", seed=0, cage_sensor="yes")


def test_an_actor_file_without_the_sensor_widened_for_it_acts_as_before_until_trained():
    spec = Bounded(-1.0, 1.0, (8,))
    torch.manual_seed(0)
    blind = td3.make_actor(_actor_cfg(False), 425, spec)
    seeing = td3.make_actor(_actor_cfg(True), 425, spec)
    assert CAGE_SENSOR_KEY in seeing.in_keys and CAGE_SENSOR_KEY not in blind.in_keys
    seeing.load_state_dict(with_cage_sensor_input(dict(blind.state_dict()), seeing))
    obs = TensorDict({"observation": torch.randn(16, 425), "previous_primitive": torch.eye(8)[torch.arange(16) % 8],
                      CAGE_SENSOR_KEY: (torch.arange(16) % 2).float().unsqueeze(-1)}, [16])
    assert torch.equal(seeing(obs.clone())["action"], blind(obs.clone())["action"])
    with pytest.raises(RuntimeError, match="size mismatch"):  # a state that is not one input short is left alone
        td3.make_actor(_actor_cfg(False), 425, spec).load_state_dict(
            with_cage_sensor_input(dict(seeing.state_dict()), blind))


def test_an_actor_that_reads_the_sensor_names_what_its_demos_and_env_lack(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_expert_buffer
    from pushavoid_trl.checkpoint import save_actor
    from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_actor
    from tests.test_agents_demo_mix import _demo_folder
    from tests.toy_env import ToyHarvestEnv, compose, toy_overrides

    demos = _demo_folder(tmp_path / "demos")
    with pytest.raises(ConfigError, match="algo.cage_sensor=true.*'cage_sensor'.*cage_sensor=true"):
        load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos) + ["algo.cage_sensor=true"]))
    actor = td3.make_actor(_actor_cfg(True), 425, Bounded(-1.0, 1.0, (8,)))
    path = save_actor(tmp_path / "actor.pt", actor.state_dict(), algo="bc",
                      config={"algo": {"name": "bc", "previous_primitive": True, "cage_sensor": True},
                              "model": {"num_cells": [32, 32], "activation": "relu"}})
    assert checkpoint_env_options(path) == {"cage_sensor": True}
    with pytest.raises(ValueError, match=r"'cage_sensor'.*make_env\(\.\.\., cage_sensor=True\)"):
        load_actor(path, ToyHarvestEnv())


def test_the_geometry_sensor_reports_a_branch_across_the_cage_as_the_nearest_slot_inside_it():
    from pushavoid_trl.conventions.gripper import CAGE_GEOMETRY_RANGE, CAGE_GEOMETRY_SLOTS

    env = pushavoid_trl.make_env("single_flexible", seed=0, cage_sensor="geometry")
    check_env_specs(env)
    td = env.reset()
    assert td[CAGE_SENSOR_KEY].shape == (5 * CAGE_GEOMETRY_SLOTS,)
    p, R = _palm_frame(env.base_env)
    _place_branch(env.base_env, p + R @ np.array([0.08, 0.0, 0.0]), R[:, 1])  # across the cage, between the fingers
    td["action"] = torch.nn.functional.one_hot(torch.tensor(OPEN), 8).float() * 2 - 1
    nxt = env.step(td)["next"]
    slots = nxt[CAGE_SENSOR_KEY].view(CAGE_GEOMETRY_SLOTS, 5)
    assert bool(nxt["info", "entrapment"]) and slots[0, 3] < 0  # inside the cage: a negative distance
    assert slots[0, 4] == 0.0  # a flexible branch
    assert torch.all(slots[1:, 3] >= slots[:-1, 3])  # nearest first
    assert torch.all(slots[:, :3].abs() <= 1.0 + 1e-6)  # offsets within the range (in units of it)
    # the point reported is the branch's: within a finger's reach of the cage's centre, in the cage's frame
    assert float(slots[0, :3].norm()) * CAGE_GEOMETRY_RANGE < 0.06
    env.close()


def test_the_geometry_sensor_leaves_the_trajectory_unchanged():
    def observations(sensor):
        env = pushavoid_trl.make_env("multi_flexible", seed=3, cage_sensor=sensor)
        td, out = env.reset(), []
        for t in range(12):
            td["action"] = torch.nn.functional.one_hot(torch.tensor(t % 3), 8).float() * 2 - 1
            td = env.step(td)
            out.append(td["next", "observation"].clone())
            td = env.step_mdp(td)
        env.close()
        return torch.stack(out)

    assert torch.equal(observations(False), observations("geometry"))


def test_an_actor_that_reads_the_geometry_names_demos_of_the_other_sensor(tmp_path):
    from pushavoid_trl.algorithms.ae_td3 import load_expert_buffer
    from tests.test_agents_demo_mix import _demo_folder
    from tests.toy_env import compose, toy_overrides

    actor = td3.make_actor(_actor_cfg("geometry"), 425, Bounded(-1.0, 1.0, (8,)))
    assert actor.module[0].module[0].in_features == 425 + 8 + td3.cage_sensor_width(_actor_cfg("geometry"))
    demos = _demo_folder(tmp_path / "demos", extra={CAGE_SENSOR_KEY: torch.zeros(40, 1)})
    with pytest.raises(ConfigError, match=r"algo.cage_sensor=geometry.*'cage_sensor' 1 wide, not 30"):
        load_expert_buffer(compose(toy_overrides("bc", tmp_path / "run", demos) + ["algo.cage_sensor=geometry"]))
    with pytest.raises(ConfigError, match="algo.cage_sensor must be false, true .* or 'geometry'"):
        td3.make_actor(_actor_cfg("sonar"), 425, Bounded(-1.0, 1.0, (8,)))
    from pushavoid_trl.checkpoint import save_actor
    from pushavoid_trl.evaluation.methods import checkpoint_env_options

    path = save_actor(tmp_path / "actor.pt", actor.state_dict(), algo="bc",
                      config={"algo": {"name": "bc", "previous_primitive": True, "cage_sensor": "geometry"},
                              "model": {"num_cells": [32, 32], "activation": "relu"}})
    assert checkpoint_env_options(path) == {"cage_sensor": "geometry"}  # what the evaluator builds the env with
