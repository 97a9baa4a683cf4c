"""The 3-D view (viser): which run it shows, its playback, and the scene as viser holds it.

- ``GET /api/viewer``: ``{"enabled", "url", "run", "clients", "k", "t", "samples", "live",
  "playing", "follow", "speed"}`` (``clients``: browsers connected to viser).
- ``PUT /api/viewer``: ``{"run": id}`` shows a run (404 unknown; 422 naming ``run`` when
  its problem has no scene); optional ``k`` (scrub to a sample), ``playing``, ``follow``
  and ``speed`` (0.25 .. 4) drive playback as viser's own panel does. 409 when viser is
  disabled.
- ``GET /api/viewer/poses``: the shown k and every scene node read back from viser's
  handles: ``{"run", "k", "nodes": {"/bodies/cart": {"position", "wxyz", "visible"},
  "/bodies/pole": {..., "points"}, "/predicted/cart": ..., ...}}``.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from ..views.viewer import SPEED_MAX, SPEED_MIN, Viewer, ViewerError

router = APIRouter(tags=["viewer"])

_KIND = {404: "not_found", 409: "conflict", 422: "invalid_request"}


class ViewerUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    run: str | None = Field(None, min_length=1, max_length=64, description="The run to show.")
    k: int | None = Field(None, ge=0, description="Show this sample (pauses playback and follow).")
    playing: bool | None = None
    follow: bool | None = Field(None, description="Show the newest sample as it arrives.")
    speed: float | None = Field(None, ge=SPEED_MIN, le=SPEED_MAX, description="Playback speed, x real time.")


def _viewer(request: Request) -> Viewer:
    return request.app.state.viewer


def _error(err: ViewerError) -> JSONResponse:
    error = "no_scene" if err.status == 422 and err.path == "run" else _KIND.get(err.status, "error")
    return JSONResponse(
        {"error": error, "detail": [{"path": err.path, "message": err.message}]}, status_code=err.status
    )


@router.get("/viewer")
def get_viewer(request: Request) -> dict[str, Any]:
    return _viewer(request).state()


@router.put("/viewer", response_model=None)
async def put_viewer(request: Request, body: ViewerUpdate) -> dict[str, Any] | JSONResponse:
    viewer = _viewer(request)
    try:
        if not viewer.enabled:
            raise ViewerError(409, "", "viser is disabled (MPC_STUDIO_VISER=false)")
        if body.run is not None:
            await viewer.show(body.run)
        if body.speed is not None:
            viewer.set_speed(body.speed)
        if body.follow is not None:
            viewer.set_follow(body.follow)
        if body.k is not None:
            viewer.scrub(body.k)
        if body.playing is not None:
            viewer.set_playing(body.playing)
    except ViewerError as err:
        return _error(err)
    return viewer.state()


@router.get("/viewer/poses", response_model=None)
def get_poses(request: Request) -> dict[str, Any] | JSONResponse:
    try:
        return _viewer(request).read_nodes()
    except ViewerError as err:
        return _error(err)
