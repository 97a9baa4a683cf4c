"""Runs: create, list, read, trajectory (JSON, CSV, Parquet), cancel, live parameters."""

from __future__ import annotations

import csv
import io
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response

from solvers import ProblemError

from .common import JSON_OBJECT, NotFound, ServiceDep, SettingsDep, json_object, problem_json, resolve_problem
from .schemas import Created, ErrorBody, ParametersRequest, RunRequest

router = APIRouter(tags=["runs"])
RUN_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled", "interrupted", "timeout")
ARRAYS = ("x", "y", "meas", "u", "ref", "md")
#: bound on offsets and sample indices in queries (SQLite integers are 64-bit)
MAX_INDEX = 2**53
NAME_GROUPS = {
    "x": "states",
    "y": "outputs",
    "meas": "measurements",
    "u": "inputs",
    "ref": "outputs",
    "md": "measured_disturbances",
}


@router.post("/runs", status_code=202, responses={422: {"model": ErrorBody}, 404: {"model": ErrorBody}})
def create_run(body: RunRequest, service: ServiceDep, settings: SettingsDep) -> Created:
    """Queue a closed-loop run of a library problem (``name[:variant]``) or an inline one."""
    if body.parent is not None and not service.store.run_exists(body.parent):
        raise ProblemError(f"no run {body.parent!r}", "parent")
    problem, ref = resolve_problem(body.problem, body.overrides, settings)
    run_id = service.create_run(problem_json(problem), ref, body.overrides, body.parent, body.pace, validated=problem)
    return Created(id=run_id)


@router.get("/runs", response_class=Response, responses={200: JSON_OBJECT})
def list_runs(
    service: ServiceDep,
    status: Annotated[
        Literal["queued", "running", "succeeded", "failed", "cancelled", "interrupted", "timeout"] | None, Query()
    ] = None,
    problem: Annotated[str | None, Query(max_length=200)] = None,
    batch: Annotated[str | None, Query(max_length=64)] = None,
    offset: Annotated[int, Query(ge=0, le=MAX_INDEX)] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
) -> Response:
    runs, total = service.store.list_runs(status=status, problem=problem, batch_id=batch, offset=offset, limit=limit)
    return json_object({"runs": runs, "total": total, "offset": offset, "limit": limit})


def _run_or_404(service: ServiceDep, run_id: str, full: bool = True) -> dict[str, Any]:
    run = service.store.get_run(run_id, full=full)
    if run is None:
        raise NotFound(f"no run {run_id!r}")
    return run


@router.get("/runs/{run_id}", response_class=Response, responses={200: JSON_OBJECT, 404: {"model": ErrorBody}})
def get_run(run_id: str, service: ServiceDep) -> Response:
    """Status, timings, metrics, the exact problem that ran and the package versions."""
    return json_object(_run_or_404(service, run_id))


def assemble(run: dict[str, Any], samples: list[dict[str, Any]]) -> dict[str, Any]:
    """The Trajectory (time-first arrays) from stored samples: a transpose, no numerics."""
    info = run.get("info") or {}
    out: dict[str, Any] = {
        "mode": info.get("mode", "closed_loop"),
        "ts": info.get("ts"),
        "names": info.get("names", {}),
        "units": info.get("units", {}),
        "t": [s["t"] for s in samples],
        "k": [s["k"] for s in samples],
    }
    for key in ARRAYS:
        out[key] = [s[key] for s in samples]
    for key in ("status", "iterations", "solve_time_s", "cost"):
        out[key] = [s[key] for s in samples]
    keys: list[str] = []
    for s in samples:
        keys += [k for k in (s.get("info") or {}) if k not in keys]
    out["info"] = {k: [(s.get("info") or {}).get(k) for s in samples] for k in keys}
    for key in ("predicted_x", "predicted_u"):
        vals = [s.get(key) for s in samples]
        out[key] = vals if samples and all(v is not None for v in vals) else None
    out["events"] = [s.get("events") or [] for s in samples]
    poses = [s.get("poses") for s in samples]
    out["poses"] = poses if any(p for p in poses) else None
    out["x_final"] = run.get("x_final")
    out["problem"] = run.get("problem")
    out["changes"] = run.get("changes") or []
    return out


def _columns(traj: dict[str, Any]) -> tuple[list[str], list[list[Any]]]:
    names = traj["names"]
    header = ["k", "t"]
    cols: list[list[Any]] = [traj["k"], traj["t"]]
    for key in ARRAYS:
        group = names.get(NAME_GROUPS[key], [])
        rows = traj[key]
        width = len(rows[0]) if rows else len(group)
        for i in range(width):
            label = group[i] if i < len(group) else str(i)
            header.append(f"{key}.{label}")
            cols.append([r[i] for r in rows])
    for key in ("status", "iterations", "solve_time_s", "cost"):
        header.append(key)
        cols.append(traj[key])
    for key, vals in traj["info"].items():
        header.append(f"info.{key}")
        cols.append(vals)
    return header, cols


@router.get(
    "/runs/{run_id}/trajectory",
    responses={404: {"model": ErrorBody}, 200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}}}},
)
def get_trajectory(
    run_id: str,
    service: ServiceDep,
    format: Annotated[Literal["json", "csv", "parquet"], Query()] = "json",  # noqa: A002
    from_k: Annotated[int, Query(ge=0, le=MAX_INDEX)] = 0,
) -> Any:
    """The samples stored so far as a Trajectory; ``?format=csv`` or ``parquet`` gives one
    row per step (predictions left out)."""
    run = _run_or_404(service, run_id)
    traj = assemble(run, service.store.read_samples(run_id, from_k))
    if format == "json":
        return traj
    header, cols = _columns(traj)
    if format == "csv":
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(header)
        for row in zip(*cols, strict=True):
            w.writerow(["" if v is None else v for v in row])
        return Response(
            buf.getvalue(),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{run_id}.csv"'},
        )
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({h: c for h, c in zip(header, cols, strict=True)})
    out = io.BytesIO()
    pq.write_table(table, out)
    return Response(
        out.getvalue(),
        media_type="application/vnd.apache.parquet",
        headers={"Content-Disposition": f'attachment; filename="{run_id}.parquet"'},
    )


@router.delete("/runs/{run_id}", responses={404: {"model": ErrorBody}, 409: {"model": ErrorBody}})
def cancel_run(run_id: str, service: ServiceDep) -> dict[str, Any]:
    """Cancel a queued or running run; a finished run is left as it is (409)."""
    run = _run_or_404(service, run_id, full=False)
    if run["status"] not in ("queued", "running") or not service.cancel(run_id):
        from fastapi import HTTPException

        raise HTTPException(
            409, detail=f"run {run_id} is {run['status']}; only queued or running runs can be cancelled"
        )
    return {"id": run_id, "cancelling": True}


@router.patch(
    "/runs/{run_id}/parameters",
    responses={404: {"model": ErrorBody}, 409: {"model": ErrorBody}, 422: {"model": ErrorBody}},
)
def update_parameters(run_id: str, body: ParametersRequest, service: ServiceDep) -> dict[str, Any]:
    """Live retuning: apply override paths to the running controller from its next step
    (recorded with the run as a timed change). Paths no running controller of this kind can
    change are a 422 here; a change the controller refuses for its own state (a constraint
    structure change) comes back on the stream."""
    run = _run_or_404(service, run_id)
    from solvers import ProblemError, apply_overrides, load_problem, refused_runtime_paths

    problem = load_problem(run["problem"])
    apply_overrides(problem, body.overrides)  # validates paths and values: 422
    refused = refused_runtime_paths(problem, body.overrides)  # paths no running controller changes: 422
    if refused:
        raise ProblemError(refused)
    if run["status"] not in ("queued", "running") or not service.update(run_id, body.overrides):
        from fastapi import HTTPException

        raise HTTPException(409, detail=f"run {run_id} is {run['status']}; parameters change only while it runs")
    return {"id": run_id, "accepted": True}
