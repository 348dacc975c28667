"""Figure 9: episode reward vs episode for AE-TD3, TD3, SAC and DDPG on one plot, from the recipes' CSV logs.

    python recipes/plot_training_curves.py runs=[runs/train/ae_td3,runs/train/td3,runs/train/sac,runs/train/ddpg]

Reads ``<run>/logs/<algo>/scalars/episode/return.csv`` (torchrl's CSVLogger: "step,value" per episode) and
draws the raw returns faintly with a moving average on top. Writes ``out`` (default
``docs/figures/training_curves.png``).
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

LABELS = {"ae_td3": "AE-TD3", "td3": "TD3", "sac": "SAC", "ddpg": "DDPG", "dqn": "DQN"}


def read_returns(run: Path) -> tuple[str, np.ndarray, np.ndarray]:
    files = sorted(run.glob("logs/*/scalars/episode/return.csv"))
    if not files:
        raise FileNotFoundError(f"{run}: no logs/<algo>/scalars/episode/return.csv (is it a recipes/train.py run?)")
    algo = files[0].parts[-4]
    rows = list(csv.reader(files[0].open()))
    ep = np.array([float(r[0]) for r in rows])
    ret = np.array([float(r[1]) for r in rows])
    order = np.argsort(ep, kind="stable")
    ep, ret = ep[order], ret[order]
    _, last = np.unique(ep[::-1], return_index=True)  # a resumed run may log an episode twice: keep the last
    keep = len(ep) - 1 - last
    return algo, ep[keep], ret[keep]


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    if len(x) < 2:
        return x
    w = max(1, min(window, len(x)))
    c = np.cumsum(np.insert(x, 0, 0.0))
    head = c[1:w] / np.arange(1, w)
    return np.concatenate([head, (c[w:] - c[:-w]) / w])


def plot(runs: list[Path], out: Path, window: int = 10) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for run in runs:
        algo, ep, ret = read_returns(run)
        line, = ax.plot(ep, smooth(ret, window), label=f"{LABELS.get(algo, algo)} ({len(ep)} episodes)")
        ax.plot(ep, ret, color=line.get_color(), alpha=0.2, linewidth=0.8)
    ax.set_xlabel("episode")
    ax.set_ylabel("episode reward")
    ax.set_title("Training reward (moving average of %d episodes)" % window)
    ax.grid(alpha=0.3)
    ax.legend()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str]) -> None:
    opts = {"runs": None, "out": "docs/figures/training_curves.png", "window": "10"}
    for a in argv:
        k, sep, v = a.partition("=")
        if not sep or k not in opts:
            raise SystemExit(f"unknown argument {a!r}; expected {sorted(opts)} as key=value")
        opts[k] = v
    if not opts["runs"]:
        raise SystemExit("runs=[dir,dir,...] is required")
    runs = [Path(r) for r in opts["runs"].strip("[]").split(",") if r]
    print("wrote", plot(runs, Path(opts["out"]), int(opts["window"])))


if __name__ == "__main__":
    main(sys.argv[1:])
