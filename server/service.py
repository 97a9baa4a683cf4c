"""Runs, batches and analyses: what the API asks for, wired to the executor, the store and the hub.

The service validates nothing numerically itself (``solvers.spec`` does the validation the
API needs); it creates store rows, submits jobs, and turns executor events into stream
messages, storing what the event says is not stored yet (local workers write a run's start,
sample chunks and end themselves; the endings of killed workers and everything from other
executors are stored here). Analyses (issue 7) are jobs of kind ``analysis``: their
workers store nothing, the service records their start and their end (result or error) in
the store's ``analyses`` table. C exports (issue 8) are jobs of kind ``export``: nothing is
stored, the zip comes back to the waiting request through a Future. Event handling runs in
the supervisor thread.
"""

from __future__ import annotations

import gc
import logging
import time
import uuid
from concurrent.futures import Future
from typing import Any

from .config import Settings
from .jobs import Executor, LocalExecutor
from .store import FULL_MESSAGE, Store, codec, is_store_full
from .streams import Hub
from .tuning import Searches

#: at most this many samples per chunk of a batch member
BATCH_CHUNK_SAMPLES = 2000

log = logging.getLogger("mpc_studio.service")


def ray_writes_store(settings: Settings) -> bool:
    """Whether the Ray workers write to the store themselves (settings.ray_store): 'auto' says
    yes for a server database (PostgreSQL) or a cluster on this machine (a loopback address),
    whose workers see the same SQLite file."""
    if settings.ray_store != "auto":
        return settings.ray_store == "direct"
    if not settings.db_url.startswith("sqlite"):
        return True
    host = settings.ray_address.rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


class RunService:
    def __init__(self, settings: Settings, store: Store, hub: Hub, executor: Executor | None = None) -> None:
        self.settings = settings
        self.store = store
        self.hub = hub
        if executor is None and settings.executor == "ray":
            from .jobs.ray_backend import RayExecutor

            executor = RayExecutor(settings.ray_address, self.on_event, job_timeout_s=settings.job_timeout_s)
        self.executor: Executor = executor or LocalExecutor(
            settings.workers, self.on_event, job_timeout_s=settings.job_timeout_s
        )
        # local workers write each run's start, chunks and end to the store themselves (in
        # parallel and off the API process, whose one interpreter lock limited the streams);
        # Ray workers do too when they can reach the database (settings.ray_store)
        self._workers_store = isinstance(self.executor, LocalExecutor) or (
            settings.executor == "ray" and ray_writes_store(settings)
        )
        self.latency: list[float] = []  # worker creation -> hub publish, seconds (diagnostics)
        self._analyses: set[str] = set()  # analysis jobs queued or running (their events differ)
        self._exports: dict[str, Future[bytes]] = {}  # C exports queued or running
        self.searches = Searches(store, lambda run_id, problem: self.executor.submit(self.job(run_id, problem, batch=True)))

    def start(self) -> None:
        # the app, its imports and the store are loaded: exempt them from the cyclic garbage
        # collector, whose full passes over them paused the supervisor and the streams
        gc.collect()
        gc.freeze()
        # searches live in memory: one the last server left unfinished has no more members
        self.store.close_unfilled_batches("the server restarted during the search")
        self.executor.start()

    def stop(self) -> None:
        left = self.executor.stop()
        for job_id in left:
            if job_id in self._exports:
                self._exports.pop(job_id).set_exception(ExportFailed("the server stopped during the export"))
                continue
            if job_id in self._analyses:
                self.store.finish_analysis(
                    job_id, "failed", error="interrupted: the server stopped while the analysis was queued or running"
                )
                continue
            self.store.finish_run(job_id, "interrupted", error="the server stopped while the run was queued or running")
        self.store.interrupt_unfinished()

    # ------------------------------------------------------------------ requests
    def job(
        self,
        run_id: str,
        problem: dict[str, Any],
        pace: float | None = None,
        batch: bool = False,
        validated: Any = None,
    ) -> dict[str, Any]:
        """A run's job. ``validated``, the problem object this process validated from
        ``problem``, travels with it (pickled, 0.2 ms) so that the worker does not validate
        it again (1.4 ms for dc_servo, more with variants or CasADi expressions)."""
        st = self.settings
        return {
            "id": run_id,
            "kind": "run",
            "problem": problem,
            "validated": validated,
            # a batch member is seldom followed live: larger chunks, fewer store transactions
            "chunk_interval_s": max(st.chunk_interval_s, st.batch_chunk_interval_s) if batch else st.chunk_interval_s,
            "chunk_samples": max(st.chunk_samples, BATCH_CHUNK_SAMPLES) if batch else st.chunk_samples,
            "pace": pace,
            "store_url": self.settings.db_url if self._workers_store else None,
        }

    def create_run(
        self,
        problem: dict[str, Any],
        ref: str,
        overrides: dict[str, Any],
        parent: str | None,
        pace: float | None = None,
        validated: Any = None,
    ) -> str:
        run_id = self.store.create_run(problem=problem, problem_ref=ref, overrides=overrides, parent=parent)
        self.executor.submit(self.job(run_id, problem, pace, validated=validated))
        return run_id

    def create_batch(
        self,
        base: dict[str, Any],
        ref: str,
        sweep: dict[str, Any],
        members: list[tuple[dict[str, Any], dict[str, Any]]],
        validated: list[Any] | None = None,
    ) -> tuple[str, list[str]]:
        batch_id, ids = self.store.create_batch(base=base, sweep=sweep, members=members, problem_ref=ref)
        objects = validated if validated is not None else [None] * len(ids)
        for run_id, (problem, _), obj in zip(ids, members, objects, strict=True):
            self.executor.submit(self.job(run_id, problem, batch=True, validated=obj))
        return batch_id, ids

    def create_analysis(self, problem: dict[str, Any], ref: str, overrides: dict[str, Any], analysis: str) -> str:
        analysis_id = self.store.create_analysis(
            analysis=analysis, problem=problem, problem_ref=ref, overrides=overrides
        )
        self._analyses.add(analysis_id)
        self.executor.submit({"id": analysis_id, "kind": "analysis", "analysis": analysis, "problem": problem})
        return analysis_id

    def create_export(self, problem: dict[str, Any], trajectory: dict[str, Any]) -> Future[bytes]:
        """Queue a C export of a problem's controller with a run's trajectory as the test
        vectors (a worker job, not stored: the zip comes back in the future)."""
        export_id = f"export-{uuid.uuid4().hex}"
        fut: Future[bytes] = Future()
        self._exports[export_id] = fut
        self.executor.submit({"id": export_id, "kind": "export", "problem": problem, "trajectory": trajectory})
        return fut

    def cancel(self, run_id: str) -> bool:
        return self.executor.cancel(run_id)

    def update(self, run_id: str, overrides: dict[str, Any]) -> bool:
        return self.executor.update(run_id, overrides)

    # ------------------------------------------------------------------ events
    def on_event(self, job_id: str, kind: str, payload: dict[str, Any]) -> None:
        if job_id in self._exports:
            if kind == "end":
                fut = self._exports.pop(job_id)
                if payload.get("status") == "succeeded":
                    fut.set_result(payload["zip"])
                else:
                    fut.set_exception(ExportFailed(f"{payload.get('status', 'failed')}: {payload.get('error') or 'the export failed'}"))
            return
        if job_id in self._analyses:
            self._on_analysis_event(job_id, kind, payload)
            return
        if kind == "started":
            if not payload.get("stored"):  # (a local worker stores its start, chunks and end)
                info = dict(payload.get("info") or {})
                if payload.get("pid") is not None:
                    info["worker_pid"] = payload["pid"]  # which process ran it (diagnostics, fault tests)
                self.store.mark_started(job_id, info=info, versions=payload.get("versions"))
        elif kind == "samples":
            # a chunk as the worker encoded it (server.store.codec): stored as it is, decoded
            # only when someone follows the run (a subscriber registers before it reads the
            # stored backlog, and the chunk is stored before this check: nothing is missed)
            if not payload.get("stored"):
                self.store.append_encoded(job_id, payload["k_first"], payload["k_last"], payload["encoded"])
            now = time.time()
            created = payload.get("created_at") or []
            self.latency += [now - c for c in created[-5:]]
            del self.latency[:-10000]
            if self.hub.subscribers(job_id):
                samples = codec.decode(payload["encoded"])
                self.hub.publish(job_id, {"type": "samples", "samples": samples, "created_at": created})
        elif kind == "change":
            self.store.add_change(job_id, payload)
            self.hub.publish(job_id, {"type": "change", **payload})
        elif kind == "update_error":
            self.hub.publish(job_id, {"type": "update_error", **payload})
        elif kind == "end":
            status = payload.get("status", "failed")
            fields = {
                "error": payload.get("error"),
                "metrics": payload.get("metrics"),
                "x_final": payload.get("x_final"),
            }
            if payload.get("stored") or self._finish(job_id, status, fields):
                run = {"status": status, **fields}  # what was just stored: no read back
            else:  # it had already ended (e.g. interrupted meanwhile): the stored ending stands
                run = self.store.get_run(job_id, full=True) or {}
            self.hub.publish(job_id, end_message(run))
            self.searches.on_end(job_id, str(run.get("status") or status), run.get("metrics"))

    def _finish(self, job_id: str, status: str, fields: dict[str, Any]) -> bool:
        """Store a run's ending; on a full store, the ending alone (status and a short error,
        an in-place update that needs no new page) so that no run stays running."""
        try:
            return bool(self.store.finish_run(job_id, status, **fields))
        except Exception as err:
            if not is_store_full(err):
                raise
            fields.update(error=((fields.get("error") or "") or FULL_MESSAGE)[:300], metrics=None, x_final=None)
            return bool(self.store.finish_run(job_id, status, error=fields["error"]))

    def _on_analysis_event(self, job_id: str, kind: str, payload: dict[str, Any]) -> None:
        if kind == "started":
            self.store.mark_analysis_started(job_id)
        elif kind == "end":
            self._analyses.discard(job_id)
            status = payload.get("status", "failed")
            if status == "succeeded":
                self.store.finish_analysis(job_id, "succeeded", result=payload.get("result"))
            else:  # failed, or ended by the executor (timeout, a dead worker): failed, saying why
                error = payload.get("error") or "the analysis failed"
                if status != "failed":
                    error = f"{status}: {error}"
                self.store.finish_analysis(job_id, "failed", error=error)


class ExportFailed(Exception):
    """A C export job failed in its worker (the message says why)."""


def end_message(run: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "end",
        "status": run.get("status"),
        "error": run.get("error"),
        "metrics": run.get("metrics") or {},
        "x_final": run.get("x_final"),
    }
