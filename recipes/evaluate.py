"""Evaluate every method on the paper's four scenarios and write the tables, Figure 12 and the videos.

    python recipes/evaluate.py trials=5 methods=[ae_td3,rrt_connect]

Outputs go into the Hydra run folder (``runs/evaluate/<time>/``) or ``run_dir=...``: records.csv,
table3.{md,csv,tex}, pooled.{md,csv,tex}, figure12.png, config.yaml, and for trial 0 of every method and
scenario (``video=false`` turns it off, ``video=[ae_td3]`` films only the listed methods) ``videos/<method>_<scenario>.mp4`` (third-person view, eye-in-hand
depth, map render, overlay; ``.gif`` without imageio-ffmpeg) with ``videos/<method>_<scenario>_map.ply``, the
episode's final map as a 3DGS PLY (docs/visuals.md).
"""
from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from pushavoid_trl.evaluation.runner import run_evaluation


def open_overrides(args: list[str]) -> list[str]:
    """``checkpoints.td3=/path.pt`` -> ``++checkpoints.td3=/path.pt``: ``checkpoints`` is an open mapping
    (method -> file), so the documented form adds the key instead of failing Hydra's struct check with
    "Key 'td3' is not in struct". ``++`` adds or overrides, so ``+checkpoints.x=`` / ``++...`` still work."""
    return [f"++{a}" if a.startswith("checkpoints.") and "=" in a else a for a in args]


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)  # small per-step tensors: extra threads only contend on a 2-core machine
    run_dir = Path(cfg.run_dir) if cfg.run_dir else Path(HydraConfig.get().runtime.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    paths = run_evaluation(OmegaConf.to_container(cfg, resolve=True), run_dir)
    print(f"wrote {len(paths) + 1} files to {run_dir}")


if __name__ == "__main__":
    sys.argv[1:] = open_overrides(sys.argv[1:])
    main()
