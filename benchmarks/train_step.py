"""AE-TD3 update time next to torchrl's stock TD3Loss update, same run, batch, and networks.

One update = what recipes/train.py does: critic loss + Adam step; on actor steps (every
``actor_delay``-th update) actor loss + Adam step + SoftUpdate (+ the BC counter for AE-TD3).
The BC term adds one actor forward/backward on the expert batch, so the goal is <= 1.15x.

Two figures per batch size:
  * actor step: an update that also trains the actor (the only kind where BC costs anything)
  * delay-2 cycle: the mean over one critic-only and one actor update, i.e. what training pays

TD3 and AE-TD3 are timed in alternation, rep by rep, so machine load drifts hit both equally;
the fastest rep of each is kept (the least-disturbed one, as ``timeit`` does) and the median is
printed next to it.

    python benchmarks/train_step.py [--batch 256 1024] [--reps 20] [--threads 0] [--device cpu]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.data import Bounded  # noqa: E402
from torchrl.objectives import SoftUpdate, TD3Loss  # noqa: E402

from pushavoid_trl.modules.models import count_parameters, make_qvalue, make_td3_actor  # noqa: E402
from pushavoid_trl.objectives import AETD3Loss  # noqa: E402

OBS, ACT = 425, 8


def batch(n: int, g: torch.Generator) -> tuple[TensorDict, TensorDict]:
    online = TensorDict(
        {
            "observation": torch.randn(n, OBS, generator=g),
            "action": torch.rand(n, ACT, generator=g) * 2 - 1,
            ("next", "observation"): torch.randn(n, OBS, generator=g),
            ("next", "reward"): torch.randn(n, 1, generator=g),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )
    idx = torch.randint(ACT, (n,), generator=g)
    expert = TensorDict(
        {"observation": torch.randn(n, OBS, generator=g),
         "action": torch.full((n, ACT), -1.0).scatter_(-1, idx[:, None], 1.0)},
        [n],
    )
    return online, expert


class Updater:
    """The recipe's TD3 / AE-TD3 update, with its own optimisers and target updater."""

    def __init__(self, loss: TD3Loss, lr: float = 1e-3) -> None:
        self.loss = loss
        self.ae = isinstance(loss, AETD3Loss)
        actor = [p for p in loss.actor_network_params.values(True, True) if isinstance(p, torch.nn.Parameter)]
        critic = [p for p in loss.qvalue_network_params.values(True, True) if isinstance(p, torch.nn.Parameter)]
        self.opt_actor = torch.optim.Adam(actor, lr=lr)
        self.opt_critic = torch.optim.Adam(critic, lr=lr)
        self.target = SoftUpdate(loss, tau=0.005)

    def __call__(self, online: TensorDict, expert: TensorDict, actor_step: bool) -> None:
        q_loss, _ = self.loss.value_loss(online)
        self.opt_critic.zero_grad(set_to_none=True)
        q_loss.backward()
        self.opt_critic.step()
        if actor_step:
            if self.ae:
                a_loss, _ = self.loss.actor_loss(online, expert)
            else:
                a_loss, _ = self.loss.actor_loss(online)
            self.opt_actor.zero_grad(set_to_none=True)
            a_loss.backward()
            self.opt_actor.step()
            self.target.step()
            if self.ae:
                self.loss.bc.step()


DEVICE = torch.device("cpu")


def _sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, *args) -> float:
    _sync()
    t0 = time.perf_counter()
    fn(*args)
    _sync()
    return time.perf_counter() - t0


def bench(n: int, reps: int, warmup: int = 3) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, (ACT,))
    actor, qvalue = make_td3_actor(OBS, spec).to(DEVICE), make_qvalue(OBS, ACT).to(DEVICE)
    td3 = Updater(TD3Loss(actor, qvalue, action_spec=spec, loss_function="l2"))
    ae = Updater(AETD3Loss(actor, qvalue, action_spec=spec, loss_function="l2", lambda_0=1.0, decay=1e-4))
    online, expert = (td.to(DEVICE) for td in batch(n, g))
    times = {k: [] for k in ("td3_actor", "ae_actor", "td3_cycle", "ae_cycle")}
    for rep in range(warmup + reps):
        pair = [("td3", td3), ("ae", ae)] if rep % 2 == 0 else [("ae", ae), ("td3", td3)]
        for name, up in pair:
            t_actor = timed(up, online, expert, True)
            t_cycle = (timed(up, online, expert, False) + timed(up, online, expert, True)) / 2
            if rep >= warmup:
                times[f"{name}_actor"].append(t_actor)
                times[f"{name}_cycle"].append(t_cycle)
    out = {k: min(v) for k, v in times.items()}
    out.update({f"{k}_median": statistics.median(v) for k, v in times.items()})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--device", default="cpu", help="cpu | cuda")
    args = ap.parse_args()
    global DEVICE
    DEVICE = torch.device(args.device)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    spec = Bounded(-1.0, 1.0, (ACT,))
    n_actor = count_parameters(make_td3_actor(OBS, spec))
    n_critic = count_parameters(make_qvalue(OBS, ACT))
    print(f"torch {torch.__version__} on {DEVICE}, {torch.get_num_threads()} threads; obs {OBS}, act {ACT}; MLP (512, 512) ReLU: "
          f"actor {n_actor:,} params, 2 critics x {n_critic:,}; best (median) of {args.reps} alternating reps")
    print(f"{'batch':>6} {'update':>14} {'TD3Loss ms':>16} {'AETD3Loss ms':>16} {'ratio':>14}")
    worst = 0.0
    for n in args.batch:
        r = bench(n, args.reps)
        for kind, label in (("actor", "actor step"), ("cycle", "delay-2 cycle")):
            t, a = r[f"td3_{kind}"] * 1e3, r[f"ae_{kind}"] * 1e3
            tm, am = r[f"td3_{kind}_median"] * 1e3, r[f"ae_{kind}_median"] * 1e3
            ratio = a / t
            if kind == "cycle":
                worst = max(worst, ratio)
            print(f"{n:>6} {label:>14} {t:>7.2f} ({tm:>6.2f}) {a:>7.2f} ({am:>6.2f}) {ratio:>6.3f} ({am / tm:.3f})")
    print(f"ratio as trained (delay-2 cycle, best reps), worst batch size: {worst:.3f}x "
          f"-> {'meets' if worst <= 1.15 else 'misses'} the 1.15x goal")


if __name__ == "__main__":
    main()
