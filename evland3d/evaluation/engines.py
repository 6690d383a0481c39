"""Where the suite's jobs run: a local process pool (default) or an existing Dask cluster.

Jobs are plain dicts and results plain lists of dicts, so any engine that can
pickle a function call runs them. Results come back sorted by (case, seed),
whatever order the jobs finished in, so every engine gives the same table.
"""

from __future__ import annotations

import logging
import re
import signal
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed

from evland3d.errors import ConfigError
from evland3d.evaluation.suite import run_job
from evland3d.signals import STOP_SIGNALS, stop_name

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc="evaluate", unit="job", disable=not enabled, leave=False)


def _sorted(results: list[list[dict]], jobs: list[dict]) -> list[dict]:
    order = {(j["case"], j["seed"]): i for i, j in enumerate(jobs)}
    flat = [r for rows in results for r in rows]
    return sorted(flat, key=lambda r: order[(r["case"], r["seed"])])


class EvaluationInterrupted(KeyboardInterrupt):
    """The suite stopped by Ctrl-C, SIGTERM or SIGHUP: the rows of the jobs that had finished.

    ``rows``: their results, sorted like a complete run's; ``done`` / ``total``: jobs finished / asked
    for; ``stop``: what stopped it ("SIGTERM", "Ctrl-C"). A ``KeyboardInterrupt``, so a caller that
    does not look at the rows still stops.
    """

    def __init__(self, rows: list[dict], done: int, total: int, stop: str):
        super().__init__(stop)
        self.rows, self.done, self.total, self.stop = rows, done, total, stop


def _interrupted(exc: KeyboardInterrupt, results: list[list[dict]], jobs: list[dict]) -> EvaluationInterrupted:
    return EvaluationInterrupted(_sorted(results, jobs), len(results), len(jobs), stop_name(exc))


def _worker_init() -> None:
    """A pool worker is stopped by its parent, never by a signal of its own.

    A forked worker inherits the parent's handlers: SIGTERM and SIGHUP would raise ``Terminated`` into
    the job, which a flight's own Ctrl-C path turns into a result, so the worker ran on. Here they kill
    the worker (the default), and SIGINT (Ctrl-C reaches the whole process group) is left to the parent,
    which terminates the pool.
    """
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: how long a terminated worker gets to exit before it is killed
WORKER_STOP_S = 2.0


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop the pool at once: queued jobs cancelled, running workers terminated (killed if they linger).

    ``shutdown(wait=True)`` (what leaving a ``with`` block does) first runs every queued job: an
    interrupted evaluation went on for tens of seconds, and its workers outlived it.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        proc.terminate()
    for proc in processes:
        proc.join(WORKER_STOP_S)
        if proc.is_alive():
            proc.kill()
            proc.join(WORKER_STOP_S)


def run_local(jobs: list[dict], n_workers: int = 2, progress: bool = True) -> list[dict]:
    """Run the jobs in a ``ProcessPoolExecutor`` of ``n_workers`` (1: in this process).

    Interrupted (Ctrl-C, SIGTERM, SIGHUP) or failing, the pool is terminated before the exception goes
    on: no worker outlives the run. An interrupt raises :class:`EvaluationInterrupted` with the results
    of the jobs that had finished (the job that was running is lost).
    """
    results: list[list[dict]] = []
    bar = _progress(len(jobs), progress)
    try:
        if n_workers <= 1:
            for j in jobs:
                results.append(run_job(j))
                bar.update()
        else:
            pool = ProcessPoolExecutor(n_workers, initializer=_worker_init)
            try:
                for fut in as_completed([pool.submit(run_job, j) for j in jobs]):
                    results.append(fut.result())
                    bar.update()
            except BaseException:
                _terminate(pool)
                raise
            pool.shutdown()
    except KeyboardInterrupt as exc:
        raise _interrupted(exc, results, jobs) from None
    finally:
        bar.close()
    return _sorted(results, jobs)


#: how long ``run_dask`` waits for the scheduler to answer, seconds (distributed's default: 30 s, then retries)
SCHEDULER_CONNECT_S = 10.0


def _connect(client_class, address: str):
    """A ``distributed.Client`` on ``address``; one ``ConfigError`` line if no Dask scheduler answers there.

    Not only ``OSError``: an address where something else answers (an HTTP proxy) made distributed
    read "HTTP/1.1" as a frame length and fail allocating 3 EiB (a ``MemoryError`` traceback); and
    distributed reads the handshake without a timeout, so a peer that accepts the connection and
    stays silent would hold the run for ever: the client is made in a thread given a deadline.
    """
    made: dict = {}

    def make() -> None:
        try:
            made["client"] = client_class(address, timeout=SCHEDULER_CONNECT_S)
        except BaseException as exc:
            made["error"] = exc

    thread = threading.Thread(target=make, name="evland3d-dask-connect", daemon=True)
    thread.start()
    thread.join(SCHEDULER_CONNECT_S + 1.0)
    if thread.is_alive():  # left behind (a daemon): the peer never answers
        raise ConfigError(
            f"--scheduler {address}: cannot reach the Dask scheduler "
            f"(no answer within {SCHEDULER_CONNECT_S:g} s: connected, but nothing answered the handshake)"
        )
    if "client" in made:
        return made["client"]
    try:
        raise made["error"]
    except OSError as exc:  # distributed's "Timed out trying to connect", the refusal as its cause
        refused = re.search(r"\[Errno \d+\] (.+)$", _first_line(exc.__cause__)) if exc.__cause__ else None
        why = f"no answer within {SCHEDULER_CONNECT_S:g} s" + (f": {refused.group(1)}" if refused else "")
        raise ConfigError(f"--scheduler {address}: cannot reach the Dask scheduler ({why})") from None
    except Exception as exc:  # what answered does not speak Dask's protocol
        log.debug("dask: connecting to %s", address, exc_info=True)
        raise ConfigError(
            f"--scheduler {address}: what answers there is not a Dask scheduler "
            f"(its reply is not Dask's protocol: {exc.__class__.__name__})"
        ) from None


def _first_line(exc: BaseException, limit: int = 160) -> str:
    text = (str(exc).strip().splitlines() or [exc.__class__.__name__])[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


def run_dask(jobs: list[dict], scheduler: str | None = None, n_workers: int = 2, progress: bool = True) -> list[dict]:
    """Run the jobs on the Dask scheduler at ``scheduler`` (e.g. ``tcp://10.0.0.5:8786``).

    Without an address, a ``LocalCluster`` of ``n_workers`` single-threaded worker
    processes is started on the loopback interface only and closed afterwards.
    A scheduler that does not answer within ``SCHEDULER_CONNECT_S``, or what answers is not one,
    is one ``ConfigError`` line naming the address.
    """
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError:
        raise ConfigError("--engine dask needs dask.distributed: pip install 'evland3d[dask]'") from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(
            n_workers=n_workers, threads_per_worker=1, processes=True, host=LOOPBACK, dashboard_address=None
        )
        address = cluster.scheduler_address
    else:
        address = scheduler
    try:
        client = _connect(Client, address)
    except BaseException:
        if cluster is not None:
            cluster.close()
        raise
    try:
        with client:
            log.info("dask: %d jobs on %s", len(jobs), address)
            futures = client.map(run_job, jobs, pure=False)
            bar = _progress(len(jobs), progress)
            results: list[list[dict]] = []
            try:
                for fut in dask_completed(futures):
                    results.append(fut.result())
                    bar.update()
            except KeyboardInterrupt as exc:  # the client's exit cancels what is left
                raise _interrupted(exc, results, jobs) from None
            finally:
                bar.close()
    except OSError as exc:
        raise ConfigError(f"--scheduler {address}: lost the Dask scheduler ({_first_line(exc)})") from None
    finally:
        if cluster is not None:
            cluster.close()
    return _sorted(results, jobs)
