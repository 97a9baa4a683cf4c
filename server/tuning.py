"""Searches: the driver between a ``solvers.tuning.Search`` and its batch's member runs.

A search batch starts with its baseline (member 0, the problem as given, when asked for) and
the search's first generation. When a member run ends the service calls ``on_end``; once the
whole generation has ended, the search is told the results in trial order, asked for the
next generation, and its members are stored and submitted. Members whose proposed settings
do not make a valid problem are stored as failed runs naming the reason, and count as
failed trials. Searches live in the API process's memory: after a restart the store closes
the unfinished ones (``Store.close_unfilled_batches``) and their evidence stands as it was.
Event handling runs in the executor's supervisor thread; requests (create, cancel) in the
API's threads: one lock guards the state.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from solvers import ProblemError
from solvers.tuning import Search

log = logging.getLogger("mpc_studio.tuning")

#: overrides -> (problem JSON, the member's full overrides); raises ProblemError
MakeMember = Callable[[dict[str, Any]], tuple[dict[str, Any], dict[str, Any]]]


@dataclass
class _Active:
    batch_id: str
    ref: str
    search: Search
    make_member: MakeMember
    offset: int  # batch index of trial 0 (1 with a baseline)
    trial_of: dict[str, int] = field(default_factory=dict)  # run id -> trial index


class Searches:
    def __init__(self, store: Any, submit: Callable[[str, dict[str, Any]], None]) -> None:
        self.store = store
        self.submit = submit  # (run id, problem JSON) -> queued on the executor
        self._lock = threading.Lock()
        self._active: dict[str, _Active] = {}  # batch id ->
        self._run_batch: dict[str, str] = {}  # member run id -> batch id

    def _generation(self, a: _Active) -> tuple[list[tuple[dict[str, Any], dict[str, Any], int]], dict[int, str], list[int]]:
        members, failed, trials = [], {}, []
        for trial, overrides in a.search.ask():
            index = a.offset + trial
            try:
                problem, full = a.make_member(overrides)
            except ProblemError as err:
                problem, full = {}, dict(overrides)
                failed[index] = "the proposed settings are invalid: " + "; ".join(f"{p}: {m}" if p else m for p, m in err.issues)
            members.append((problem, full, index))
            trials.append(trial)
        return members, failed, trials

    def create(
        self, base: dict[str, Any], ref: str, sweep: dict[str, Any], search: Search, make_member: MakeMember, baseline: bool
    ) -> tuple[str, list[str]]:
        """Store the batch with its baseline and first generation, and queue them."""
        offset = 1 if baseline else 0
        a = _Active("", ref, search, make_member, offset)
        members, failed, trials = self._generation(a)
        first: list[tuple[dict[str, Any], dict[str, Any]]] = [(base, {})] if baseline else []
        first += [(p, o) for p, o, _ in members]
        with self._lock:
            batch_id, ids = self.store.create_batch(
                base=base, sweep=sweep, members=first, problem_ref=ref, size=offset + search.trials
            )
            a.batch_id = batch_id
            self._active[batch_id] = a
            for run_id, trial in zip(ids[offset:], trials, strict=True):
                a.trial_of[run_id] = trial
                self._run_batch[run_id] = batch_id
        if baseline:
            self.submit(ids[0], base)
        ended = []
        for run_id, (problem, _, index) in zip(ids[offset:], members, strict=True):
            if index in failed:
                self.store.finish_run(run_id, "failed", error=failed[index])
                ended.append(run_id)
            else:
                self.submit(run_id, problem)
        for run_id in ended:
            self.on_end(run_id, "failed", None)
        return batch_id, ids

    def on_end(self, run_id: str, status: str, metrics: dict[str, Any] | None) -> None:
        """A run ended: tell its search, and start the next generation when this one is in.
        Members that fail at once (invalid proposals) are told in the same loop."""
        todo = [(run_id, status, metrics)]
        while todo:
            rid, st, m = todo.pop(0)
            submit: list[tuple[str, dict[str, Any]]] = []
            with self._lock:
                batch_id = self._run_batch.pop(rid, None)
                if batch_id is None:
                    continue
                a = self._active[batch_id]
                a.search.tell(a.trial_of.pop(rid), m if st == "succeeded" else None)
                if a.search.done:
                    del self._active[batch_id]
                    continue
                if not a.search.ready():
                    continue
                members, failed, trials = self._generation(a)
                ids = self.store.add_batch_members(batch_id, members, a.ref, failed=failed)
                for new_id, (problem, _, index), trial in zip(ids, members, trials, strict=True):
                    a.trial_of[new_id] = trial
                    self._run_batch[new_id] = batch_id
                    if index in failed:
                        todo.append((new_id, "failed", None))
                    else:
                        submit.append((new_id, problem))
            for new_id, problem in submit:
                self.submit(new_id, problem)

    def cancel(self, batch_id: str) -> bool:
        """No more generations of this search; its queued and running members are the
        caller's to cancel. False if it is not an active search."""
        with self._lock:
            a = self._active.get(batch_id)
            if a is None:
                return False
            a.search.stop()
            if a.search.done:
                del self._active[batch_id]
            self.store.close_batch(batch_id, "cancelled")
            return True

    def active(self) -> list[str]:
        with self._lock:
            return list(self._active)
