"""Table 3 (scenario x method) and the pooled comparison table, as Markdown, CSV and LaTeX.

The CSV keeps every number (k, n, rate, CI bounds, p-values) for machine use; Markdown and LaTeX show the
paper's layout, one formatted cell per metric: ``rate (k/n) [lo, hi]`` in %, time ``mean [lo, hi] (n)`` in s.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import pandas as pd

from pushavoid_trl.evaluation.metrics import EpisodeRecord, MetricCounts, aggregate, group_records
from pushavoid_trl.evaluation.stats import compare_to_baselines, mean_t_ci, wilson

METRICS = ("grasp", "harvest", "collision")
DISPLAY = {
    "grasp": "Grasp success (%)",
    "harvest": "Harvest success (%)",
    "collision": "Collision rate (%)",
    "time": "Average time (s)",
}


def _order(values: Iterable[str], preferred: Sequence[str] | None) -> list[str]:
    seen = list(dict.fromkeys(values))
    if preferred is None:
        return seen
    missing = [v for v in seen if v not in preferred]
    return [v for v in preferred if v in seen] + missing


def _metric_row(c: MetricCounts) -> dict:
    row: dict = {"episodes": c.n_episodes, "localized": c.n_localized}
    for name in METRICS:
        p = wilson(*getattr(c, name))
        row.update({f"{name}_k": p.k, f"{name}_n": p.n, f"{name}_rate": p.rate, f"{name}_lo": p.lo, f"{name}_hi": p.hi})
        row[f"{name}_cell"] = p.fmt()
    t = mean_t_ci(c.times)
    row.update({"time_n": t.n, "time_mean": t.mean, "time_lo": t.lo, "time_hi": t.hi, "time_cell": t.fmt()})
    row["time_basis"] = c.time_basis
    return row


def scenario_table(
    records: Sequence[EpisodeRecord],
    methods: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    time_basis: str = "localized",
) -> pd.DataFrame:
    """Table 3 equivalent: one row per (scenario, method), all four metrics with 95% CIs."""
    if not records:
        raise ValueError("scenario_table: no episode records")
    groups = group_records(records, ("scenario", "method"))
    rows = []
    for s in _order((r.scenario for r in records), scenarios):
        for m in _order((r.method for r in records), methods):
            if (s, m) in groups:
                rows.append({"scenario": s, "method": m, **_metric_row(aggregate(groups[(s, m)], time_basis))})
    return pd.DataFrame(rows)


def pooled_table(
    records: Sequence[EpisodeRecord],
    methods: Sequence[str] | None = None,
    reference: str = "ae_td3",
    alpha: float = 0.05,
    time_basis: str = "localized",
) -> pd.DataFrame:
    """One row per method pooled over scenarios, with the reference-vs-baseline harvest tests (Holm)."""
    if not records:
        raise ValueError("pooled_table: no episode records")
    groups = group_records(records, ("method",))
    order = _order((r.method for r in records), methods)
    counts = {m: aggregate(groups[(m,)], time_basis) for m in order}
    rows = [{"method": m, **_metric_row(counts[m])} for m in order]
    df = pd.DataFrame(rows)
    df["z"] = float("nan")
    df["p_raw"] = float("nan")
    df["p_holm"] = float("nan")
    df["significant"] = pd.array([pd.NA] * len(df), dtype="boolean")
    if reference in counts and all(c.n_localized > 0 for c in counts.values()):
        for cmp in compare_to_baselines({m: c.harvest for m, c in counts.items()}, reference, alpha):
            i = df.index[df["method"] == cmp.baseline][0]
            df.loc[i, ["z", "p_raw", "p_holm"]] = [cmp.z, cmp.p_raw, cmp.p_holm]
            df.loc[i, "significant"] = cmp.reject
    return df


def display_table(df: pd.DataFrame, keys: Sequence[str], pooled: bool) -> pd.DataFrame:
    """The printed columns (metric cells, and the Holm p-value when pooled) of a scenario or pooled table."""
    out = df[list(keys)].copy()
    for name in (*METRICS, "time"):
        out[DISPLAY[name]] = df[f"{name}_cell"]
    if pooled:
        out["p (Holm) vs reference"] = [
            "ref" if pd.isna(p) else f"{p:.5f}{' *' if s else ''}" for p, s in zip(df["p_holm"], df["significant"])
        ]
    return out


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub Markdown table. Hand-written because pandas' ``to_markdown`` needs ``tabulate``, which is not
    a dependency of the project."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(str(v).replace("|", "\\|") for v in row) + " |")
    return "\n".join(lines) + "\n"


_LATEX_SPECIALS = {c: "\\" + c for c in "&%$#_{}"} | {
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
    "\\": r"\textbackslash{}",
}


def _escape_latex(text: str) -> str:
    """Escape a caption. pandas escapes cells and headers (``escape="latex"``) but not the caption, and its
    escaper is private, so this small table does it."""
    return "".join(_LATEX_SPECIALS.get(ch, ch) for ch in text)


def to_latex(df: pd.DataFrame, caption: str) -> str:
    """A booktabs table; cells, headers and caption are LaTeX-escaped (they contain % and _)."""
    sty = df.style.hide(axis="index").format(escape="latex").format_index(escape="latex", axis=1)
    return sty.to_latex(caption=_escape_latex(caption), hrules=True)


def write_tables(
    records: Sequence[EpisodeRecord],
    out_dir: str | Path,
    methods: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    reference: str = "ae_td3",
    alpha: float = 0.05,
    time_basis: str = "localized",
    echo: bool = True,
) -> dict[str, Path]:
    """Write ``table3.{md,csv,tex}`` and ``pooled.{md,csv,tex}`` into ``out_dir``; print the Markdown."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t3 = scenario_table(records, methods, scenarios, time_basis)
    pooled = pooled_table(records, methods, reference, alpha, time_basis)
    note = (
        f"Wilson 95% CIs (z = 1.96) for rates, t-based 95% CI for time (basis: {time_basis} episodes); "
        f"two-sided pooled two-proportion z-tests of harvest success, {reference} vs each baseline, "
        f"Holm-adjusted, * = significant at alpha = {alpha}."
    )
    paths: dict[str, Path] = {}
    for name, df, disp, caption in (
        ("table3", t3, display_table(t3, ["scenario", "method"], False), "Per-scenario results (Table 3 equivalent)."),
        ("pooled", pooled, display_table(pooled, ["method"], True), "Pooled results over scenarios. " + note),
    ):
        paths[f"{name}.csv"] = out / f"{name}.csv"
        df.to_csv(paths[f"{name}.csv"], index=False)
        md = f"**{caption}**\n\n" + to_markdown(disp) + ("" if name == "table3" else "\n" + note + "\n")
        paths[f"{name}.md"] = out / f"{name}.md"
        paths[f"{name}.md"].write_text(md)
        paths[f"{name}.tex"] = out / f"{name}.tex"
        paths[f"{name}.tex"].write_text(to_latex(disp, caption))
        if echo:
            print(md)
    return paths
