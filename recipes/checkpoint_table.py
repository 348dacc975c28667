"""The committed actors' table, read from the files themselves (algo, budget, final held-out eval, git revision).

    python recipes/checkpoint_table.py assets/checkpoints > assets/checkpoints/TABLE.md
"""
from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pushavoid_trl.checkpoint import load_actor_file  # noqa: E402

ORDER = ("bc", "ae_td3", "td3", "dqn", "ddpg", "sac")


def table(folder: Path) -> str:
    files = sorted(folder.glob("*.pt"), key=lambda p: (ORDER.index(p.stem) if p.stem in ORDER else 99, p.stem))
    if not files:
        raise SystemExit(f"{folder}: no *.pt actor files")
    lines = ["| actor | trained as | frames | episodes | updates | BC steps | final eval: episodes | success | collision"
             " | return | length | git revision |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in files:
        s = load_actor_file(f)
        c, ev, cfg = s.get("counters", {}), s.get("final_eval", {}), s["config"]
        n = cfg.get("eval", {}).get("episodes", "?")
        bc = cfg.get("algo", {}).get("bc", {}) or {}
        init = bc.get("init_actor")  # a fine-tune (algo.bc.init_actor): say from what and on which demos
        trained = f"{s['algo']}, from `{Path(str(init)).name}` on `{bc.get('expert_path')}`" if init else s["algo"]
        fmt = lambda k: f"{ev[k]:.2f}" if k in ev else "-"  # noqa: E731
        lines.append(f"| {f.stem} | {trained} | {c.get('frames', '-')} | {c.get('episodes', '-')} | {c.get('updates', '-')} | "
                     f"{c.get('bc_pretrain_steps', '-')} | {n} | {fmt('success')} | {fmt('collision')} | "
                     f"{ev['return']:.1f} | {ev.get('length', float('nan')):.0f} | `{str(s.get('git_revision', '?'))[:10]}` |"
                     if "return" in ev else f"| {f.stem} | {trained} | - | - | - | - | - | - | - | - | - | - |")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: python recipes/checkpoint_table.py <folder of actor .pt files>")
    print(table(Path(sys.argv[1])))
