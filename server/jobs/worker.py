"""The worker process: runs one job at a time and reports over its pipe.

A worker is spawned once (importing the numerical core and the store up front, which is the
slow part of a start), then waits for jobs on its pipe. A run job drives
``solvers.iter_closed_loop`` and sends the samples back in chunks (every ``chunk_interval_s``
or ``chunk_samples`` samples); when the job carries a ``store_url`` (the local executor) the
worker writes the run's start, each chunk and its end to the store before sending them (see
_Report; the last chunk and the end go in one transaction). A run job may carry the problem
object the server validated (``validated``), which the worker uses instead of validating the
problem's dict again. It applies ``update`` messages between steps (live retuning; it looks
for them at most every ``UPDATE_POLL_S``), and ends with one ``end`` message. An analysis job (``kind = "analysis"``, issue 7)
computes ``solvers.analysis.analyze(problem, analysis)`` and ends with one ``end`` message
carrying the result; it stores nothing itself (the service stores its start and end).
Cancellation is done by the supervisor killing
the process, so nothing here needs to be interruptible.

Messages to the supervisor: ("ready", pid), ("started", job_id, {info, versions, pid,
stored}), ("samples", job_id, [sample dicts], [creation wall times], stored), ("change",
job_id, {k, t, overrides, result}), ("update_error", job_id, {overrides, errors}), ("end",
job_id, {status, error, metrics, x_final, stored}); an analysis sends ("started", job_id,
{pid, stored: False}) and ("end", job_id, {status, result | error, stored: False}).
"""

from __future__ import annotations

import faulthandler
import functools
import gc
import os
import signal
import sys
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any


def worker_main(conn: Connection) -> None:
    """Entry point of a spawned worker process."""
    # Ctrl-C in the terminal of `mpc-studio serve` reaches the whole process group: the
    # server shuts down in order (and marks the runs interrupted), the workers must not die
    # first and fail them. A crash in native code prints the Python stack to the server log.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    faulthandler.enable()
    _PARENT[0] = os.getppid()
    import server.store  # noqa: F401  (import the store and the numerics before saying ready)
    import solvers  # noqa: F401

    _load_plugins(os.environ.get("MPC_STUDIO_WORKER_PLUGINS", ""))
    _versions()  # cached: read the package metadata once per worker, not per run
    # what the imports made lives as long as the process: keep it out of the cyclic garbage
    # collector, whose full passes over it (65 ms each) stalled the stream every few chunks
    gc.collect()
    gc.freeze()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg[0] == "stop":
            return
        if msg[0] == "job":
            _run_job(conn, msg[1])


#: how a worker makes a run's controller; worker plugins may wrap it
_DESIGN: list[Any] = []


def _load_plugins(names: str) -> None:
    """Worker plugins (MPC_STUDIO_WORKER_PLUGINS, comma-separated module names, set by the
    operator, never by a request): each module's ``wrap_design(design)`` returns the function
    that makes run controllers. The fault tests load tests/plugins/fault_plugin.py this way
    (a solver that hangs or segfaults); the package ships no plugin."""
    import importlib

    from solvers import design

    _DESIGN[:] = [design]
    for name in filter(None, (n.strip() for n in names.split(","))):
        module = importlib.import_module(name)
        _DESIGN[0] = module.wrap_design(_DESIGN[0])
        sys.stderr.write(f"mpc-studio worker {os.getpid()}: plugin {name} loaded\n")


@functools.cache
def _versions() -> dict[str, str]:
    from server.versions import versions

    return versions()


def _error_text(err: Exception) -> str:
    from server.store import FULL_MESSAGE, is_store_full
    from solvers import ProblemError

    if is_store_full(err):  # the samples stored before stay; say so without a traceback
        return f"{FULL_MESSAGE}: the run stopped; the samples stored before are kept"
    text = str(err) if isinstance(err, ProblemError) else f"{type(err).__name__}: {err}"
    tb = "" if isinstance(err, ProblemError) else "\n" + "".join(traceback.format_exc(limit=6))
    return (text + tb)[:4000]


def _run_analysis(conn: Connection, job: dict[str, Any]) -> None:
    job_id = job["id"]
    conn.send(
        (
            "started",
            job_id,
            {"info": {"analysis": job.get("analysis")}, "versions": _versions(), "pid": os.getpid(), "stored": False},
        )
    )
    try:
        from solvers import load_problem
        from solvers.analysis import analyze

        result = analyze(load_problem(job["problem"]), job["analysis"])
    except Exception as err:  # report, never die silently: the analysis is marked failed
        conn.send(("end", job_id, {"status": "failed", "error": _error_text(err), "stored": False}))
        return
    conn.send(("end", job_id, {"status": "succeeded", "result": result, "stored": False}))


def _run_export(conn: Connection, job: dict[str, Any]) -> None:
    """A C bundle of a run's controller: the zip's bytes in the end message."""
    job_id = job["id"]
    conn.send(("started", job_id, {"info": {"export": True}, "versions": _versions(), "pid": os.getpid(), "stored": False}))
    try:
        from solvers import load_problem
        from solvers.codegen import export

        data = export(load_problem(job["problem"]), job["trajectory"]).to_zip()
    except Exception as err:  # report, never die silently
        conn.send(("end", job_id, {"status": "failed", "error": _error_text(err), "stored": False}))
        return
    conn.send(("end", job_id, {"status": "succeeded", "zip": data, "stored": False}))


def _run_job(conn: Connection, job: dict[str, Any]) -> None:
    if job.get("kind") == "analysis":
        _run_analysis(conn, job)
        return
    if job.get("kind") == "export":
        _run_export(conn, job)
        return
    report = _Report(conn, job)
    try:
        if job.get("kind", "run") != "run":
            raise ValueError(f"unknown job kind {job.get('kind')!r}")
        _run_closed_loop(conn, job, report)
    except Exception as err:  # report, never die silently: the run is marked failed
        report.end({"status": "failed", "error": _error_text(err)})


_PARENT = [os.getppid()]  # the server; set again in worker_main
_STORES: dict[str, Any] = {}  # store URL -> Store, one engine per worker process


def _store(url: str) -> Any:
    if url not in _STORES:
        from server.store import Store

        _STORES[url] = Store(url)
    return _STORES[url]


class _Report:
    """What a run tells the supervisor. With a ``store_url`` (the local executor) the worker
    also writes the run's progress to the store itself, each piece before it is sent: its
    start (info, versions), every sample chunk and its end. The API process then only
    forwards them to the stream subscribers (a chunk is always stored before anyone is sent
    it), and the store work runs in parallel in the workers, off the API's interpreter lock.
    Each message says whether it was stored; the service stores what was not. A worker whose
    server has died (its parent changed) exits instead of writing to a store that moved on."""

    def __init__(self, conn: Connection, job: dict[str, Any]) -> None:
        self.conn, self.job_id = conn, job["id"]
        self.store = None
        url = job.get("store_url")
        if url:
            try:
                self.store = _store(url)
            except Exception as err:  # the service stores everything instead
                sys.stderr.write(f"mpc-studio worker: cannot open the store ({type(err).__name__}: {err})\n")

    def _orphaned(self) -> None:
        if os.getppid() != _PARENT[0]:
            os._exit(3)

    def started(self, info: dict[str, Any], versions: dict[str, str]) -> None:
        stored = False
        if self.store is not None:
            self._orphaned()
            self.store.mark_started(self.job_id, info={**info, "worker_pid": os.getpid()}, versions=versions)
            stored = True
        self.conn.send(
            ("started", self.job_id, {"info": info, "versions": versions, "pid": os.getpid(), "stored": stored})
        )

    @staticmethod
    def _encode(chunk: list[Any], created: list[float]) -> dict[str, Any]:
        """A chunk's message: the samples encoded once (server.store.codec), which the API
        decodes only when someone follows the run."""
        from server.store import codec

        k_first, k_last = int(chunk[0].k), int(chunk[-1].k)
        return {"encoded": codec.encode_samples(chunk), "k_first": k_first, "k_last": k_last, "created_at": created}

    def samples(self, chunk: list[Any], created: list[float], msg: dict[str, Any] | None = None) -> None:
        """One chunk of samples: stored, then sent."""
        msg = msg or self._encode(chunk, created)
        if self.store is not None:
            self._orphaned()
            self.store.append_encoded(self.job_id, msg["k_first"], msg["k_last"], msg["encoded"])
        self.conn.send(("samples", self.job_id, msg, self.store is not None))

    def _store_end(self, payload: dict[str, Any], chunk: dict[str, Any] | None = None) -> bool:
        """The ending (and ``chunk``, a last chunk's message, in the same transaction); False
        if the run had already ended (the stored ending stands)."""
        assert self.store is not None
        self._orphaned()
        return bool(
            self.store.finish_run(
                self.job_id,
                payload["status"],
                error=payload.get("error"),
                metrics=payload.get("metrics"),
                x_final=payload.get("x_final"),
                chunk=None if chunk is None else (chunk["k_first"], chunk["k_last"], chunk["encoded"]),
            )
        )

    def finish(self, chunk: list[Any], created: list[float], payload: dict[str, Any]) -> None:
        """The last chunk (possibly empty) and the end: stored in one transaction (a short
        batch member then costs the store two, its start and this), sent as two messages.
        If that write fails, the chunk and the end are stored as ``samples`` and ``end``
        store them, so a full store fails the run as it does there."""
        msg = self._encode(chunk, created) if chunk else None
        if self.store is None or msg is None:
            if msg is not None:
                self.samples(chunk, created, msg)
            self.end(payload)
            return
        try:
            stored = self._store_end(payload, msg)
        except Exception:  # e.g. the store is full: the separate writes say what went wrong
            self.samples(chunk, created, msg)
            self.end(payload)
            return
        self.conn.send(("samples", self.job_id, msg, True))
        self.conn.send(("end", self.job_id, {**payload, "stored": stored}))

    def end(self, payload: dict[str, Any]) -> None:
        stored = False
        if self.store is not None:
            try:
                stored = self._store_end(payload)
            except Exception:  # e.g. metrics the store cannot serialize: the service decides
                stored = False
        self.conn.send(("end", self.job_id, {**payload, "stored": stored}))


#: how long a paced run sleeps between looks for live updates
PACE_SLICE_S = 0.02
#: the least time between two looks for live updates in the step loop: a look is a system
#: call, which at every step of a fast run took 3 % of the worker's time
UPDATE_POLL_S = 0.005


def _run_closed_loop(conn: Connection, job: dict[str, Any], report: _Report) -> None:
    from solvers import Trajectory, design, load_problem, metrics
    from solvers.simulate import iter_closed_loop

    job_id = job["id"]
    interval = float(job.get("chunk_interval_s", 0.02))
    max_chunk = int(job.get("chunk_samples", 100))
    pace = job.get("pace")  # simulated seconds per wall-clock second, or None: as fast as it goes
    # the problem object the server validated (see service.job), else validated here
    problem = job.get("validated") or load_problem(job["problem"])
    ctrl = (_DESIGN[0] if _DESIGN else design)(problem)
    loop = iter_closed_loop(problem, controller=ctrl)
    info = {
        "names": loop.names,
        "units": loop.units,
        "ts": loop.ts,
        "mode": "ocp" if loop.mode == "ocp" else "closed_loop",
        "steps": loop.n_steps,
    }
    if pace:
        info["pace"] = float(pace)
    admit = getattr(conn, "admit", None)  # a Ray task queued on its actor (ray_backend._RayConn)
    if admit is not None and not admit():
        conn.send(("end", job_id, {"status": "cancelled", "error": "cancelled while queued", "stored": False}))
        return
    report.started(info, _versions())
    samples: list[Any] = []
    buf: list[Any] = []  # the samples not yet sent
    created: list[float] = []
    last_send = t0 = time.monotonic()
    k = 0
    next_look = 0.0

    def take_updates() -> None:  # live retuning between steps
        nonlocal next_look
        next_look = time.monotonic() + UPDATE_POLL_S
        while conn.poll():
            msg = conn.recv()
            if msg[0] == "update":
                _apply_update(conn, job_id, ctrl, msg[1], k, k * loop.ts)

    while True:
        if time.monotonic() >= next_look:
            take_updates()
        if pace and k:  # the k-th step starts at k ts / pace of wall time; updates still arrive
            while (wait := t0 + k * loop.ts / pace - time.monotonic()) > 0:
                time.sleep(min(wait, PACE_SLICE_S))
                take_updates()
        try:
            s = next(loop)
        except StopIteration:
            break
        samples.append(s)
        buf.append(s)
        created.append(time.time())
        k += 1
        now = time.monotonic()
        if len(buf) >= max_chunk or now - last_send >= interval:
            report.samples(buf, created)
            buf, created, last_send = [], [], now
    assert loop.x_final is not None
    try:
        traj = Trajectory.from_samples(samples, loop.x_final, loop.names, loop.units, ts=loop.ts)
        traj.mode = info["mode"]
        m = metrics(traj, problem)
    except Exception:  # the run fails, its samples are kept
        if buf:
            report.samples(buf, created)
        raise
    report.finish(buf, created, {"status": "succeeded", "metrics": m, "x_final": [float(v) for v in loop.x_final]})


def _apply_update(conn: Connection, job_id: str, ctrl: Any, overrides: dict[str, Any], k: int, t: float) -> None:
    from solvers import ProblemError

    try:
        result = ctrl.update(overrides)
    except ProblemError as err:
        conn.send(("update_error", job_id, {"overrides": overrides, "errors": err.as_list(), "k": k}))
        return
    conn.send(("change", job_id, {"k": k, "t": t, "overrides": overrides, "result": result}))
