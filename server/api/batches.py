"""Batches: a base problem and a sweep; the members are ordinary runs."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import random
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response

from solvers import ProblemError

from .common import NotFound, ServiceDep, SettingsDep, json_object, member_problem, problem_json, resolve_problem
from .schemas import BatchCreated, BatchRequest, ErrorBody, GridSweep, ListSweep, RandomSweep, SearchSweep

router = APIRouter(tags=["batches"])


def member_overrides(sweep: GridSweep | ListSweep | RandomSweep, limit: int) -> list[dict[str, Any]]:
    """The members' override sets; more than ``limit`` members is refused before any is made
    (a grid's product grows fast: ten paths of ten values are 10^10 members)."""
    if isinstance(sweep, GridSweep):
        paths = list(sweep.grid)
        for p in paths:
            if not sweep.grid[p]:
                raise ProblemError("needs at least one value", f"sweep.grid.{p}")
        size = math.prod(len(v) for v in sweep.grid.values())
        if size > limit:
            raise ProblemError(_too_many(size, limit), "sweep")
        return [dict(zip(paths, combo, strict=True)) for combo in itertools.product(*(sweep.grid[p] for p in paths))]
    if isinstance(sweep, ListSweep):
        return [dict(o) for o in sweep.overrides]
    rng = random.Random(sweep.seed)
    out = []
    for p in sweep.log:
        if p not in sweep.ranges:
            raise ProblemError(f"{p!r} has no range", "sweep.log")
    for p, (lo, hi) in sweep.ranges.items():
        if not lo <= hi:
            raise ProblemError(f"low ({lo:g}) is greater than high ({hi:g})", f"sweep.ranges.{p}")
        if p in sweep.log and lo <= 0:
            raise ProblemError("log-uniform ranges need low > 0", f"sweep.ranges.{p}")
    if sweep.samples > limit:
        raise ProblemError(_too_many(sweep.samples, limit), "sweep.samples")
    for _ in range(sweep.samples):
        o = {}
        for p, (lo, hi) in sweep.ranges.items():
            if p in sweep.log:
                o[p] = math.exp(rng.uniform(math.log(lo), math.log(hi)))
            else:
                o[p] = rng.uniform(lo, hi)
        out.append(o)
    return out


def _too_many(n: int, limit: int) -> str:
    return f"{n} members exceed the server's limit of {limit} (MPC_STUDIO_MAX_BATCH_RUNS)"


@router.post("/batches", status_code=202, responses={422: {"model": ErrorBody}})
def create_batch(body: BatchRequest, service: ServiceDep, settings: SettingsDep) -> BatchCreated:
    """Validate every member, then queue them all; a member's error names its index."""
    base, ref = resolve_problem(body.problem, body.overrides, settings)
    if isinstance(body.sweep, SearchSweep) or body.objective is not None:
        return _create_search(body, base, ref, service, settings)
    sets = member_overrides(body.sweep, settings.max_batch_runs)
    if not sets:
        raise ProblemError("the sweep has no members", "sweep")
    if len(sets) > settings.max_batch_runs:
        raise ProblemError(_too_many(len(sets), settings.max_batch_runs), "sweep")
    base_json = problem_json(base)
    members, validated = [], []
    for i, o in enumerate(sets):
        try:
            problem = member_problem(base, o, settings)
        except ProblemError as err:
            raise ProblemError([(f"sweep.members.{i}.{p}" if p else f"sweep.members.{i}", m) for p, m in err.issues]) from None
        members.append((problem_json(problem), {**body.overrides, **o}))
        validated.append(problem)
    batch_id, ids = service.create_batch(base_json, ref, body.sweep.model_dump(), members, validated)
    return BatchCreated(id=batch_id, runs=ids)


def _create_search(body: BatchRequest, base: Any, ref: str, service: Any, settings: Any) -> BatchCreated:
    """A tuning search (solvers.tuning): checked up front, then driven by the service."""
    from solvers.simulate import check_metric
    from solvers.tuning import Param, Search, objective_from_dict

    sweep, objective = body.sweep, body.objective
    if objective is None:
        raise ProblemError("a search sweep needs an objective (the metric to minimize)", "objective")
    if not isinstance(sweep, SearchSweep):
        raise ProblemError("an objective needs a sweep of type 'search'", "sweep.type")
    issues = []
    why = check_metric(base, objective.metric)
    if why:
        issues.append(("objective.metric", why))
    for i, c in enumerate(objective.constraints):
        why = check_metric(base, c.metric)
        if why:
            issues.append((f"objective.constraints.{i}.metric", why))
        if c.max is None and c.min is None:
            issues.append((f"objective.constraints.{i}", "needs max or min"))
        elif c.max is not None and c.min is not None and c.min > c.max:
            issues.append((f"objective.constraints.{i}", f"min ({c.min:g}) is greater than max ({c.max:g})"))
    if not sweep.ranges:
        issues.append(("sweep.ranges", "needs at least one searched setting"))
    for key in ("log", "integer"):
        for p in getattr(sweep, key):
            if p not in sweep.ranges:
                issues.append((f"sweep.{key}", f"{p!r} has no range"))
    planned = sweep.trials + (1 if sweep.baseline else 0)
    if planned > settings.max_batch_runs:
        issues.append(("sweep.trials", _too_many(planned, settings.max_batch_runs)))
    if issues:
        raise ProblemError(issues)
    params = [Param(p, lo, hi, log=p in sweep.log, integer=p in sweep.integer) for p, (lo, hi) in sweep.ranges.items()]
    try:  # the search checks its ranges (finite, ordered, log > 0, an integer inside)
        search = Search(
            params,
            objective_from_dict(objective.model_dump()),
            trials=sweep.trials,
            method=sweep.method,
            seed=sweep.seed,
            parallel=sweep.parallel or settings.workers,
            startup=sweep.startup,
        )
    except ProblemError as err:
        raise ProblemError([(f"sweep.{p}", m) for p, m in err.issues]) from None
    for prm in params:  # each range's ends must make valid problems (the rest as given)
        ends = {int(math.ceil(prm.low)), int(math.floor(prm.high))} if prm.integer else {prm.low, prm.high}
        for value in sorted(ends):
            try:
                member_problem(base, {prm.path: value}, settings)
            except ProblemError as err:
                msg = "; ".join(f"{p}: {m}" if p and p != prm.path else m for p, m in err.issues)
                raise ProblemError(f"at {value:g}: {msg}", f"sweep.ranges.{prm.path}") from None
    base_json = problem_json(base)

    def make_member(o: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        return problem_json(member_problem(base, o, settings)), {**body.overrides, **o}

    record = {**sweep.model_dump(), "parallel": search.parallel, "objective": objective.model_dump()}
    batch_id, ids = service.searches.create(base_json, ref, record, search, make_member, sweep.baseline)
    return BatchCreated(id=batch_id, runs=ids)


def search_report(batch: dict[str, Any]) -> dict[str, Any]:
    """The evidence of a search batch: every trial with its settings, objective, constraint
    metrics and feasibility; the best trial; the baseline for comparison."""
    from solvers.tuning import evidence, objective_from_dict

    sweep = batch["sweep"]
    objective = objective_from_dict(sweep["objective"])
    members = batch["members"]
    baseline = None
    if sweep.get("baseline", True) and members and members[0]["index"] == 0:
        b = members[0]
        ev = objective.evaluate(b["metrics"] if b["status"] == "succeeded" else None)
        baseline = {"id": b["id"], "status": b["status"], **ev}
        members = members[1:]
    trials = [(m["overrides"], m["metrics"], m["status"]) for m in members]
    out = evidence(objective, trials)
    for row, m in zip(out["rows"], members, strict=True):
        row["id"] = m["id"]
        row["settings"] = {p: m["overrides"].get(p) for p in sweep["ranges"]}
        if m["status"] != "succeeded" and m.get("error"):
            row["reason"] = m["error"][:300]
    return {
        "objective": sweep["objective"],
        "method": sweep["method"],
        "seed": sweep["seed"],
        "parallel": sweep.get("parallel"),
        "trials": sweep["trials"],
        "done": sum(r["status"] not in ("queued", "running") for r in out["rows"]),
        "stopped": sweep.get("stopped"),
        "baseline": baseline,
        **out,
    }


def _table(batch: dict[str, Any]) -> tuple[list[str], list[dict[str, Any]]]:
    paths: list[str] = []
    metric_keys: list[str] = []
    for m in batch["members"]:
        paths += [p for p in m["overrides"] if p not in paths]
        metric_keys += [k for k in (m["metrics"] or {}) if k not in metric_keys]
    rows = []
    for m in batch["members"]:
        row: dict[str, Any] = {"index": m["index"], "id": m["id"], "status": m["status"]}
        row.update({p: m["overrides"].get(p) for p in paths})
        row.update({k: (m["metrics"] or {}).get(k) for k in metric_keys})
        rows.append(row)
    return ["index", "id", "status", *paths, *metric_keys], rows


@router.get(
    "/batches/{batch_id}",
    responses={404: {"model": ErrorBody}, 200: {"content": {"application/json": {"schema": {"type": "object"}}, "text/csv": {}}}},
)
def get_batch(batch_id: str, service: ServiceDep, format: Annotated[Literal["json", "csv"], Query()] = "json") -> Any:  # noqa: A002
    """Progress, the member run ids and a per-run metrics table (``?format=csv``)."""
    batch = service.store.get_batch(batch_id)
    if batch is None:
        raise NotFound(f"no batch {batch_id!r}")
    columns, rows = _table(batch)
    if format == "csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=columns)
        w.writeheader()
        for row in rows:
            w.writerow({k: ("" if v is None else (v if not isinstance(v, list | dict) else json.dumps(v))) for k, v in row.items()})
        return Response(buf.getvalue(), media_type="text/csv")
    if batch["sweep"].get("type") == "search":
        batch["search"] = search_report(batch)
    batch["runs"] = [m["id"] for m in batch["members"]]
    batch["table"] = {"columns": columns, "rows": rows}
    return json_object(batch)


@router.delete("/batches/{batch_id}", responses={404: {"model": ErrorBody}})
def cancel_batch(batch_id: str, service: ServiceDep) -> dict[str, Any]:
    batch = service.store.get_batch(batch_id)
    if batch is None:
        raise NotFound(f"no batch {batch_id!r}")
    service.searches.cancel(batch_id)  # a search proposes no more members
    cancelled = [m["id"] for m in batch["members"] if m["status"] in ("queued", "running") and service.cancel(m["id"])]
    return {"id": batch_id, "cancelling": cancelled}
