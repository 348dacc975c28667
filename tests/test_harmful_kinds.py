"""benchmarks/harmful_kinds.py sorts a harmful episode by how its first severe step starts."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("harmful_kinds", ROOT / "benchmarks" / "harmful_kinds.py")
harmful_kinds = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(harmful_kinds)


def _steps(primitives: list[str], phase: str = "approach", caught_from: int | None = None,
           entered: int = 0, severe_after: int = 20) -> list[dict]:
    """A branch enters the cage at step ``entered``; severe once it has been in for ``severe_after`` steps, or at
    once from ``caught_from`` on (the fingers closed on it)."""
    out = []
    for t, p in enumerate(primitives):
        run = t - entered + 1 if t >= entered else 0
        caught = caught_from is not None and t >= caught_from
        out.append({"primitive": p, "phase": phase, "run": run, "caught": caught,
                    "severe": run > 0 and (caught or run >= severe_after)})
    return out


def test_a_run_of_held_opens_is_told_from_a_run_of_moves():
    held = _steps(["open"] * 16 + ["+x"] * 6)
    moving = _steps(["open"] * 2 + ["+x"] * 20)
    assert harmful_kinds.kind(held, open_patience=2) == "held open"
    assert harmful_kinds.kind(moving, open_patience=2) == "in the cage for 1 s"


def test_a_branch_caught_at_the_close_is_told_from_one_that_slides_in_after_it():
    closed = _steps(["+x"] * 12 + ["close", "-x"], phase="placing", caught_from=12)
    slid = _steps(["+x"] * 12 + ["close", "-x", "-x"], phase="placing", entered=13, caught_from=13)
    assert harmful_kinds.kind(closed, open_patience=2) == "closed on it"
    assert harmful_kinds.kind(slid, open_patience=2) == "slid in after the close"
    assert harmful_kinds.kind(_steps(["+x"] * 5, entered=99), open_patience=2) == "no severe step"
