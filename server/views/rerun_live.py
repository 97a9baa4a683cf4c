"""An opt-in live rerun view of a run: ``mpc-studio rerun-live RUN_ID``.

A client of the studio server, not part of it: it reads the run record (GET
/api/runs/{id}), subscribes to WS /api/runs/{id}/stream and logs every samples message
through :class:`server.views.recording.RunLogger` as it arrives, so the live recording
has the same entities and rows as the run's downloaded .rrd (GET
/api/runs/{id}/recording.rrd). The samples go to a rerun gRPC server
(``rr.RecordingStream.serve_grpc``) with the web viewer next to it
(``rr.serve_web_viewer``), or, with ``save``, into an .rrd file (no listener at all).

Outside the offline guarantee, and so opt-in (nothing in the studio server starts it):
rerun-sdk 0.41 binds both servers to every interface (0.0.0.0; there is no host
argument), and the viewer page it serves makes external requests of its own (web fonts,
a release check, telemetry). See docs/recordings.md for how to restrict it.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .recording import RunLogger

# numpy and rerun load inside the functions: the CLI imports this module for its defaults
# before `serve` has set the BLAS thread variables (server/cli.py)
DEFAULT_SERVER = "http://127.0.0.1:8000"
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
#: the live path of the scene is logged again at most this often (s); it is static data
#: that grows with the run, so every batch would resend it whole
PATH_INTERVAL_S = 1.0


class LiveError(Exception):
    """Something the user can fix (server unreachable, no such run, wrong token)."""


class LiveLogger:
    """Logs the messages of a run's stream into a RecordingStream, like the .rrd download.

    ``run`` is the run record; ``fetch_run`` (optional) reads it again, for a run that was
    still queued (no signal names yet) when the stream began. :meth:`handle` takes one
    message and is True after the end message."""

    def __init__(self, rec: Any, run: dict[str, Any], fetch_run: Callable[[], dict[str, Any]] | None = None) -> None:
        self.rec, self.run, self.fetch_run = rec, dict(run), fetch_run
        self.logger: RunLogger | None = None
        self.next_k = 0
        self.pending: list[dict[str, Any]] = []  # changes before the first samples
        self.ended = False
        self._paths_at = 0.0

    def _start(self) -> RunLogger:
        from .recording import RunLogger

        if self.logger is None:
            if not (self.run.get("info") or {}).get("names") and self.fetch_run is not None:
                self.run = dict(self.fetch_run())
            info = self.run.get("info") or {}
            self.logger = RunLogger(self.rec, self.run, {**info, "problem": self.run.get("problem")})
            self.logger.log_document()
            self.logger.log_changes([*(self.run.get("changes") or []), *self.pending])
        return self.logger

    def handle(self, msg: dict[str, Any]) -> bool:
        kind = msg.get("type")
        if kind == "samples":
            fresh = [s for s in msg.get("samples") or [] if isinstance(s, dict) and s.get("k", -1) >= self.next_k]
            if fresh:
                from ..api.runs import assemble  # the transpose the .rrd download uses

                logger = self._start()
                batch = assemble(self.run, fresh)
                logger.log_batch(batch)
                self.next_k = int(fresh[-1]["k"]) + 1
                now = time.monotonic()
                if now - self._paths_at >= PATH_INTERVAL_S:
                    self._paths_at = now
                    logger.log_paths()
        elif kind == "change":
            if self.logger is None:
                self.pending.append(msg)
            else:
                self.logger.log_changes([msg])
        elif kind == "end":
            logger = self._start()
            for key in ("status", "error", "metrics", "x_final"):
                if key in msg:
                    self.run[key] = msg[key]
            logger.finish()
            self.ended = True
        elif kind == "error":
            detail = "; ".join(str(d.get("message")) for d in msg.get("detail") or [] if isinstance(d, dict))
            raise LiveError(detail or str(msg.get("error") or "the stream reported an error"))
        return self.ended


def _urls(server: str) -> tuple[str, str]:
    """(http base, ws base) of a server URL ``http[s]://host:port``."""
    parts = urllib.parse.urlsplit(server.rstrip("/"))
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise LiveError(f"--server expects http://host:port or https://host:port, got {server!r}")
    base = f"{parts.scheme}://{parts.netloc}{parts.path}"
    return base, ("wss" if parts.scheme == "https" else "ws") + base[len(parts.scheme) :]


def fetch_run(server: str, run_id: str, token: str = "") -> dict[str, Any]:
    """GET /api/runs/{id}; LiveError for an unreachable server, a wrong token, no such run."""
    base, _ = _urls(server)
    req = urllib.request.Request(f"{base}/api/runs/{urllib.parse.quote(run_id, safe='')}")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:  # noqa: S310 (http(s) only, checked above)
            out: dict[str, Any] = json.loads(resp.read())
            return out
    except urllib.error.HTTPError as err:
        if err.code == 404:
            raise LiveError(f"no run {run_id!r} on {base}") from None
        if err.code == 401:
            raise LiveError(f"{base} wants a token (--token or MPC_STUDIO_TOKEN)") from None
        raise LiveError(f"{base} answered {err.code} for run {run_id!r}") from None
    except (urllib.error.URLError, OSError) as err:
        reason = getattr(err, "reason", err)
        raise LiveError(f"cannot reach {base}: {reason}") from None


async def follow(
    server: str,
    run_id: str,
    on_message: Callable[[dict[str, Any]], bool],
    token: str = "",
    timeout: float | None = None,
) -> None:
    """Read WS /api/runs/{id}/stream until ``on_message`` says the run ended or the server
    closes the connection."""
    try:
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosedError, InvalidHandshake
    except ImportError:  # pragma: no cover - installed with the server's WebSocket support
        raise LiveError("the live viewer needs the websockets package (pip install websockets)") from None
    _, ws_base = _urls(server)
    headers = {"Authorization": f"Bearer {token}"} if token else None
    url = f"{ws_base}/api/runs/{urllib.parse.quote(run_id, safe='')}/stream"
    try:
        async with asyncio.timeout(timeout), connect(url, max_size=None, additional_headers=headers) as ws:
            async for raw in ws:
                if on_message(json.loads(raw)):
                    return
    except ConnectionClosedError as err:
        code = err.rcvd.code if err.rcvd is not None else None
        if code == 4401:
            raise LiveError(f"{server} refused the stream: missing or wrong token") from None
        raise LiveError(f"the stream of run {run_id!r} closed early ({code or 'no close frame'})") from None
    except (InvalidHandshake, OSError) as err:
        raise LiveError(f"cannot open the stream of run {run_id!r}: {err}") from None
    except TimeoutError:
        raise LiveError(f"the run did not end within {timeout} s") from None


def viewer_url(web_port: int, grpc_uri: str) -> str:
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_uri, safe='')}"


def run_live(
    run_id: str,
    server: str = DEFAULT_SERVER,
    token: str = "",
    web_port: int = DEFAULT_WEB_PORT,
    grpc_port: int = DEFAULT_GRPC_PORT,
    save: Path | None = None,
    print_: Callable[[str], Any] = print,
    keep_serving: bool = True,
) -> dict[str, Any]:
    """Follow a run into a live viewer (or into ``save``); the final run record as logged.

    The run record is read first, so a wrong server, token or run id fails before any port
    is opened. With a viewer and ``keep_serving``, the viewer stays up after the run ends
    until Ctrl-C."""
    import rerun as rr

    from .recording import new_stream

    run = fetch_run(server, run_id, token)
    rec = new_stream(run)
    live = LiveLogger(rec, run, fetch_run=lambda: fetch_run(server, run_id, token))
    try:
        if save is not None:
            rec.save(str(save))
        else:
            uri = rec.serve_grpc(grpc_port=grpc_port)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
            print_(f"rerun viewer: {viewer_url(web_port, uri)}")
            print_(
                f"  (gRPC {uri}; both listen on ALL interfaces, port {web_port} and {grpc_port}, and the viewer "
                "page makes external requests of its own: outside the offline guarantee, see docs/recordings.md)"
            )
        print_(f"following run {run_id} ({run.get('problem_name')}, {run.get('status')}) on {server}")
        try:
            asyncio.run(follow(server, run_id, live.handle, token))
        except KeyboardInterrupt:
            print_("interrupted")
            return live.run
        rec.flush()
        n = live.logger.n if live.logger is not None else 0
        print_(f"run {run_id} {live.run.get('status')}: {n} samples logged")
        if save is not None:
            print_(f"wrote {save}")
        elif keep_serving:
            print_("the viewer stays up until Ctrl-C")
            try:
                threading.Event().wait()
            except KeyboardInterrupt:
                pass
        return live.run
    finally:
        rec.disconnect()
