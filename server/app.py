"""``create_app(settings)``: the FastAPI application.

The API process validates, schedules, stores and streams; every computation runs as a job in
a worker process (server.jobs). Errors are mapped in one place: an invalid problem or request
is a 422 whose body names each field path, an unknown resource a 404, an oversize body a
413, a missing token a 401 - never a traceback.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from sqlalchemy.exc import OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from solvers import ProblemError

from .api import analyses, batches, exports, problems, recordings, runs, stream, viewer
from .api.auth import TokenAuth, require_token
from .api.schemas import STREAM_MESSAGES
from .config import Settings
from .service import RunService
from .store import FULL_MESSAGE, Store, is_store_full
from .streams import Hub
from .views.viewer import Viewer

log = logging.getLogger("mpc_studio")

#: the studio's static files (ES modules, no build step)
FRONTEND = Path(__file__).resolve().parents[1] / "frontend"


def _plotly_bundle() -> Path:
    """plotly.js as shipped inside the plotly Python package (no CDN)."""
    import plotly

    return Path(plotly.__file__).resolve().parent / "package_data" / "plotly.min.js"

DESCRIPTION = """MPC Studio's simulation server.

Runs execute in supervised worker processes; `WS /api/runs/{id}/stream` sends a late
subscriber the samples already computed, then the live ones, then one `end` message. The
stream messages are the `SamplesMessage`, `ChangeMessage`, `UpdateErrorMessage` and
`EndMessage` schemas below.
When a token is configured, send `Authorization: Bearer <token>` (or `?token=` where a
browser cannot set headers)."""


class BodyLimit:
    """Refuse request bodies over ``limit`` bytes with a 413 JSON error: by Content-Length at
    once, and for bodies without one (chunked) by reading at most ``limit`` bytes before the
    app sees any of it (the app then gets the buffered body)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = None
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                length = int(value) if value.isdigit() else None
                if length is not None and length > self.limit:
                    await self._refuse(send)
                    return
        if length is not None or scope.get("method") in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)  # the server stops at Content-Length
            return
        parts: list[bytes] = []
        seen = 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":  # disconnected
                return
            body = msg.get("body", b"")
            seen += len(body)
            if seen > self.limit:
                await self._refuse(send)
                return
            parts.append(body)
            if not msg.get("more_body", False):
                break
        buffered: Message | None = {"type": "http.request", "body": b"".join(parts), "more_body": False}

        async def replay() -> Message:
            nonlocal buffered
            if buffered is not None:
                msg, buffered = buffered, None
                return msg
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Send) -> None:
        resp = JSONResponse(
            {"error": "body_too_large", "detail": [{"path": "", "message": f"the request body exceeds {self.limit} bytes (MPC_STUDIO_MAX_BODY_BYTES)"}]},
            status_code=413,
            headers={"Connection": "close"},
        )
        await resp({"type": "http"}, _noop_receive, send)


async def _noop_receive() -> Message:
    return {"type": "http.disconnect"}


def _validation_items(exc: RequestValidationError) -> list[dict[str, str]]:
    items = []
    for e in exc.errors():
        loc = [str(p) for p in e.get("loc", ()) if p not in ("body",)]
        msg = e.get("msg", "invalid")
        if e.get("type") == "json_invalid":
            msg = f"malformed JSON: {e.get('ctx', {}).get('error', msg)}"
            loc = []
        elif e.get("type") == "extra_forbidden":
            msg = f"unknown field {loc[-1]!r}" if loc else "unknown field"
        items.append({"path": ".".join(loc), "message": msg})
    return items


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        store = Store(settings.db_url)
        interrupted = store.interrupt_unfinished()
        if interrupted:
            log.warning("marked %d runs interrupted (queued or running when the server stopped)", interrupted)
        service = RunService(settings, store, Hub())
        app.state.service = service
        service.start()
        app.state.viewer = Viewer(settings, service)  # the viser 3-D view, loopback only
        try:
            app.state.viewer.start()
        except Exception:
            log.exception("viser did not start: the 3-D view is disabled")
        try:
            yield
        finally:
            app.state.viewer.stop()
            service.stop()
            store.close()

    app = FastAPI(title="MPC Studio", version="0.1.0", description=DESCRIPTION, lifespan=lifespan, docs_url="/docs", openapi_url="/openapi.json")
    app.state.settings = settings
    deps = [Depends(require_token)]
    for r in (problems.router, runs.router, batches.router, analyses.router, recordings.router, viewer.router, exports.router):
        app.include_router(r, prefix="/api", dependencies=deps)
    app.include_router(stream.router, prefix="/api")

    @app.get("/api/health", tags=["health"], dependencies=deps)
    def health(request: Request) -> dict[str, Any]:
        return {"status": "ok", "workers": settings.workers, "executor": settings.executor}

    # the studio: static ES modules from frontend/, plotly's bundle from the installed package
    if FRONTEND.is_dir():
        app.mount("/studio", StaticFiles(directory=FRONTEND, html=True), name="studio")

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    def plotly_js() -> FileResponse:
        return FileResponse(_plotly_bundle(), media_type="text/javascript")

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/studio/" if FRONTEND.is_dir() else "/docs")

    @app.exception_handler(ProblemError)
    async def problem_error(_: Request, exc: ProblemError) -> JSONResponse:
        return JSONResponse({"error": "invalid_problem", "detail": exc.as_list()}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def request_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"error": "invalid_request", "detail": _validation_items(exc)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = {401: "unauthorized", 404: "not_found", 405: "method_not_allowed", 409: "conflict"}.get(exc.status_code, "error")
        return JSONResponse({"error": kind, "detail": [{"path": "", "message": str(exc.detail)}]}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(OperationalError)
    async def store_error(_: Request, exc: OperationalError) -> JSONResponse:
        """The database refused: full (507, nothing was created) or unreachable (503)."""
        if is_store_full(exc):
            return JSONResponse({"error": "store_full", "detail": [{"path": "", "message": FULL_MESSAGE}]}, status_code=507)
        log.error("store error: %s", exc)
        return JSONResponse({"error": "store_unavailable", "detail": [{"path": "", "message": f"the store is unavailable: {exc.orig}"}]}, status_code=503)

    @app.exception_handler(Exception)
    async def internal_error(_: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error")
        return JSONResponse({"error": "internal", "detail": [{"path": "", "message": f"{type(exc).__name__}: {exc}"}]}, status_code=500)

    original_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = original_openapi()
        comps = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in STREAM_MESSAGES:
            comps[model.__name__] = model.model_json_schema(ref_template="#/components/schemas/{model}")
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    app.add_middleware(TokenAuth, token=settings.token)  # outside BodyLimit: 401 before 413
    if settings.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=[o.strip() for o in settings.cors_origins.split(",") if o.strip()], allow_methods=["*"], allow_headers=["*"])
    return app
