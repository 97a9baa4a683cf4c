"""The local executor: supervised worker processes on this machine.

``workers`` warm processes (multiprocessing ``spawn``), each running one job at a time; the
rest wait in a FIFO queue. Each worker has its own pipe, so a worker that is killed or dies
(segfault, ``os._exit``, out of memory) breaks nothing but itself: the supervisor sees its
process sentinel, marks its job failed with the exit reason and starts a replacement. Cancel
and timeout kill the process (SIGTERM, then SIGKILL after a grace period) - a
ProcessPoolExecutor could do neither. A ``ProcessPoolExecutor`` is not used for that reason.
Killing never blocks the supervisor: it signals the process and escalates to SIGKILL from the
loop when the grace period has passed; the process sentinel reports the exit. A worker that
dies before it is ready (a broken install) is respawned with a growing delay, not in a loop.

All bookkeeping happens in one supervisor thread; API threads talk to it through a command
queue and a wake-up pipe, and it reports through ``on_event(job_id, kind, payload)`` (called
from the supervisor thread): kinds ``started``, ``samples``, ``change``, ``update_error``,
``end``.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

from .worker import worker_main

log = logging.getLogger("mpc_studio.jobs")

EventSink = Callable[[str, str, dict[str, Any]], None]
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _exit_reason(code: int | None) -> str:
    if code is None:
        return "the worker process disappeared"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (killed: out of memory, or by a user)" if -code == signal.SIGKILL else ""
        return f"the worker process died from {name}{hint}"
    return f"the worker process exited with code {code}"


@dataclass
class _Slot:
    process: Any
    conn: Connection
    pid: int | None = None
    ready: bool = False
    job: dict[str, Any] | None = None
    started: float = 0.0
    ending: str | None = None  # cancelled | timeout | interrupted: set when we kill it
    ended: bool = False
    kill_at: float | None = None  # SIGKILL deadline after a SIGTERM (monotonic)
    pending_updates: list[dict[str, Any]] = field(default_factory=list)


class LocalExecutor:
    """Executor protocol on local processes: submit, cancel, status, update, stop."""

    #: longest the supervisor sleeps without an event (deadlines shorten it)
    IDLE_WAIT_S = 1.0
    #: finished jobs whose status() is remembered (a long-lived server forgets older ones)
    KEEP_FINISHED = 10_000

    def __init__(
        self,
        workers: int,
        on_event: EventSink,
        *,
        job_timeout_s: float = 600.0,
        kill_grace_s: float = 1.0,
        target: Callable[[Connection], None] = worker_main,
    ) -> None:
        self.workers = workers
        self.on_event = on_event
        self.job_timeout_s = job_timeout_s
        self.kill_grace_s = kill_grace_s
        self._target = target  # the worker's entry point (tests substitute their own)
        self._respawn_at: list[float] = []  # replacements waiting out a crash-loop delay
        self._early_deaths = 0  # consecutive workers that died before they were ready
        self._ctx = mp.get_context("spawn")
        self._pending: deque[dict[str, Any]] = deque()
        self._slots: list[_Slot] = []
        self._cmds: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._wake_r, self._wake_w = self._ctx.Pipe(duplex=False)
        self._wake_lock = threading.Lock()
        self._lock = threading.Lock()  # guards _status and _finished (read by API threads)
        self._status: dict[str, str] = {}  # queued and running jobs, and the latest finished
        self._finished: deque[str] = deque()  # finished ids, oldest first, for forgetting them
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="mpc-studio-supervisor", daemon=True)

    # ------------------------------------------------------------------ API side
    def start(self) -> None:
        # one job per process is the parallelism: a worker's BLAS/OpenMP thread pool only
        # oversubscribes the cores (OpenBLAS doubles the CPU time of a run on small problems
        # and n workers contend for the cores). Spawned children inherit the environment; a
        # value the user set is kept.
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")
        for _ in range(self.workers):
            self._slots.append(self._spawn())
        self._thread.start()

    def submit(self, job: dict[str, Any]) -> None:
        with self._lock:
            self._status[job["id"]] = "queued"
        self._command("submit", job)

    def cancel(self, job_id: str) -> bool:
        """True if the job was queued or running (it will end as cancelled)."""
        with self._lock:
            known = self._status.get(job_id) in ("queued", "running")
        if known:
            self._command("cancel", job_id)
        return known

    def update(self, job_id: str, overrides: dict[str, Any]) -> bool:
        with self._lock:
            running = self._status.get(job_id) in ("queued", "running")
        if running:
            self._command("update", (job_id, overrides))
        return running

    def status(self, job_id: str) -> str | None:
        with self._lock:
            return self._status.get(job_id)

    def worker_pids(self) -> dict[str, int]:
        """job id -> pid of the process running it (for tests and diagnostics)."""
        return {s.job["id"]: s.pid for s in list(self._slots) if s.job is not None and s.pid is not None}

    def stop(self, timeout: float = 5.0) -> list[str]:
        """Kill every worker; returns the ids of jobs that were queued or running (the caller
        marks them interrupted)."""
        self._stopping = True
        self._command("stop", None)
        self._thread.join(timeout)
        with self._lock:
            left = [j for j, s in self._status.items() if s in ("queued", "running")]
        slots = list(self._slots)
        for s in slots:  # signal all first, then wait: stopping takes one grace period, not n
            self._signal(s)
        deadline = time.monotonic() + self.kill_grace_s
        for s in slots:
            s.process.join(max(0.0, deadline - time.monotonic()))
        for s in slots:
            if s.process.is_alive():
                s.process.kill()
                s.process.join(1.0)
            self._close(s)
        return left

    def _command(self, kind: str, arg: Any) -> None:
        self._cmds.put((kind, arg))
        with self._wake_lock:
            try:
                self._wake_w.send_bytes(b"w")
            except OSError:
                pass

    # ------------------------------------------------------------------ supervisor
    def _spawn(self) -> _Slot:
        parent, child = self._ctx.Pipe(duplex=True)
        p = self._ctx.Process(target=self._target, args=(child,), name="mpc-studio-worker", daemon=True)
        p.start()
        child.close()
        return _Slot(process=p, conn=parent)

    def _signal(self, slot: _Slot) -> None:
        """SIGTERM now, SIGKILL from the loop once the grace period is over (never blocks)."""
        if slot.kill_at is not None:
            return
        slot.kill_at = time.monotonic() + self.kill_grace_s
        try:
            slot.process.terminate()
        except (OSError, ValueError):  # already gone or closed
            pass

    def _close(self, slot: _Slot) -> None:
        try:
            slot.conn.close()
        except OSError:
            pass
        try:
            slot.process.close()
        except ValueError:  # still running (only when stop() gave up on it)
            pass

    def _emit(self, job_id: str, kind: str, payload: dict[str, Any]) -> None:
        try:
            self.on_event(job_id, kind, payload)
        except Exception:  # the sink must not take the supervisor down
            log.exception("event sink failed for %s %s", job_id, kind)

    def _finish(self, job_id: str, payload: dict[str, Any]) -> None:
        with self._lock:
            self._status[job_id] = payload["status"]
            self._finished.append(job_id)
            while len(self._finished) > self.KEEP_FINISHED:  # the store keeps the record
                self._status.pop(self._finished.popleft(), None)
        self._emit(job_id, "end", payload)

    def _loop(self) -> None:
        while True:
            self._handle_commands()
            if self._stopping:
                return
            self._assign()
            waitables: list[Any] = [self._wake_r]
            for s in self._slots:
                waitables += [s.conn, s.process.sentinel]
            try:
                ready = wait(waitables, timeout=self._wait_timeout())
            except OSError:
                ready = []
            if self._wake_r in ready:
                while self._wake_r.poll():
                    self._wake_r.recv_bytes()
            for s in list(self._slots):
                if s.conn in ready or s.process.sentinel in ready:
                    self._drain(s)
                if not s.process.is_alive():
                    self._drain(s)
                    self._on_exit(s)
            self._check_deadlines()

    def _wait_timeout(self) -> float:
        """Sleep until the next deadline (job timeout, SIGKILL escalation, respawn), at most
        IDLE_WAIT_S; messages, exits and commands wake the wait at once anyway."""
        now = time.monotonic()
        deadlines = [now + self.IDLE_WAIT_S, *self._respawn_at]
        for s in self._slots:
            if s.kill_at is not None:
                deadlines.append(s.kill_at)
            elif s.job is not None:
                deadlines.append(s.started + self.job_timeout_s)
        return max(0.0, min(deadlines) - now) + 0.001

    def _handle_commands(self) -> None:
        while True:
            try:
                kind, arg = self._cmds.get_nowait()
            except queue.Empty:
                return
            if kind == "submit":
                self._pending.append(arg)
            elif kind == "cancel":
                self._cancel(arg)
            elif kind == "update":
                job_id, overrides = arg
                for s in self._slots:
                    if s.job is not None and s.job["id"] == job_id:
                        self._send(s, ("update", overrides))
                        break
                else:
                    for job in self._pending:
                        if job["id"] == job_id:  # applied from its first step
                            job.setdefault("updates", []).append(overrides)
            elif kind == "stop":
                self._stopping = True

    def _cancel(self, job_id: str) -> None:
        for job in list(self._pending):
            if job["id"] == job_id:
                self._pending.remove(job)
                self._finish(job_id, {"status": "cancelled", "error": "cancelled while queued"})
                return
        for s in self._slots:
            if s.job is not None and s.job["id"] == job_id and s.ending is None:
                s.ending = "cancelled"
                self._signal(s)
                return

    def _send(self, s: _Slot, msg: Any) -> bool:
        try:
            s.conn.send(msg)
            return True
        except (OSError, ValueError):
            return False

    def _assign(self) -> None:
        for s in self._slots:
            if not self._pending:
                return
            if s.ready and s.job is None and s.process.is_alive():
                job = self._pending.popleft()
                s.job, s.started, s.ending, s.ended = job, time.monotonic(), None, False
                with self._lock:
                    self._status[job["id"]] = "running"
                if not self._send(s, ("job", job)):
                    continue  # its death is noticed by the loop
                for overrides in job.get("updates", []):
                    self._send(s, ("update", overrides))

    def _drain(self, s: _Slot) -> None:
        while True:
            try:
                if not s.conn.poll():
                    return
                msg = s.conn.recv()
            except (EOFError, OSError):
                return
            self._on_message(s, msg)

    def _on_message(self, s: _Slot, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "ready":
            s.ready, s.pid = True, int(msg[1])
            self._early_deaths = 0
            return
        job_id = msg[1]
        if s.job is None or s.job["id"] != job_id or s.ending is not None:
            return  # a late message of a job we already ended
        if kind == "started":
            self._emit(job_id, "started", msg[2])
        elif kind == "samples":
            self._emit(job_id, "samples", {**msg[2], "stored": bool(msg[3])})
        elif kind in ("change", "update_error"):
            self._emit(job_id, kind, msg[2])
        elif kind == "end":
            s.ended = True
            s.job = None
            self._finish(job_id, msg[2])

    def _on_exit(self, s: _Slot) -> None:
        code = s.process.exitcode
        if s.job is not None:
            job_id = s.job["id"]
            if s.ending is not None:
                reason = {"cancelled": "cancelled by request", "timeout": f"exceeded the job timeout of {self.job_timeout_s:g} s"}.get(
                    s.ending, s.ending
                )
                self._finish(job_id, {"status": s.ending, "error": reason})
            else:
                self._finish(job_id, {"status": "failed", "error": _exit_reason(code)})
                log.warning("worker %s running %s: %s; starting a replacement", s.pid, job_id, _exit_reason(code))
        elif s.ending is None and not self._stopping:
            log.warning("worker %s (%s) %s", s.pid, "idle" if s.ready else "starting", _exit_reason(code))
        self._close(s)
        self._slots.remove(s)
        if self._stopping:
            return
        if s.ready or s.ending is not None:
            self._slots.append(self._spawn())
            return
        # died before it was ready: the install or the machine is broken; back off
        self._early_deaths += 1
        delay = min(30.0, 0.5 * 2 ** (self._early_deaths - 1))
        self._respawn_at.append(time.monotonic() + delay)

    def _check_deadlines(self) -> None:
        now = time.monotonic()
        for s in self._slots:
            if s.kill_at is not None:
                if now >= s.kill_at and s.process.is_alive():
                    s.process.kill()  # the sentinel reports the exit
                    s.kill_at = now + 1.0  # and again if it is somehow still there then
            elif s.job is not None and s.ending is None and now - s.started > self.job_timeout_s:
                s.ending = "timeout"
                self._signal(s)
        due = [t for t in self._respawn_at if t <= now]
        if due:
            self._respawn_at = [t for t in self._respawn_at if t > now]
            self._slots += [self._spawn() for _ in due]
