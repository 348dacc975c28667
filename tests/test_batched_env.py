"""make_env(num_envs=N): one process, batch size (N,), env i follows the single env seeded seed + i, partial resets."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

import pushavoid_trl

pytestmark = pytest.mark.usefixtures("one_torch_thread")

N, T, RESET_AT, RESET_ENV, SEED = 3, 10, 4, 1, 5
EXACT = [("camera", "depth"), ("camera", "segmentation"), ("arm", "joint_pos"), ("task", "phase"), "action_mask",
         ("shield", "index")]


def _batched_run(actions):
    env = pushavoid_trl.make_env("random", seed=SEED, num_envs=N)
    assert env.batch_size == (N,)
    td = env.reset()
    obs, steps = [td.clone()], []
    for t in range(T):
        if t == RESET_AT:  # reset one env only; the others go on
            td["_reset"] = torch.arange(N).eq(RESET_ENV)[:, None]
            td = env.reset(td)
            obs.append(td.clone())
        td["action"] = actions[:, t]
        td = env.step(td)
        steps.append(td.clone())
        td = step_mdp(td)
    env.close()
    return obs, steps


def _single_run(i, actions):
    env = pushavoid_trl.make_env("random", seed=SEED + i)
    td = env.reset()
    obs, steps = [td.clone()], []
    for t in range(T):
        if t == RESET_AT:
            if i == RESET_ENV:
                td = env.reset()
            obs.append(td.clone())
        td["action"] = actions[i, t]
        td = env.step(td)
        steps.append(td.clone())
        td = step_mdp(td)
    env.close()
    return obs, steps


def _same(a: TensorDict, b: TensorDict, where: str) -> None:
    for key in EXACT:
        if key in a.keys(True, True):
            assert torch.equal(a[key], b[key]), f"{where}: {key} differs"
    # the 425-d observation goes through batched reductions (render, map queries): float32 rounding only
    torch.testing.assert_close(a["observation"], b["observation"], rtol=0, atol=1e-5, msg=where)


def test_batched_envs_follow_the_single_envs_with_the_same_seeds_through_a_partial_reset():
    actions = torch.rand(N, T, 8, generator=torch.Generator().manual_seed(0)) * 2 - 1
    b_obs, b_steps = _batched_run(actions)
    for i in range(N):
        s_obs, s_steps = _single_run(i, actions)
        for k, (b, s) in enumerate(zip(b_obs, s_obs)):
            _same(b[i], s, f"env {i} reset frame {k}")
        for t, (b, s) in enumerate(zip(b_steps, s_steps)):
            _same(b[i]["next"], s["next"], f"env {i} step {t}")
            assert torch.equal(b[i]["next", "reward"], s["next", "reward"]), f"env {i} step {t}: reward"
            assert torch.equal(b[i]["next", "done"], s["next", "done"])
    # the envs are different scenes (seed + i), so the comparison is not trivially true
    assert not torch.equal(b_obs[0][0]["camera", "depth"], b_obs[0][1]["camera", "depth"])


def test_batched_env_passes_check_env_specs_and_rolls_out():
    env = pushavoid_trl.make_env("hybrid", seed=0, num_envs=2, action="index")
    check_env_specs(env, seed=0)
    r = env.rollout(3)
    assert r.batch_size == (2, 3) and r["next", "observation"].shape == (2, 3, 425)
    assert torch.isfinite(r["next", "observation"]).all()
    env.close()


@pytest.mark.parametrize("bad", [0, -2, 2.5, "3", True])
def test_a_wrong_num_envs_is_named(bad):
    with pytest.raises(ValueError, match="num_envs"):
        pushavoid_trl.make_env("random", seed=0, num_envs=bad)


def test_a_wrong_action_batch_is_named():
    env = pushavoid_trl.make_env("random", seed=0, num_envs=2, action="index", shield=False)
    td = env.reset()
    with pytest.raises(ValueError, match="action"):
        env.base_env._step(TensorDict(action=torch.zeros(3, dtype=torch.int64), batch_size=[]))
    env.close()


def test_recipe_collectors_batch_envs_per_worker_in_one_process():
    from tests.toy_env import compose
    from recipes.utils import make_env_fn
    from pushavoid_trl.envs.torchrl_env import BatchedOrchardEnv

    cfg = compose(["algo=td3", "collector.envs_per_worker=2", "env.max_steps=5"])
    env = make_env_fn(cfg, seed=7)()
    assert env.batch_size == (2,) and isinstance(env.base_env, BatchedOrchardEnv)
    td = env.reset()
    assert td["observation"].shape == (2, 425)
    env.close()
