"""The Ray executor: runs and batch members as Ray tasks on an existing cluster.

``MPC_STUDIO_EXECUTOR=ray`` with ``MPC_STUDIO_RAY_ADDRESS`` = the cluster's GCS address
(``host:port``, as ``ray.init(address=...)`` takes it) or ``auto``. Jobs run on a pool of
``_Runner`` actors, one per CPU of the cluster (grown when nodes join): warm worker processes that import the numerics
once (a fresh Ray worker spends seconds importing CasADi and the solvers, and Ray ends workers
that stay idle for 10 s), as the local executor keeps warm processes. Each job is one actor
task (``_Runner.run``) running the local worker's own job code (server.jobs.worker._run_job)
with a connection object whose ``send`` puts the worker's messages into an ``_Outbox`` actor
(the last ones come back with the task's return value) and whose ``poll``/``recv`` read live
updates from a ``_Mailbox`` actor (checked at most every ``POLL_S``, not at every controller
step). When the Ray workers can reach the database
(``settings.ray_store``: a PostgreSQL URL, or the SQLite file of a cluster on this machine)
the job carries the ``store_url`` and they store each run's start, chunks and end themselves,
as local workers do; otherwise the service stores what it receives. A task batches its
messages (see _RayConn): a short batch member makes no outbox call. Each busy actor also
holds one job queued behind its running one, so that it starts the next job without waiting
for the supervisor; such a job claims itself in the mailbox during its controller's design,
and until then the supervisor may revoke it (a cancel, or an idle actor that takes it over:
a revoked job ends before it stores anything); it goes back to the queue's front if its
actor is killed or lost. A task does not wait for its outbox calls: the supervisor keeps a
queued job's early messages until it takes the slot, and waits up to ``END_GRACE_S`` for
messages that a returned task put before its end.

One supervisor thread in the API process makes every Ray call (``ray.init``, task
submission, ``ray.wait``, the outbox reads, ``ray.cancel``); the API threads only put
commands on a queue and read a status dict, so the API never blocks on Ray. Jobs submitted
before the connection is up wait in that queue.

Faults: cancel and the job timeout kill the job's actor (``ray.kill``) and start a replacement;
the job ends ``cancelled`` / ``timeout``. A job whose actor dies (its process killed, out of
memory, its node lost) is retried once on a replacement actor; the retry sends its samples
again from k = 0, and the supervisor forwards only samples beyond the largest k it has
forwarded (the store drops repeated k as well). A second loss ends the job ``failed`` with
Ray's reason. If the cluster itself cannot be reached, every job fails saying so.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from .local import EventSink

log = logging.getLogger("mpc_studio.jobs.ray")

#: how often a task looks for live updates in its mailbox (seconds)
POLL_S = 0.1
#: the supervisor's wait between outbox reads when nothing happened (seconds)
IDLE_S = 0.02
#: how long one outbox read waits for a first message (the supervisor's idle tick)
TAKE_WAIT_S = 0.05
#: how long the idle supervisor sleeps between looks when no command wakes it
IDLE_WAIT_S = 0.5
#: how often the pool follows the cluster's CPU count (nodes that join later)
RESIZE_S = 5.0
#: how long a job may wait for its actor to come up before the job timeout starts counting
STARTUP_S = 120.0
#: how many started jobs the mailbox remembers (a revoke only ever asks about a job queued
#: moments ago)
CLAIMS_KEPT = 10_000
#: how long after its task returned a job's end message may still be on its way to the
#: supervisor (a task does not wait for its last outbox call: 1.4 ms a job)
END_GRACE_S = 10.0


class _RayConn:
    """The worker's pipe, inside a Ray task: messages to the outbox, updates from the mailbox.

    Every actor call costs CPU in the task, the actor and the supervisor, on the cores the
    runs need, so messages are sent in batches: ``started`` waits for the first chunk of
    samples (or, through the flusher, the chunk interval), a chunk goes out when the job's
    chunk interval has passed since the last put, ``change`` and ``update_error`` go at
    once, and the end and whatever is still unsent go back with the task's return value
    (``unsent``): a short batch member makes no outbox call. Updates queued before the job
    started come with the job (applied before its first step); the mailbox is read at most
    every ``poll_s`` (``POLL_S``, or the chunk interval of a batch member) and never waited
    for, the first time ``poll_s`` after the start."""

    def __init__(self, job: dict[str, Any], outbox: Any, mailbox: Any) -> None:
        self.job_id, self.outbox, self.mailbox = job["id"], outbox, mailbox
        self.attempt = int(job.get("attempt", 1))
        self.flush_s = float(job.get("chunk_interval_s", 0.02))
        self.seq = 0  # the threaded outbox may run one caller's puts out of order: number them
        self._out: list[Any] = []  # tagged messages not yet put
        self._lock = threading.Lock()  # send and the flusher
        self._started_at: float | None = None  # when a started message began to wait
        self._done = False
        self._last_put = time.monotonic()
        self._inbox: deque[Any] = deque(("update", o) for o in job.get("updates", ()))
        # batch members (chunk interval 0.5 s) look for updates as often as they send samples
        self.poll_s = max(POLL_S, self.flush_s)
        self._next_check = time.monotonic() + self.poll_s
        self._take: Any = None  # the mailbox read in flight
        self.admission: Any = None  # a queued job's first mailbox read (see admit)

    def send(self, msg: Any) -> None:
        with self._lock:
            self._out.append((self.attempt, self.seq, msg))
            self.seq += 1
            now = time.monotonic()
            if msg[0] == "end":  # goes back with the task's return value (see unsent)
                return
            if msg[0] == "started":
                # sent with the first chunk, or by the flusher after flush_s if none comes (a
                # first step that hangs must still show the job running, for its timeout)
                self._started_at = now
                _Flusher.watch(self)
                return
            if msg[0] == "samples" and now - self._last_put < self.flush_s:
                return
            self._put(now)

    def _put(self, now: float) -> None:
        self.outbox.put.remote(self._out)  # not waited for: the supervisor waits for the end
        self._out, self._last_put, self._started_at = [], now, None

    def flush_stale(self, now: float) -> bool:
        """Put a ``started`` that has waited ``flush_s`` for company; True when done with."""
        with self._lock:
            if self._started_at is None or self._done:
                return True
            if now - self._started_at < self.flush_s:
                return False
            if self._out and self._out[-1][2][0] != "end":
                self._put(now)
            self._started_at = None
            return True

    def unsent(self) -> list[Any]:
        """The messages not put yet (the end among them): the task returns them."""
        with self._lock:
            self._done = True
            out, self._out = self._out, []
            return out

    def admit(self) -> bool:
        """False if the job was cancelled while it was queued on the actor (the worker then
        ends it before it stores anything); updates sent meanwhile are applied from its first
        step. Asked after the controller's design, so the read has had that long to come."""
        if self.admission is None:
            return True
        import ray

        (ok, box), self.admission = ray.get(self.admission), None
        if not ok:  # revoked: cancelled, or moved to an actor that was idle
            return False
        self._inbox.extend(("update", o) for o in box)
        return True

    def poll(self) -> bool:
        """Never waits: a mailbox read is issued every ``POLL_S`` and its answer taken when it
        is there (a waiting read cost the task a round trip, 1.5 ms, every ``POLL_S``). Updates
        whose read comes back after the run's last step are dropped, as a local worker drops
        an update that reaches it after its job."""
        if self._inbox:
            return True
        import ray

        if self._take is not None:
            ready, _ = ray.wait([self._take], timeout=0)
            if ready:
                box, self._take = ray.get(self._take), None
                self._inbox.extend(("update", o) for o in box)
        elif time.monotonic() >= self._next_check:
            self._next_check = time.monotonic() + self.poll_s
            self._take = self.mailbox.take.remote(self.job_id)
        return bool(self._inbox)

    def recv(self) -> Any:
        return self._inbox.popleft()


class _Flusher:
    """One thread per actor process that puts a task's buffered ``started`` once it has waited
    the job's chunk interval (a thread per job cost 1 ms of each short job)."""

    _conns: list[_RayConn] = []
    _lock = threading.Lock()
    _thread: threading.Thread | None = None

    @classmethod
    def watch(cls, conn: _RayConn) -> None:
        with cls._lock:
            cls._conns.append(conn)
            if cls._thread is None:
                cls._thread = threading.Thread(target=cls._loop, name="mpc-studio-flusher", daemon=True)
                cls._thread.start()

    @classmethod
    def _loop(cls) -> None:
        while True:
            time.sleep(0.05)
            now = time.monotonic()
            with cls._lock:
                conns = list(cls._conns)
            done = [c for c in conns if c.flush_stale(now)]
            if done:
                with cls._lock:
                    cls._conns = [c for c in cls._conns if c not in done]


class _Runner:
    """Actor: a warm worker process; ``run`` is one job (the local worker's job code)."""

    def __init__(self) -> None:
        import server.store  # noqa: F401  (the slow imports, once per process)
        import solvers  # noqa: F401

        from .worker import _versions

        _versions()

    def pid(self) -> int:
        import os

        return os.getpid()

    def run(self, job: dict[str, Any], outbox: Any, mailbox: Any) -> tuple[int, list[Any]]:
        """One job; returns the process id and the job's last messages (its end among them),
        which need no outbox call (a short batch member makes none)."""
        import os

        from .worker import _run_job

        conn = _RayConn(job, outbox, mailbox)
        if job.get("ahead"):  # queued behind another job: revoked or retuned meanwhile?
            conn.admission = mailbox.claim.remote(job["id"])  # read while the controller is designed
        _run_job(conn, job)  # type: ignore[arg-type]
        return os.getpid(), conn.unsent()


class _Outbox:
    """Actor (threaded): the messages of every task, in arrival order; ``take`` waits up to
    ``timeout`` for the first one, so the supervisor's read loop does not spin."""

    def __init__(self) -> None:
        self.msgs: list[Any] = []
        self.cv = threading.Condition()

    def put(self, msgs: list[Any]) -> None:
        with self.cv:
            self.msgs.extend(msgs)
            self.cv.notify_all()

    def take(self, timeout: float = 0.0) -> list[Any]:
        with self.cv:
            if not self.msgs and timeout > 0:
                self.cv.wait(timeout)
            out, self.msgs = self.msgs, []
        return out


class _Mailbox:
    """Actor: live updates per job, taken by the job's task; and the claims of jobs queued on
    an actor. Such a job claims itself when it starts, and the supervisor may revoke it
    before that (a cancel, or a move to an idle actor). The actor runs one call at a time, so
    exactly one of the two wins, and a revoked job never runs."""

    def __init__(self) -> None:
        self.boxes: dict[str, list[Any]] = {}
        self.claimed: deque[str] = deque()
        self.claimed_set: set[str] = set()
        self.revoked: set[str] = set()

    def claim(self, job_id: str) -> tuple[bool, list[Any]]:
        """(False, []) if revoked; else (True, the job's updates so far)."""
        if job_id in self.revoked:
            self.revoked.discard(job_id)
            return False, []
        self.claimed.append(job_id)
        self.claimed_set.add(job_id)
        while len(self.claimed) > CLAIMS_KEPT:
            self.claimed_set.discard(self.claimed.popleft())
        return True, self.boxes.pop(job_id, [])

    def revoke(self, job_id: str) -> tuple[bool, list[Any]]:
        """(True, the job's updates) if it had not claimed itself yet; it then never runs."""
        if job_id in self.claimed_set:
            return False, []
        self.revoked.add(job_id)
        return True, self.boxes.pop(job_id, [])

    def put(self, job_id: str, overrides: dict[str, Any]) -> None:
        self.boxes.setdefault(job_id, []).append(overrides)

    def take(self, job_id: str) -> list[Any]:
        return self.boxes.pop(job_id, [])


@dataclass
class _Slot:
    actor: Any
    job: dict[str, Any] | None = None
    ref: Any = None  # the ObjectRef of the running job's actor task
    started: float = 0.0  # when it was assigned (monotonic)
    running_since: float | None = None  # when its "started" message came (monotonic)
    ending: str | None = None  # cancelled | timeout: set when we kill the actor
    next_seq: int = 0  # the running attempt's next message
    reorder: dict[int, Any] = field(default_factory=dict)  # its messages that came early
    ahead: dict[str, Any] | None = None  # the job queued on the actor behind this one
    ahead_ref: Any = None
    ahead_msgs: list[Any] = field(default_factory=list)  # its messages before it took the slot
    ahead_claimed: bool = False  # a revoke found it started (its slot comes with the end before)
    returned: float | None = None  # when the running job's task was seen done, its end not yet


class RayExecutor:
    """Executor protocol on a Ray cluster: submit, cancel, status, update, stop."""

    KEEP_FINISHED = 10_000
    #: attempts per job: the first and one retry after a lost actor
    ATTEMPTS = 2

    def __init__(
        self, address: str, on_event: EventSink, *, job_timeout_s: float = 600.0, pool_size: int | None = None
    ) -> None:
        self.address = address
        self.on_event = on_event
        self.job_timeout_s = job_timeout_s
        self.pool_size = pool_size
        self._cmds: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._lock = threading.Lock()
        self._status: dict[str, str] = {}
        self._finished: deque[str] = deque()
        self._stopping = threading.Event()
        self._wake = threading.Event()  # a command arrived (the idle supervisor sleeps on it)
        self._thread = threading.Thread(target=self._loop, name="mpc-studio-ray-supervisor", daemon=True)
        # supervisor-only state
        self._pending: deque[dict[str, Any]] = deque()
        self._slots: list[_Slot] = []
        self._attempts: dict[str, int] = {}
        self._cancel_on_start: set[str] = set()  # cancelled while it took over from the job before
        self._max_k: dict[str, int] = {}
        self.connected = threading.Event()
        self.error: str | None = None

    # ------------------------------------------------------------------ API side
    def start(self) -> None:
        self._thread.start()

    def submit(self, job: dict[str, Any]) -> None:
        with self._lock:
            self._status[job["id"]] = "queued"
        self._cmds.put(("submit", job))
        self._wake.set()

    def cancel(self, job_id: str) -> bool:
        with self._lock:
            known = self._status.get(job_id) in ("queued", "running")
        if known:
            self._cmds.put(("cancel", job_id))
            self._wake.set()
        return known

    def update(self, job_id: str, overrides: dict[str, Any]) -> bool:
        with self._lock:
            running = self._status.get(job_id) in ("queued", "running")
        if running:
            self._cmds.put(("update", (job_id, overrides)))
            self._wake.set()
        return running

    def status(self, job_id: str) -> str | None:
        with self._lock:
            return self._status.get(job_id)

    def stop(self, timeout: float = 5.0) -> list[str]:
        """Kill every actor; returns the ids of jobs that were queued or running."""
        self._stopping.set()
        self._cmds.put(("stop", None))
        self._wake.set()
        self._thread.join(timeout)
        with self._lock:
            return [j for j, s in self._status.items() if s in ("queued", "running")]

    # ------------------------------------------------------------------ supervisor
    def _emit(self, job_id: str, kind: str, payload: dict[str, Any]) -> None:
        try:
            self.on_event(job_id, kind, payload)
        except Exception:
            log.exception("event sink failed for %s %s", job_id, kind)

    def _finish(self, job_id: str, payload: dict[str, Any]) -> None:
        self._attempts.pop(job_id, None)
        self._max_k.pop(job_id, None)
        with self._lock:
            if self._status.get(job_id) not in ("queued", "running"):
                return  # already ended
            self._status[job_id] = payload["status"]
            self._finished.append(job_id)
            while len(self._finished) > self.KEEP_FINISHED:
                self._status.pop(self._finished.popleft(), None)
        self._emit(job_id, "end", payload)

    def _new_actor(self) -> Any:
        return self._runner.options(num_cpus=1, max_restarts=0, max_task_retries=0).remote()

    def _connect(self) -> None:
        import ray

        ray.init(address=self.address or "auto", ignore_reinit_error=True, log_to_driver=False, namespace="mpc-studio")
        self._ray = ray
        # threaded (max_concurrency): puts go on while a take waits; one supervisor take at a time
        # and one caller's puts in order keep the messages ordered
        self._outbox: Any = ray.remote(_Outbox).options(num_cpus=0, max_concurrency=8).remote()
        self._mailbox: Any = ray.remote(num_cpus=0)(_Mailbox).remote()
        self._runner = ray.remote(_Runner)
        n = self.pool_size or max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._slots = [_Slot(actor=self._new_actor()) for _ in range(n)]

    def _loop(self) -> None:
        try:
            self._connect()
        except Exception as err:  # the cluster is not there: every job fails, saying so
            self.error = f"cannot connect to the Ray cluster at {self.address!r}: {type(err).__name__}: {err}"
            log.error("%s", self.error)
            self.connected.set()
            while not self._stopping.is_set():
                try:
                    kind, arg = self._cmds.get(timeout=0.5)
                except queue.Empty:
                    continue
                if kind == "submit":
                    self._finish(arg["id"], {"status": "failed", "error": self.error})
                elif kind == "cancel":
                    self._finish(arg, {"status": "cancelled", "error": "cancelled while queued"})
            return
        self.connected.set()
        self._take = self._outbox.take.remote(TAKE_WAIT_S)
        next_resize = time.monotonic() + RESIZE_S
        while True:
            busy = self._handle_commands()
            if self._stopping.is_set():
                break
            if self.pool_size is None and time.monotonic() >= next_resize:
                next_resize = time.monotonic() + RESIZE_S
                self._grow()
            self._assign()
            if not busy and not self._pending and all(s.job is None for s in self._slots):
                # nothing queued or running: sleep until a command comes (or the resize tick),
                # instead of polling Ray 50 times a second
                self._wake.wait(IDLE_WAIT_S)
                self._wake.clear()
                continue
            if not busy:  # wait for a message or a task's return, whichever comes first
                refs = [s.ref for s in self._slots if s.ref is not None and s.returned is None]
                self._ray.wait([self._take, *refs], num_returns=1, timeout=IDLE_S)
            self._drain(0.0)
            self._check_slots()
        for s in self._slots:
            try:
                self._ray.kill(s.actor)
            except Exception:
                pass

    def _grow(self) -> None:
        """Nodes that joined since: one more actor per new CPU (the pool never shrinks; a lost
        node's actors die and are replaced, and Ray queues them until there is room)."""
        try:
            n = int(self._ray.cluster_resources().get("CPU", 0))
        except Exception:
            return
        for _ in range(n - len(self._slots)):
            self._slots.append(_Slot(actor=self._new_actor()))

    def _drain(self, timeout: float | None) -> None:
        """Process the outstanding outbox read if it is back within ``timeout`` (None: wait for
        it), and issue the next one: one read in flight at a time keeps the messages in order."""
        if timeout is not None:
            ready, _ = self._ray.wait([self._take], timeout=timeout)
            if not ready:
                return
        msgs = self._ray.get(self._take)
        self._take = self._outbox.take.remote(TAKE_WAIT_S)
        for msg in msgs:
            self._on_message(msg)

    def _slot_of(self, job_id: str) -> _Slot | None:
        for s in self._slots:
            if s.job is not None and s.job["id"] == job_id:
                return s
        return None

    def _ahead_of(self, job_id: str) -> _Slot | None:
        for s in self._slots:
            if s.ahead is not None and s.ahead["id"] == job_id:
                return s
        return None

    def _handle_commands(self) -> bool:
        busy = False
        while True:
            try:
                kind, arg = self._cmds.get_nowait()
            except queue.Empty:
                return busy
            busy = True
            if kind == "submit":
                job = dict(arg)  # with a store_url when the workers can reach the database
                self._max_k[job["id"]] = -1
                self._pending.append(job)
            elif kind == "cancel":
                slot = self._slot_of(arg)
                behind = self._ahead_of(arg)
                if behind is not None:  # queued on an actor: revoked, or stopped once it has the slot
                    if self._revoke(behind) is not None:
                        self._finish(arg, {"status": "cancelled", "error": "cancelled while queued"})
                    else:
                        self._cancel_on_start.add(arg)
                        self._finish(arg, {"status": "cancelled", "error": "cancelled by request"})
                elif slot is None:
                    for job in list(self._pending):
                        if job["id"] == arg:
                            self._pending.remove(job)
                    self._finish(arg, {"status": "cancelled", "error": "cancelled while queued"})
                elif slot.ending is None and slot.returned is None:  # (returned: its end is coming)
                    slot.ending = "cancelled"
                    self._ray.kill(slot.actor)
            elif kind == "update":
                job_id, overrides = arg
                if self._slot_of(job_id) is not None or self._ahead_of(job_id) is not None:
                    self._mailbox.put.remote(job_id, overrides)
                else:
                    for job in self._pending:
                        if job["id"] == job_id:  # applied from its first step
                            job.setdefault("updates", []).append(overrides)
            elif kind == "stop":
                self._stopping.set()

    def _take_pending(self) -> dict[str, Any]:
        job = self._pending.popleft()
        self._attempts[job["id"]] = job["attempt"] = self._attempts.get(job["id"], 0) + 1
        return job

    def _assign(self) -> None:
        """Idle actors get a job; then each busy actor gets one more queued behind its running
        job (Ray runs an actor's tasks in order), so that an actor starts its next job as soon
        as one ends instead of idling through the round trip of the end message to this loop
        and the next submission (7 ms a job on 2 CPUs). A job queued that way claims itself in
        the mailbox when it starts; until then it can be revoked: for a cancel, or for an actor
        that is idle while the job waits behind a long one."""
        for s in self._slots:
            if not self._pending:
                break
            if s.job is None:
                self._start(s, self._take_pending())
        for s in self._slots:
            if not self._pending:
                break
            if s.job is not None and s.ahead is None and s.ending is None:
                job = {**self._take_pending(), "ahead": True}
                s.ahead, s.ahead_ref = job, s.actor.run.remote(job, self._outbox, self._mailbox)
        if self._pending:
            return
        # an idle actor takes a job queued behind a running one elsewhere (which may be long)
        for idle in [s for s in self._slots if s.job is None]:
            donor = next((s for s in self._slots if s.ahead is not None and not s.ahead_claimed), None)
            if donor is None:
                return
            moved = self._revoke(donor)
            if moved is not None:
                self._attempts[moved["id"]] = moved["attempt"] = self._attempts.get(moved["id"], 0) + 1
                self._start(idle, moved)

    def _revoke(self, s: _Slot) -> dict[str, Any] | None:
        """Take back the job queued on ``s``'s actor if it has not started (a blocking mailbox
        call, in this thread only): the job, its updates added, with its attempt not counted;
        None if it has started (it takes the slot when the end before it comes)."""
        assert s.ahead is not None
        try:
            ok, updates = self._ray.get(self._mailbox.revoke.remote(s.ahead["id"]), timeout=10)
        except Exception:
            ok, updates = False, []
        if not ok:
            s.ahead_claimed = True
            return None
        job = {k: v for k, v in s.ahead.items() if k != "ahead"}
        job["updates"] = [*job.get("updates", []), *updates]
        self._attempts[job["id"]] = self._attempts.get(job["id"], 1) - 1
        s.ahead, s.ahead_ref, s.ahead_msgs = None, None, []
        return job

    def _start(self, s: _Slot, job: dict[str, Any], ref: Any = None) -> None:
        s.job, s.started, s.running_since, s.ending, s.returned = job, time.monotonic(), None, None, None
        s.next_seq, s.reorder = 0, {}
        s.ref = ref if ref is not None else s.actor.run.remote(job, self._outbox, self._mailbox)
        if job["id"] in self._cancel_on_start:  # cancelled after it had claimed itself
            self._cancel_on_start.discard(job["id"])
            s.ending = "cancelled"
            self._ray.kill(s.actor)

    def _requeue_ahead(self, s: _Slot) -> None:
        """The job queued behind a killed or lost actor's job goes back to the queue's front,
        its attempt not counted (it never ran), unless it was cancelled meanwhile."""
        job, s.ahead, s.ahead_ref, s.ahead_msgs, s.ahead_claimed = s.ahead, None, None, [], False
        if job is None:
            return
        self._attempts[job["id"]] = self._attempts.get(job["id"], 1) - 1
        if self.status(job["id"]) in ("queued", "running"):
            self._pending.appendleft({k: v for k, v in job.items() if k != "ahead"})

    def _on_message(self, tagged: tuple[int, int, tuple[Any, ...]]) -> None:
        """Put a task's message back in its order (the attempt's sequence number), then handle
        every message that is now next in line."""
        attempt, seq, msg = tagged
        job_id = msg[1]
        slot = self._slot_of(job_id)
        if slot is None:
            behind = self._ahead_of(job_id)
            if behind is not None and behind.ahead is not None and attempt == behind.ahead.get("attempt"):
                # the job queued behind has started before the end of the one before it came
                # (the tasks do not wait for their outbox calls): kept until it takes the slot
                behind.ahead_msgs.append(tagged)
            return
        if slot.ending is not None or slot.job is None or attempt != slot.job.get("attempt"):
            return  # a late message of a job that has ended, is being cancelled, or of a lost attempt
        slot.reorder[seq] = msg
        job = slot.job  # an end hands the slot to the job queued behind: stop there
        while slot.job is job and slot.next_seq in slot.reorder:
            msg = slot.reorder.pop(slot.next_seq)
            slot.next_seq += 1
            self._handle(slot, msg)

    def _handle(self, slot: _Slot, msg: tuple[Any, ...]) -> None:
        kind, job_id = msg[0], msg[1]
        if kind == "started":
            if self.status(job_id) not in ("queued", "running"):
                # cancelled while queued on the actor, but it had started before the mailbox
                # said so (the end before it was still on its way here): stop it as a running one
                slot.ending = "cancelled"
                self._ray.kill(slot.actor)
                return
            slot.running_since = time.monotonic()
            with self._lock:
                self._status[job_id] = "running"
            self._emit(job_id, "started", msg[2])
        elif kind == "samples":
            # a retried job sends its samples again from k = 0: forward only the new ones
            # (and only the next ones in order: the forwarded samples stay one contiguous run)
            chunk, last = msg[2], self._max_k.get(job_id, -1)
            k_first, k_last = int(chunk["k_first"]), int(chunk["k_last"])
            if k_last <= last or k_first > last + 1:
                return
            if k_first <= last:  # a retry's chunk that overlaps what was forwarded: the slow way
                from ..store import codec

                payload, keep = codec.from_k(chunk["encoded"], last + 1)
                created = chunk["created_at"]
                chunk = {
                    "encoded": payload,
                    "k_first": last + 1,
                    "k_last": k_last,
                    "created_at": [created[i] for i in keep if i < len(created)],
                }
            self._max_k[job_id] = k_last
            self._emit(job_id, "samples", {**chunk, "stored": bool(msg[3])})
        elif kind in ("change", "update_error"):
            self._emit(job_id, kind, msg[2])
        elif kind == "end":
            slot.job, slot.ref = None, None  # the actor is free (its task returns next)
            self._finish(job_id, msg[2])
            if slot.ahead is not None:  # the job queued behind it starts now
                job, ref, early = slot.ahead, slot.ahead_ref, slot.ahead_msgs
                slot.ahead, slot.ahead_ref, slot.ahead_msgs, slot.ahead_claimed = None, None, [], False
                self._start(slot, job, ref)
                for tagged in early:
                    self._on_message(tagged)

    def _check_slots(self) -> None:
        now = time.monotonic()
        for s in self._slots:
            # the timeout counts from the job's start; a fresh actor's imports come first
            # (seconds), allowed for up to STARTUP_S
            if s.job is None or s.ending is not None or s.returned is not None:
                continue
            late = (
                (now - s.running_since > self.job_timeout_s)
                if s.running_since is not None
                else (now - s.started > self.job_timeout_s + STARTUP_S)
            )
            if late:
                s.ending = "timeout"
                self._ray.kill(s.actor)
        refs = [s.ref for s in self._slots if s.ref is not None and s.returned is None]
        done, _ = self._ray.wait(refs, num_returns=len(refs), timeout=0) if refs else ([], [])
        done_set = set(done)
        ended: list[tuple[int, str, str, bool]] = []  # slot, job id, reason, lost
        for i, s in enumerate(self._slots):
            if s.ref is None or s.job is None:
                continue
            if s.returned is not None:  # a normal return, its end message still on the way
                if now - s.returned > END_GRACE_S:
                    ended.append((i, s.job["id"], "the Ray task ended without reporting an end", False))
                continue
            if s.ref not in done_set:
                continue
            job_id = s.job["id"]
            try:
                _, last = self._ray.get(s.ref)
            except Exception as err:
                ended.append((i, job_id, f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}", True))
                continue
            if s.ending is not None:
                ended.append((i, job_id, "", False))
                continue
            for tagged in last:  # its last messages; the end hands the slot on
                self._on_message(tagged)
            if s.job is not None and s.job["id"] == job_id:
                s.returned = now  # messages it put before are still on their way
        if not ended:
            return
        # read what the outstanding outbox read got and what came after it, before deciding
        self._drain(None)
        self._drain(None)
        for i, job_id, reason, lost in ended:
            s = self._slots[i]
            if s.job is None or s.job["id"] != job_id:
                continue  # its end came meanwhile
            job = s.job
            ending = s.ending
            # the actor is dead (killed by us, or lost) or misbehaved: replace it (killed, so that
            # the job queued behind is not run there too)
            self._slots[i] = _Slot(actor=self._new_actor())
            try:
                self._ray.kill(s.actor)
            except Exception:
                pass
            self._requeue_ahead(s)
            if ending == "cancelled":
                self._finish(job["id"], {"status": "cancelled", "error": "cancelled by request"})
            elif ending == "timeout":
                self._finish(
                    job["id"], {"status": "timeout", "error": f"exceeded the job timeout of {self.job_timeout_s:g} s"}
                )
            elif lost and self._attempts.get(job["id"], 0) < self.ATTEMPTS:
                log.warning("job %s lost its Ray actor (%s); retrying once", job["id"], reason)
                self._pending.appendleft(job)
            else:
                self._finish(
                    job["id"],
                    {"status": "failed", "error": f"the Ray worker was lost twice: {reason}" if lost else reason},
                )
