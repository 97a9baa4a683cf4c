"""Rerun recordings of stored runs (GET /api/runs/{id}/recording.rrd).

The recording is built from the stored samples on request (a conversion, no solver
work). The route is a plain ``def``, so FastAPI runs it in its thread pool and a large
run (a 20 000-sample recording takes a fraction of a second) never blocks the event loop.
A running run gives the samples stored so far, like GET /runs/{id}/trajectory; a run with
no samples yet (queued, or failed before its first step) is a 409 ``conflict``. The same
entities can be followed live with ``mpc-studio rerun-live`` (server/views/rerun_live.py).
"""

from __future__ import annotations

import re

from fastapi import APIRouter, HTTPException, Response

from ..views.recording import recording_rrd
from .common import ServiceDep
from .runs import _run_or_404, assemble
from .schemas import ErrorBody

router = APIRouter(tags=["recordings"])
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


@router.get(
    "/runs/{run_id}/recording.rrd",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "The run as a rerun .rrd file."},
        404: {"model": ErrorBody},
        409: {"model": ErrorBody, "description": "The run has no samples yet."},
    },
)
def get_recording(run_id: str, service: ServiceDep) -> Response:
    """The run as a rerun recording: every signal as scalars on the ``step`` and
    ``sim_time`` timelines, solver series, predictions, the scene's bodies (shapes and a
    transform per sample) and events (layout in server/views/recording.py and
    docs/recordings.md)."""
    run = _run_or_404(service, run_id)
    samples = service.store.read_samples(run_id)
    if not samples:
        raise HTTPException(
            409, detail=f"run {run_id} is {run['status']} and has no samples yet; there is nothing to record"
        )
    data = recording_rrd(run, assemble(run, samples))
    name = _UNSAFE.sub("_", f"{run.get('problem_name') or 'run'}-{run_id}.rrd")
    return Response(
        data, media_type="application/octet-stream", headers={"Content-Disposition": f'attachment; filename="{name}"'}
    )
