"""The BC term and AE-TD3: what reaches which parameters, the decay, and the composition."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SoftUpdate, TD3Loss

from pushavoid_trl.modules.models import make_qvalue, make_td3_actor
from pushavoid_trl.objectives import AETD3Loss, DecayingBCLoss

OBS, ACT, B = 425, 8, 16
SPEC = Bounded(-1.0, 1.0, (ACT,))


def _nets(seed: int = 0, cells=(64, 64)):
    torch.manual_seed(seed)
    return make_td3_actor(OBS, SPEC, cells), make_qvalue(OBS, ACT, cells)


def _online(seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(B, OBS, generator=g),
            "action": torch.rand(B, ACT, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(B, OBS, generator=g),
            ("next", "reward"): torch.randn(B, 1, generator=g),
            ("next", "done"): torch.zeros(B, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(B, 1, dtype=torch.bool),
        },
        [B],
    )


def _expert(seed: int = 2, n: int = B) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(ACT, (n,), generator=g)
    action = torch.full((n, ACT), -1.0).scatter_(-1, idx[:, None], 1.0)
    return TensorDict({"observation": torch.randn(n, OBS, generator=g), "action": action}, [n])


def test_bc_gradient_reaches_only_the_actor():
    actor, qvalue = _nets()
    loss = AETD3Loss(actor, qvalue, action_spec=SPEC, lambda_0=1.0, decay=0.0)
    loss.bc(_expert())["loss_bc"].backward()
    actor_grads = [p.grad for p in loss.actor_network_params.values(True, True) if isinstance(p, torch.nn.Parameter)]
    assert all(g is not None for g in actor_grads)
    assert sum(g.abs().sum() for g in actor_grads) > 0
    for p in loss.qvalue_network_params.values(True, True):
        assert p.grad is None or torch.count_nonzero(p.grad) == 0
    for p in loss.target_actor_network_params.values(True, True):
        assert p.grad is None


def test_bc_module_shares_the_td3_actor_parameters():
    actor, qvalue = _nets()
    loss = AETD3Loss(actor, qvalue, action_spec=SPEC)
    def ids(params):
        return {id(p) for p in params if isinstance(p, torch.nn.Parameter)}

    td3_params = ids(loss.actor_network_params.values(True, True))
    bc_params = ids(loss.bc.actor_network_params.values(True, True))
    assert td3_params == bc_params == ids(actor.parameters())
    # one optimiser over loss.parameters() holds each actor weight once, and SoftUpdate still works
    n_unique = len({id(p) for p in loss.parameters()})
    assert n_unique == len(list(loss.parameters()))
    updater = SoftUpdate(loss, tau=0.5)
    before = loss.target_actor_network_params.clone()
    with torch.no_grad():
        for p in loss.actor_network_params.values(True, True):
            p.add_(1.0)
    updater.step()
    moved = [(a - b).abs().sum().item() for a, b in zip(
        loss.target_actor_network_params.values(True, True), before.values(True, True))]
    assert max(moved) > 0


def test_lambda_decays_as_configured_and_checkpoints():
    actor, _ = _nets()
    bc = DecayingBCLoss(actor, lambda_0=2.5, decay=0.01)
    assert bc.lambda_t.item() == pytest.approx(2.5)
    out0 = bc(_expert())
    assert out0["lambda_bc"].item() == pytest.approx(2.5)
    bc(_expert())  # evaluating does not advance t
    assert bc.step_count.item() == 0
    for _ in range(30):
        bc.step()
    bc.step(20)
    assert bc.step_count.item() == 50
    assert bc.lambda_t.item() == pytest.approx(2.5 * math.exp(-0.01 * 50), rel=1e-6)
    out = bc(_expert())
    assert out["lambda_bc"].item() == pytest.approx(2.5 * math.exp(-0.5), rel=1e-6)
    assert out["loss_bc"].item() == pytest.approx(out["lambda_bc"].item() * out["bc_error"].item(), rel=1e-5)
    # t is a buffer: a fresh module loading the state dict carries on from t = 50
    fresh = DecayingBCLoss(_nets(seed=3)[0], lambda_0=2.5, decay=0.01)
    fresh.load_state_dict(bc.state_dict())
    assert fresh.step_count.item() == 50
    assert fresh.lambda_t.item() == pytest.approx(bc.lambda_t.item())


def test_bc_error_is_squared_l2_summed_over_actions():
    actor, _ = _nets()
    bc = DecayingBCLoss(actor, lambda_0=1.0)
    expert = _expert()
    with torch.no_grad():
        pred = actor(expert.select("observation").clone())["action"]
    manual = (pred - expert["action"]).pow(2).sum(-1).mean()
    assert bc.bc_error(expert).item() == pytest.approx(manual.item(), rel=1e-5)


def test_cross_entropy_bc_is_the_masked_choice_of_the_expert_at_temperature():
    """The target is the expert's best *feasible* primitive (here its +1 is masked in half the rows, so the
    target is the runner-up), and only the feasible primitives' logits enter the softmax."""
    actor, _ = _nets()
    bc = DecayingBCLoss(actor, criterion="cross_entropy", temperature=0.2)
    g = torch.Generator().manual_seed(5)
    expert = _expert()
    graded = torch.rand(B, ACT, generator=g) * 1.6 - 0.8  # a graded ranking below the chosen +1
    expert["action"] = torch.where(expert["action"] > 0, expert["action"], graded)
    mask = torch.rand(B, ACT, generator=g) > 0.3
    first = expert["action"].argmax(-1)
    mask[: B // 2] = mask[: B // 2].scatter(-1, first[: B // 2, None], False)
    mask[: B // 2].scatter_(-1, torch.where(first[: B // 2] == 0, 1, 0)[:, None], True)  # something feasible
    expert["action_mask"] = mask
    with torch.no_grad():
        pred = actor(expert.select("observation").clone())["action"]
    target = expert["action"].masked_fill(~mask, -float("inf")).argmax(-1)
    assert (target[: B // 2] != first[: B // 2]).all()
    logp = (pred / 0.2).masked_fill(~mask, -float("inf")).log_softmax(-1)
    manual = -logp.gather(-1, target[:, None]).mean()
    assert bc.bc_error(expert).item() == pytest.approx(manual.item(), rel=1e-5)
    # without the mask it cannot rank the feasible primitives: the error names the key
    with pytest.raises(KeyError, match="action_mask"):
        bc.bc_error(expert.exclude("action_mask"))


def test_cross_entropy_bc_training_makes_the_actor_pick_the_experts_primitive():
    actor, _ = _nets()
    bc = DecayingBCLoss(actor, criterion="cross_entropy")
    expert = _expert(n=64)
    expert["action_mask"] = torch.ones(64, ACT, dtype=torch.bool)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    for _ in range(200):
        opt.zero_grad()
        bc.bc_error(expert).backward()
        opt.step()
    with torch.no_grad():
        picked = actor(expert.select("observation").clone())["action"].argmax(-1)
    assert torch.equal(picked, expert["action"].argmax(-1))


def test_gripper_weight_scales_only_the_steps_where_the_expert_opens_or_closes():
    actor, _ = _nets()
    expert = _expert()
    plain = DecayingBCLoss(actor, reduction="none").bc_error(expert)
    weighted = DecayingBCLoss(actor, reduction="none", gripper_weight=4.0).bc_error(expert)
    gripper = expert["action"].argmax(-1) >= 6  # 'open' (6) and 'close' (7)
    assert gripper.any() and (~gripper).any()
    torch.testing.assert_close(weighted[gripper], 4.0 * plain[gripper])
    torch.testing.assert_close(weighted[~gripper], plain[~gripper])


def test_bc_rejects_an_unknown_criterion_and_a_bad_temperature_or_weight():
    actor, _ = _nets()
    with pytest.raises(ValueError, match="criterion"):
        DecayingBCLoss(actor, criterion="huber")
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="temperature"):
            DecayingBCLoss(actor, criterion="cross_entropy", temperature=bad)
        with pytest.raises(ValueError, match="gripper_weight"):
            DecayingBCLoss(actor, gripper_weight=bad)


def test_bc_rejects_negative_schedule():
    actor, _ = _nets()
    with pytest.raises(ValueError, match="lambda_0"):
        DecayingBCLoss(actor, lambda_0=-1.0)
    with pytest.raises(ValueError, match="decay"):
        DecayingBCLoss(actor, decay=-0.1)


@pytest.mark.parametrize("nested", [True, False])
def test_aetd3_actor_loss_equals_td3_actor_loss_plus_lambda_bc(nested: bool):
    actor, qvalue = _nets()
    ae = AETD3Loss(actor, qvalue, action_spec=SPEC, lambda_0=0.7, decay=0.05)
    ae.bc.step(7)
    # the stock TD3Loss on copies of the same weights (its twin critic is resampled at init)
    actor2, qvalue2 = _nets(seed=5)
    td3 = TD3Loss(actor2, qvalue2, action_spec=SPEC)
    td3.actor_network_params.data.update_(ae.actor_network_params.data)
    td3.qvalue_network_params.data.update_(ae.qvalue_network_params.data)
    td3.target_actor_network_params.update_(ae.target_actor_network_params)
    td3.target_qvalue_network_params.update_(ae.target_qvalue_network_params)

    online, expert = _online(), _expert()
    rl, _ = td3.actor_loss(online.clone())
    lam = 0.7 * math.exp(-0.05 * 7)
    with torch.no_grad():
        pred = actor(expert.select("observation").clone())["action"]
    bc = (pred - expert["action"]).pow(2).sum(-1).mean()
    expected = rl.item() + lam * bc.item()

    if nested:
        batch = online.clone()
        batch["expert"] = expert
        got, meta = ae.actor_loss(batch)
    else:
        got, meta = ae.actor_loss(online.clone(), expert)
    assert got.item() == pytest.approx(expected, rel=1e-5)
    assert meta["actor_rl"].item() == pytest.approx(rl.item(), rel=1e-5)
    assert meta["lambda_bc"].item() == pytest.approx(lam, rel=1e-6)
    assert meta["bc_error"].item() == pytest.approx(bc.item(), rel=1e-5)
    # the critic loss is untouched TD3 (same noise draw -> same value)
    torch.manual_seed(11)
    q_ae, _ = ae.value_loss(online.clone())
    torch.manual_seed(11)
    q_td3, _ = td3.value_loss(online.clone())
    assert q_ae.item() == pytest.approx(q_td3.item(), rel=1e-5)


def test_aetd3_without_expert_batch_names_the_key():
    actor, qvalue = _nets()
    ae = AETD3Loss(actor, qvalue, action_spec=SPEC)
    with pytest.raises(KeyError, match="expert"):
        ae.actor_loss(_online())


def test_aetd3_forward_reads_the_nested_expert_batch():
    actor, qvalue = _nets()
    ae = AETD3Loss(actor, qvalue, action_spec=SPEC, lambda_0=1.0)
    batch = _online()
    batch["expert"] = _expert()
    out = ae(batch)
    assert {"loss_actor", "loss_qvalue", "lambda_bc", "bc_error", "bc_weighted", "actor_rl"} <= set(out.keys())
    assert out["loss_actor"].item() == pytest.approx(out["actor_rl"].item() + out["bc_weighted"].item(), rel=1e-5)


def test_q_normalize_divides_the_rl_term_by_mean_abs_q_and_leaves_bc_alone():
    actor, qvalue = _nets()
    plain = AETD3Loss(actor, qvalue, action_spec=SPEC, lambda_0=0.5)
    normed = AETD3Loss(actor, qvalue, action_spec=SPEC, lambda_0=0.5, q_normalize=True)
    normed.qvalue_network_params.data.update_(plain.qvalue_network_params.data)
    online, expert = _online(), _expert()
    got_plain, meta_plain = plain.actor_loss(online.clone(), expert)
    got_normed, meta_normed = normed.actor_loss(online.clone(), expert)
    q = meta_plain["state_action_value_actor"][0]
    assert meta_normed["actor_rl"].item() == pytest.approx((-q.mean() / q.abs().mean()).item(), rel=1e-5)
    assert meta_normed["bc_weighted"].item() == pytest.approx(meta_plain["bc_weighted"].item(), rel=1e-6)
    assert got_normed.item() == pytest.approx(meta_normed["actor_rl"].item() + meta_normed["bc_weighted"].item(),
                                              rel=1e-5)
