"""Evaluation: a scene suite with ground truth, ablations, a peer baseline and a sensitivity sweep.

``run_evaluation`` makes the jobs (:mod:`.suite`), runs them on an engine
(:mod:`.engines`: a local process pool or Dask) and writes the tables and
plots (:mod:`.report`). ``evland3d evaluate`` is its command line.
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
from pathlib import Path

from evland3d.errors import OutputError
from evland3d.outputs import make_folder, write_atomic

QUICK_CASES = ["warehouse", "transient"]


def run_evaluation(
    out: str | Path,
    cases: list[str],
    seeds: list[int],
    n_frames: int = 150,
    engine: str = "local",
    jobs: int = 2,
    scheduler: str | None = None,
    sensitivity_seeds: int = 3,
    land_seeds: int = 0,
    overrides: list[str] = (),
    progress: bool = True,
) -> list[dict]:
    """Run the suite and write results.csv, summary.{csv,md,png}, sensitivity.{csv,png}, run.json into ``out``.

    Stopped (Ctrl-C, SIGTERM, SIGHUP: ``engines.EvaluationInterrupted``), it writes what was computed
    before the exception goes on: results.csv of the jobs that had finished and run.json with
    ``"interrupted": true`` and the jobs finished of the total; no summary (it would read as the whole
    suite's), and an earlier run's summary files are removed.
    """
    from evland3d.evaluation.engines import EvaluationInterrupted, run_dask, run_local
    from evland3d.evaluation.report import write_interrupted, write_report
    from evland3d.evaluation.suite import make_jobs

    out = Path(out)
    specs = make_jobs(
        cases,
        seeds,
        n_frames=n_frames,
        sensitivity_seeds=sensitivity_seeds,
        land_seeds=land_seeds,
        overrides=list(overrides),
    )
    make_folder(out)
    try:
        with tempfile.TemporaryFile(dir=out):  # writable: said now, not after the whole suite has run
            pass
    except OSError as exc:
        raise OutputError(f"{out}: cannot write the results ({exc.strerror or exc.__class__.__name__})") from None
    run = {
        "cases": cases,
        "seeds": seeds,
        "n_frames": n_frames,
        "engine": engine,
        "jobs": jobs,
        "sensitivity_seeds": sensitivity_seeds,
        "land_seeds": land_seeds,
        "overrides": list(overrides),
        "machine": platform.platform(),
    }
    t0 = time.perf_counter()
    try:
        if engine == "dask":
            rows = run_dask(specs, scheduler, jobs, progress)
        else:
            rows = run_local(specs, jobs, progress)
    except EvaluationInterrupted as exc:
        write_interrupted(exc.rows, out)
        done = {"interrupted": True, "stopped_by": exc.stop, "jobs_finished": exc.done, "jobs_total": exc.total}
        _write_run_json(out, {**run, **done, "wall_s": round(time.perf_counter() - t0, 1)})
        raise
    wall = time.perf_counter() - t0
    header = (
        f"Evaluation: {len(cases)} cases x {len(seeds)} seeds, {n_frames} search frames per run, "
        f"engine {engine}, {wall:.0f} s wall.\n"
    )
    summary = write_report(rows, out, header)
    done = {"interrupted": False, "jobs_finished": len(specs), "jobs_total": len(specs)}
    _write_run_json(out, {**run, **done, "wall_s": round(wall, 1)})
    return summary


def _write_run_json(out: Path, run: dict) -> None:
    write_atomic(out / "run.json", json.dumps(run, indent=1) + "\n")
