"""Constrained MAP selection and the commit rule (docs/design.md step 6)."""

from __future__ import annotations

from evland3d.types import Candidate


def rank_candidates(cands: list[Candidate]) -> list[Candidate]:
    """Feasible first, then by belief, then by inscribed radius (for reporting)."""
    return sorted(cands, key=lambda c: (c.feasible, c.belief, c.radius_m), reverse=True)


def select_site(cands: list[Candidate], tau: float, enforce_feasibility: bool) -> tuple[Candidate | None, bool]:
    """The MAP region among the admissible ones, and whether it may be committed.

    Admissible: feasible (rho >= rho_min) when ``enforce_feasibility``, else any
    candidate. Returns (best, commit) with commit = best.belief >= tau.
    """
    pool = [c for c in cands if c.feasible or not enforce_feasibility]
    if not pool:
        return None, False
    best = max(pool, key=lambda c: (c.belief, c.radius_m))
    return best, best.belief >= tau
