"""A learned harm mask (a safety critic, in the manner of Recovery RL, Thananjeyan et al. 2021): can the actor's
own explored rollouts teach a critic which primitives lead to a harmful collision soon, and does masking them
make the committed actor's harvests cleaner?

Three steps, each a subcommand:

- ``collect``: the actor's rollouts on training scenes (``paired_seed(--seed, scenario, trial)``, with ``--seed``
  away from the evaluator's 0-2), batched through the evaluator's ``episode_queue``; on each step, with
  probability ``--eps`` per env, the actor's preference vector is replaced by a uniform one (a random feasible
  motion primitive while the gripper is open), so the critic sees what other moves lead to. Kept per step: ``observation``,
  ``previous_primitive``, ``action_mask``, the executed primitive, ``info/harmful_collision``, ``harvested``.
- ``train``: an MLP on ``(observation, previous_primitive)`` with one logit per primitive, trained on the
  executed one: label 1 when the episode's first harmful step comes within ``--horizon`` steps (the step itself
  included), 0 otherwise; steps at or after the first harmful one are dropped (an episode is harmful once).
  Reports the held-out ROC AUC (episodes split 80/20 by a seeded permutation) and the positive share, and the
  AUC that matters: whether the critic's score over the steps up to an episode's first close tells a harmful
  episode from a clean one (``close_window_auc``).
- ``evaluate``: the evaluator's validation trials (``paired_seed(seed, scenario, trial)``, as
  ``recipes/evaluate.py seed=S trials=T`` plays them), batched, with and without the mask: before each step the
  primitives whose predicted harm probability exceeds ``--threshold`` are removed from ``action_mask`` unless none
  would be left (then the mask is left alone). Prints harvests, harmful collisions and time for both arms, paired
  on the same trials and the same batched code path, and writes one JSON line per trial and arm; ``compare``
  tabulates two such files side by side.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/harm_critic.py collect --checkpoint
assets/checkpoints/ae_td3.pt --seed 100 --trials 60 --eps 0.1 --out harm/collect_100.pt``; ``train --data harm/*.pt --out
harm/critic.pt``; ``evaluate --critic harm/critic.pt --seed 1 --trials 20 --out harm/eval_s1.jsonl``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from scipy.stats import rankdata
from tensordict import TensorDictBase

from pushavoid_trl.conventions.gripper import OPEN_CLOSURE
from pushavoid_trl.evaluation.methods import checkpoint_env_options, load_policy, make_method_env
from pushavoid_trl.evaluation.metrics import record_from_rollout
from pushavoid_trl.evaluation.runner import (SCENARIOS, LOCALIZED_KEY, episode_queue, kept_step, paired_seed,
                                             read_records)
from pushavoid_trl.kinematics import CLOSE, OPEN

LAB = SCENARIOS  # the four lab scenarios the evaluator plays
METHOD = "ae_td3"  # the shielded preference-vector pipeline the committed AE-TD3 and BC actors run in


def critic_input(td: TensorDictBase) -> torch.Tensor:
    """What the critic reads, as the actor does: ``observation`` ++ ``previous_primitive``."""
    return torch.cat([td["observation"], td["previous_primitive"]], -1)


def _env_and_policy(checkpoint: str, scenario: str, num_envs: int):
    env = make_method_env(METHOD, scenario, 0, num_envs=num_envs, **checkpoint_env_options(checkpoint))
    return env, load_policy(METHOD, env=env, checkpoint=checkpoint)


def collect(checkpoint: str, scenarios: list[str], seed: int, trials: int, eps: float, num_envs: int,
            out: Path) -> None:
    """Explored rollouts of the actor on ``trials`` training scenes per scenario, saved as a list of episodes."""
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"--eps must lie in [0, 1], got {eps}")
    g = torch.Generator().manual_seed(seed)
    episodes = []
    for scenario in scenarios:
        env, actor = _env_and_policy(checkpoint, scenario, num_envs)
        n = int(env.batch_size[0])

        def policy(td: TensorDict) -> TensorDict:
            td = actor(td)
            # explore with motion primitives only, and only while the gripper is open: a random 'open' drops a
            # held fruit and a random 'close' ends an approach, which no harvesting policy would do
            flip = (torch.rand(n, generator=g) < eps) & (td["gripper", "state"][:, 0] <= OPEN_CLOSURE)
            pref = torch.rand(n, 8, generator=g) * 2 - 1
            pref[:, OPEN:] = -1.0  # below every motion primitive: the masked argmax picks a random feasible move
            td["action"] = torch.where(flip[:, None], pref, td["action"])
            td["explored"] = flip[:, None]
            return td

        def keep(td: TensorDict) -> TensorDict:
            nxt = td["next"]
            return TensorDict(
                observation=td["observation"], previous_primitive=td["previous_primitive"],
                action_mask=td["action_mask"], explored=td["explored"],
                primitive=nxt["previous_primitive"].argmax(-1, keepdim=True),
                harmful=nxt["info", "harmful_collision"], harvested=nxt["info", "harvested"],
                batch_size=td.batch_size)

        seeds = [paired_seed(seed, scenario, t) for t in range(trials)]
        t0 = time.perf_counter()
        try:
            for k, steps in episode_queue(env, policy, seeds, [600] * trials, keep):
                episodes.append(dict(scenario=scenario, seed=seeds[k], steps=steps))
        finally:
            env.close()
        done = [e for e in episodes if e["scenario"] == scenario]
        print(f"{scenario}: {len(done)} episodes, {sum(int(e['steps']['harvested'].any()) for e in done)} "
              f"harvests, {sum(int(e['steps']['harmful'].any()) for e in done)} harmful, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(dict(checkpoint=checkpoint, seed=seed, eps=eps, episodes=episodes), out)
    print(f"wrote {out}")


def labelled_steps(episodes: list[dict], horizon: int) -> TensorDict:
    """Every step before an episode's first harmful one, labelled 1 when that step comes within ``horizon``."""
    rows = []
    for e, ep in enumerate(episodes):
        s = ep["steps"]
        harm = s["harmful"].reshape(-1).nonzero()
        first = int(harm[0]) if harm.numel() else None
        # up to and including the harmful step itself: its own primitive led to it
        end = s.batch_size[0] if first is None else first + 1
        label = torch.zeros(end) if first is None else ((first - torch.arange(end)) < horizon).float()
        rows.append(TensorDict(x=critic_input(s[:end]), primitive=s["primitive"][:end, 0], label=label,
                               episode=torch.full((end,), e), batch_size=[end]))
    return torch.cat(rows)


class HarmCritic(torch.nn.Module):
    """(observation ++ previous_primitive) -> one harm logit per primitive; inputs standardised by the training
    set's mean and spread (stored as buffers, so the file alone rebuilds it)."""

    def __init__(self, dim: int, hidden: int = 256):
        super().__init__()
        self.register_buffer("mu", torch.zeros(dim))
        self.register_buffer("sd", torch.ones(dim))
        self.net = torch.nn.Sequential(torch.nn.Linear(dim, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                                       torch.nn.ReLU(), torch.nn.Linear(hidden, 8))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mu) / self.sd)


def roc_auc(score: torch.Tensor, label: torch.Tensor) -> float:
    """ROC AUC as the Mann-Whitney U of the positives over ``n_pos * n_neg`` (scipy's average ranks: ties count
    half); NaN without both classes."""
    pos = label > 0.5
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score.double().numpy())
    return float((ranks[pos.numpy()].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def train(data: list[Path], horizon: int, epochs: int, seed: int, out: Path) -> None:
    if horizon < 1 or epochs < 1:
        raise ValueError(f"--horizon and --epochs must be >= 1, got {horizon} and {epochs}")
    torch.manual_seed(seed)
    episodes = [ep for p in data for ep in torch.load(p, weights_only=False)["episodes"]]
    steps = labelled_steps(episodes, horizon)
    perm = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(seed))
    held = set(perm[: max(1, len(episodes) // 5)].tolist())
    is_held = torch.tensor([int(e) in held for e in steps["episode"].tolist()])
    tr, te = steps[~is_held], steps[is_held]
    print(f"{len(episodes)} episodes ({sum(int(e['steps']['harmful'].any()) for e in episodes)} harmful), "
          f"{tr.batch_size[0]} training steps ({tr['label'].mean():.3f} positive), {te.batch_size[0]} held out "
          f"({te['label'].mean():.3f} positive), horizon {horizon}")
    critic = HarmCritic(tr["x"].shape[-1])
    critic.mu.copy_(tr["x"].mean(0))
    critic.sd.copy_(tr["x"].std(0).clamp_min(1e-3))
    opt = torch.optim.Adam(critic.parameters(), lr=1e-3, weight_decay=1e-4)
    pos_weight = ((1 - tr["label"].mean()) / tr["label"].mean().clamp_min(1e-6)).sqrt()
    n = tr.batch_size[0]
    held_auc = float("nan")
    for epoch in range(epochs):
        for idx in torch.randperm(n).split(512):
            b = tr[idx]
            logit = critic(b["x"]).gather(-1, b["primitive"][:, None])[:, 0]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, b["label"], pos_weight=pos_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            p = torch.sigmoid(critic(te["x"]).gather(-1, te["primitive"][:, None])[:, 0])
        held_auc = roc_auc(p, te["label"])
        print(f"epoch {epoch + 1}: train loss {loss.item():.4f}, held-out AUC {held_auc:.3f}", flush=True)
    for thr in (0.3, 0.5, 0.7, 0.9):
        flag = p > thr
        tp = int((flag & (te["label"] > 0.5)).sum())
        print(f"threshold {thr}: flags {float(flag.float().mean()):.3%} of held-out steps, recall "
              f"{tp / max(1, int((te['label'] > 0.5).sum())):.3f}, precision {tp / max(1, int(flag.sum())):.3f}")
    close_auc, n_close, n_close_harmful = close_window_auc(critic, [episodes[i] for i in sorted(held)], horizon)
    print(f"held-out episodes, max predicted harm over the {horizon} steps up to the first close (or the first "
          f"harm): AUC {close_auc:.3f} for harmful against clean ({n_close_harmful} of {n_close} harmful)")
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(dict(state=critic.state_dict(), dim=tr["x"].shape[-1], horizon=horizon,
                    auc=held_auc, close_auc=close_auc, data=[str(d) for d in data]), out)
    print(f"wrote {out}")


def close_window_auc(critic: HarmCritic, episodes: list[dict], window: int) -> tuple[float, int, int]:
    """Does the critic tell a harmful close from a clean one? Per episode, the highest predicted harm of the
    executed primitives over the ``window`` steps up to its first 'close' (or its first harmful step, if earlier);
    ROC AUC of that score for harmful against clean episodes. A step-level AUC mostly rewards knowing that a close
    is near, which every episode reaches; this one asks whether the close will harm."""
    score, label = [], []
    for ep in episodes:
        s = ep["steps"]
        prim, harm = s["primitive"][:, 0], s["harmful"][:, 0]
        ends = [int(x[0]) for x in ((prim == CLOSE).nonzero(), harm.nonzero()) if x.numel()]
        if not ends:
            continue
        end = min(ends)
        lo = max(0, end - window)
        with torch.no_grad():
            risk = torch.sigmoid(critic(critic_input(s[lo:end + 1]))).gather(-1, prim[lo:end + 1, None])[:, 0]
        score.append(float(risk.max()))
        label.append(float(harm.any()))
    label_t = torch.tensor(label)
    return roc_auc(torch.tensor(score), label_t), len(label), int(label_t.sum())


def masked(actor, critic: HarmCritic | None, threshold: float, counter: dict):
    """The actor, with the critic's risky primitives removed from ``action_mask`` first (never all of them)."""

    def policy(td: TensorDict) -> TensorDict:
        if critic is not None:
            with torch.no_grad():
                risk = torch.sigmoid(critic(critic_input(td)))
            mask = td["action_mask"]
            cut = mask & (risk <= threshold)
            keep_any = cut.any(-1, keepdim=True)
            new = torch.where(keep_any, cut, mask)
            counter["masked_steps"] += int((new != mask).any(-1).sum())
            counter["steps"] += mask.shape[0]
            td["action_mask"] = new
        return actor(td)

    return policy


def evaluate(checkpoint: str, critic_path: Path | None, threshold: float, seed: int, trials: int, num_envs: int,
             out: Path) -> None:
    critic = None
    if critic_path is not None:
        saved = torch.load(critic_path, weights_only=False)
        critic = HarmCritic(saved["dim"])
        critic.load_state_dict(saved["state"])
        critic.eval()
    counter = {"masked_steps": 0, "steps": 0}
    rows = []
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w") as f:
        for scenario in LAB:
            env, actor = _env_and_policy(checkpoint, scenario, num_envs)
            seeds = [paired_seed(seed, scenario, t) for t in range(trials)]
            try:
                for k, steps in episode_queue(env, masked(actor, critic, threshold, counter), seeds, [600] * trials,
                                              lambda td: kept_step(td["next"])):
                    r = record_from_rollout(steps, method=METHOD, scenario=scenario, seed=seeds[k],
                                            localized_key=LOCALIZED_KEY)
                    rows.append(dict(scenario=scenario, trial=k, seed=seeds[k], harvested=r.harvested,
                                     harmful=r.harmful_collision, time_s=r.time_s, steps=r.steps,
                                     critic=str(critic_path), threshold=threshold))
                    f.write(json.dumps(rows[-1]) + "\n")
                    f.flush()
            finally:
                env.close()
    h = [r for r in rows if r["harvested"]]
    print(f"{out}: {len(h)}/{len(rows)} harvests, {sum(r['harmful'] for r in h)} harmful, time "
          f"{sum(r['time_s'] for r in rows) / len(rows):.2f} s, masked {counter['masked_steps']} of "
          f"{counter['steps']} steps")


def compare(control: list[Path], masked_runs: list[Path], label: str = "mask", method: str = METHOD,
            treated_method: str | None = None) -> None:
    """Both arms on the same trials: harvests, harmful share of harvests, clean harvests and time, per scenario
    and pooled, with two-proportion z-tests (``evaluation.stats``). ``label`` names the second arm; ``method`` picks
    the rows of an evaluator's ``records.csv``, and ``treated_method`` (default: ``method``) the second arm's, so
    that two methods' runs of the same trials (bc against ae_td3) can be paired."""
    from statsmodels.stats.contingency_tables import mcnemar

    from pushavoid_trl.evaluation.stats import two_proportion_ztest, wilson

    def read(paths: list[Path], method: str) -> dict:
        """JSON lines of this script's, or an evaluator's ``records.csv`` (its ``method`` rows)."""
        rows = []
        for p in paths:
            if p.suffix == ".csv":
                rows += [dict(scenario=r.scenario, seed=r.seed, harvested=r.harvested, harmful=r.harmful_collision,
                              time_s=r.time_s) for r in read_records(p) if r.method == method]
            else:
                rows += [json.loads(line) for line in p.read_text().splitlines()]
        return {(r["scenario"], r["seed"]): r for r in rows}

    a, b = read(control, method), read(masked_runs, treated_method or method)
    if set(a) != set(b):
        sys.exit(f"the arms played different trials: {len(set(a) ^ set(b))} differ")

    def summary(arm: dict, keys: list) -> tuple[int, int, float]:
        """Harvests, harmful harvests and mean time of ``arm`` over ``keys``."""
        harvests = [arm[k] for k in keys if arm[k]["harvested"]]
        return len(harvests), sum(r["harmful"] for r in harvests), sum(arm[k]["time_s"] for k in keys) / len(keys)

    def row(name: str, keys: list) -> tuple[int, int, int, int]:
        (na, xa, ta), (nb, xb, tb) = summary(a, keys), summary(b, keys)
        print(f"| {name} | {len(keys)} | {na} / {nb} | {xa}/{na} / {xb}/{nb} | {na - xa} / {nb - xb} | "
              f"{ta:.2f} / {tb:.2f} |")
        return na, xa, nb, xb

    print(f"| scenario | trials | harvests (control / {label}) | harmful of harvests | clean harvests | time (s) |")
    print("|---|---|---|---|---|---|")
    for scen in LAB:
        keys = [k for k in a if k[0] == scen]
        if keys:
            row(scen, keys)
    n = len(a)
    na, xa, nb, xb = row("pooled", list(a))
    wa, wb = wilson(xa, na), wilson(xb, nb)

    def clean(r: dict) -> bool:
        return r["harvested"] and not r["harmful"]

    # the trials are paired (one scene, both arms): McNemar's exact test on the trials whose clean harvest differs
    only_a = sum(clean(a[k]) and not clean(b[k]) for k in a)
    only_b = sum(clean(b[k]) and not clean(a[k]) for k in a)
    paired = mcnemar([[0, only_a], [only_b, 0]], exact=True).pvalue
    print(f"harmful share: control {xa}/{na} [{wa.lo:.1%}, {wa.hi:.1%}], {label} {xb}/{nb} "
          f"[{wb.lo:.1%}, {wb.hi:.1%}], p = {two_proportion_ztest(xa, na, xb, nb)[1]:.3f}; clean harvests "
          f"p = {two_proportion_ztest(na - xa, n, nb - xb, n)[1]:.3f}; paired: clean in control only {only_a}, in "
          f"{label} only {only_b}, McNemar exact p = {paired:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    def rollouts(name: str, seed: int, trials: int) -> argparse.ArgumentParser:
        """A subcommand that plays the actor on trials: collect and evaluate."""
        p = sub.add_parser(name)
        p.add_argument("--checkpoint", default="assets/checkpoints/ae_td3.pt")
        p.add_argument("--seed", type=int, default=seed)
        p.add_argument("--trials", type=int, default=trials, help="per lab scenario")
        p.add_argument("--num-envs", type=int, default=10)
        p.add_argument("--out", type=Path, required=True)
        return p

    c = rollouts("collect", seed=100, trials=60)
    c.add_argument("--scenarios", nargs="+", default=list(LAB))
    c.add_argument("--eps", type=float, default=0.1)
    t = sub.add_parser("train")
    t.add_argument("--data", type=Path, nargs="+", required=True)
    t.add_argument("--horizon", type=int, default=20)
    t.add_argument("--epochs", type=int, default=15)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", type=Path, required=True)
    e = rollouts("evaluate", seed=1, trials=20)
    e.add_argument("--critic", type=Path, default=None, help="omit for the control arm (no mask)")
    e.add_argument("--threshold", type=float, default=0.5)
    m = sub.add_parser("compare")
    m.add_argument("--control", type=Path, nargs="+", required=True)
    m.add_argument("--masked", type=Path, nargs="+", required=True)
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.cmd == "collect":
        collect(a.checkpoint, a.scenarios, a.seed, a.trials, a.eps, a.num_envs, a.out)
    elif a.cmd == "compare":
        compare(a.control, a.masked)
    elif a.cmd == "train":
        train(a.data, a.horizon, a.epochs, a.seed, a.out)
    else:
        if not 0.0 < a.threshold < 1.0 or math.isnan(a.threshold):
            sys.exit(f"--threshold must lie in (0, 1), got {a.threshold}")
        evaluate(a.checkpoint, a.critic, a.threshold, a.seed, a.trials, a.num_envs, a.out)


if __name__ == "__main__":
    main()
