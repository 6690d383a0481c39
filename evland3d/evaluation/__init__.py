"""Evaluation: a scene suite with ground truth, ablations, a peer baseline and a sensitivity sweep.

``run_evaluation`` makes the jobs (:mod:`.suite`), runs them on an engine
(:mod:`.engines`: a local process pool or Dask) and writes the tables and
plots (:mod:`.report`). ``evland3d evaluate`` is its command line.
"""

from __future__ import annotations

import contextlib
import json
import platform
import time
from pathlib import Path

from evland3d.errors import OutputError
from evland3d.inputs import counted
from evland3d.outputs import EVALUATION_NAMES, RunFolder, write_atomic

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
    suite's), and an earlier run's summary files are removed. run.json is written first, with
    ``"complete": false``, and made ``"complete": true`` once every file is: a run stopped part-way
    (a full disk: ``"failed": "<file>: cannot write (No space left on device)"``, a kill) says so.
    """
    from evland3d.evaluation.suite import make_jobs

    out = Path(out)
    # the subsets run on the first N seeds: run.json records how many did (never more than were run)
    sensitivity_seeds, land_seeds = min(sensitivity_seeds, len(seeds)), min(land_seeds, len(seeds))
    specs = make_jobs(
        cases,
        seeds,
        n_frames=n_frames,
        sensitivity_seeds=sensitivity_seeds,
        land_seeds=land_seeds,
        overrides=list(overrides),
    )
    # locked for the run (a second evaluate into it is refused) and cleared of an earlier run's results;
    # its lock file shows the folder writable now, not after the whole suite has run
    folder = RunFolder(out, names=EVALUATION_NAMES)
    try:
        run = run_options(cases, seeds, n_frames, engine, jobs, sensitivity_seeds, land_seeds, overrides)
        return _run(folder.path, specs, scheduler, progress, run)
    finally:
        folder.close()


def run_options(cases, seeds, n_frames, engine, jobs, sensitivity_seeds, land_seeds, overrides) -> dict:
    """run.json's record of the options and the machine."""
    return {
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


def _run(out: Path, specs, scheduler: str | None, progress: bool, run: dict) -> list[dict]:
    """The suite's jobs on ``run["engine"]``, then its files into ``out`` (the run's locked folder)."""
    from evland3d.evaluation.engines import EvaluationInterrupted, run_dask, run_local
    from evland3d.evaluation.report import write_interrupted, write_report

    t0 = time.perf_counter()
    # written first, while the disk has room: a run stopped part-way (a full disk, a kill) leaves a
    # run.json that records its options and says it is not complete
    _write_run_json(out, {**run, "complete": False, "interrupted": False, "jobs_finished": 0, "jobs_total": len(specs)})
    try:
        if run["engine"] == "dask":
            rows = run_dask(specs, scheduler, run["jobs"], progress)
        else:
            rows = run_local(specs, run["jobs"], progress)
    except EvaluationInterrupted as exc:
        write_interrupted(exc.rows, out)
        done = {"interrupted": True, "stopped_by": exc.stop, "jobs_finished": exc.done, "jobs_total": exc.total}
        _write_run_json(out, {**run, "complete": False, **done, "wall_s": round(time.perf_counter() - t0, 1)})
        raise
    wall = time.perf_counter() - t0
    header = (
        f"Evaluation: {counted(len(run['cases']), 'case')} x {counted(len(run['seeds']), 'seed')}, "
        f"{counted(run['n_frames'], 'search frame')} "
        f"per run, engine {run['engine']}, {wall:.0f} s wall.\n"
    )
    done = {"interrupted": False, "jobs_finished": len(specs), "jobs_total": len(specs), "wall_s": round(wall, 1)}
    try:
        summary = write_report(rows, out, header)
    except OutputError as exc:  # a full disk: run.json names the file, or its first version stays
        with contextlib.suppress(OutputError):
            _write_run_json(out, {**run, "complete": False, "failed": str(exc), **done})
        raise
    _write_run_json(out, {**run, "complete": True, **done})
    return summary


def _write_run_json(out: Path, run: dict) -> None:
    write_atomic(out / "run.json", json.dumps(run, indent=1) + "\n")
