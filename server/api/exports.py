"""C code bundles of a run's controller: GET /api/runs/{id}/export.zip (a worker job)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, HTTPException, Response

from solvers import load_problem
from solvers.codegen import check_exportable
from solvers.codegen.common import sanitize

from ..service import ExportFailed
from .common import NotFound, ServiceDep, SettingsDep
from .runs import assemble
from .schemas import ErrorBody

router = APIRouter(tags=["runs"])


@router.get(
    "/runs/{run_id}/export.zip",
    responses={
        200: {"content": {"application/zip": {}}},
        404: {"model": ErrorBody},
        409: {"model": ErrorBody},
        422: {"model": ErrorBody},
        500: {"model": ErrorBody},
    },
)
async def export_zip(run_id: str, service: ServiceDep, settings: SettingsDep) -> Response:
    """The controller of a finished run as a self-contained C bundle (include/mpc.h, src/,
    Makefile, CMakeLists.txt, examples/closed_loop.c, tests/replay.c and the run's inputs as
    test_vectors.csv). A controller no exporter supports is a 422 naming controller.solver;
    a run without samples a 409."""
    run = await asyncio.to_thread(service.store.get_run, run_id)
    if run is None:
        raise NotFound(f"no run {run_id!r}")
    problem = load_problem(run["problem"])
    check_exportable(problem)  # 422 before any job
    samples = await asyncio.to_thread(service.store.read_samples, run_id, 0)
    if run["status"] in ("queued", "running") or not samples:
        raise HTTPException(409, detail=f"run {run_id} is {run['status']} with {len(samples)} samples; export a finished run")
    traj = assemble(run, samples)
    traj["predicted_x"] = traj["predicted_u"] = None  # the test vectors need t, meas, u
    fut = service.create_export(run["problem"], traj)
    try:
        data = await asyncio.wait_for(asyncio.wrap_future(fut), timeout=settings.job_timeout_s + 30)
    except ExportFailed as err:
        raise HTTPException(500, detail=f"the export failed: {err}") from None
    except TimeoutError:
        raise HTTPException(500, detail="the export did not finish in time") from None
    name = f"mpc_{sanitize(problem.name)}.zip"
    return Response(data, media_type="application/zip", headers={"Content-Disposition": f'attachment; filename="{name}"'})
