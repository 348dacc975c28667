"""Episode records that reproduce the paper's Table 3 (lab, n = 20 per scenario and method).

Not results of ours: the paper's published percentages turned back into counts (k = pct * n / 100), used to
check that our aggregation and statistics give the paper's own numbers. Times alternate mean +- 1 s so each
group's mean is the published one.
"""
from pushavoid_trl.evaluation.metrics import EpisodeRecord

METHODS = ("rrt_connect", "dqn", "td3", "ae_td3")
SCENARIOS = ("scenario_1", "scenario_2", "scenario_3", "scenario_4")
# scenario -> method -> (grasp %, harvest %, collision %, time s), Table 3 as printed.
TABLE3 = {
    "scenario_1": {"rrt_connect": (80.0, 70.0, 21.4, 13.2), "dqn": (80.0, 75.0, 26.7, 12.8),
                   "td3": (85.0, 75.0, 20.0, 12.1), "ae_td3": (95.0, 90.0, 5.6, 9.5)},
    "scenario_2": {"rrt_connect": (70.0, 60.0, 25.0, 14.1), "dqn": (75.0, 70.0, 21.4, 13.7),
                   "td3": (80.0, 70.0, 21.4, 13.3), "ae_td3": (90.0, 85.0, 11.8, 10.7)},
    "scenario_3": {"rrt_connect": (60.0, 45.0, 33.3, 15.8), "dqn": (65.0, 55.0, 27.3, 14.5),
                   "td3": (70.0, 60.0, 25.0, 14.2), "ae_td3": (85.0, 75.0, 20.0, 11.6)},
    "scenario_4": {"rrt_connect": (55.0, 40.0, 37.5, 16.2), "dqn": (60.0, 50.0, 30.0, 15.1),
                   "td3": (65.0, 55.0, 27.3, 14.8), "ae_td3": (80.0, 75.0, 13.3, 12.1)},
}
N = 20


def paper_records(n: int = N, spread: float = 1.0) -> list[EpisodeRecord]:
    out = []
    for s in SCENARIOS:
        for m in METHODS:
            g_pct, h_pct, c_pct, t = TABLE3[s][m]
            g, h = round(g_pct * n / 100), round(h_pct * n / 100)
            c = round(c_pct * h / 100)
            for i in range(n):
                out.append(EpisodeRecord(
                    method=m, scenario=s, seed=i, localized=True, grasped=i < g, harvested=i < h,
                    harmful_collision=i < c, time_s=t + (spread if i % 2 else -spread), steps=100 + i,
                ))
    return out
