"""A stand-in episode function for the evaluator's smoke tests: made-up records, never results.

Outcomes are drawn from the spec's seed and method, so paired trials stay reproducible.
"""
import zlib

import numpy as np

from pushavoid_trl.evaluation.metrics import EpisodeRecord
from pushavoid_trl.evaluation.runner import EpisodeOutcome, EpisodeSpec

P_HARVEST = {"ae_td3": 0.9, "td3": 0.65, "dqn": 0.6, "rrt_connect": 0.5}


def fake_episode(spec: EpisodeSpec) -> EpisodeOutcome:
    rng = np.random.default_rng([spec.seed, zlib.crc32(spec.method.encode())])
    p = P_HARVEST.get(spec.method, 0.5)
    grasped = bool(rng.random() < min(1.0, p + 0.1))
    harvested = grasped and bool(rng.random() < p / min(1.0, p + 0.1))
    steps = int(rng.integers(150, 600))
    rec = EpisodeRecord(spec.method, spec.scenario, spec.seed, localized=True, grasped=grasped,
                        harvested=harvested, harmful_collision=harvested and bool(rng.random() < 0.2),
                        time_s=steps * 0.05, steps=steps)
    cams = maps = None
    if spec.record_video:
        cams = [rng.integers(0, 255, (40, 64, 3), dtype=np.uint8) for _ in range(3)]
        maps = [rng.integers(0, 255, (10, 10, 3), dtype=np.uint8) for _ in range(3)]
    return EpisodeOutcome(rec, cams, maps)
