"""Binding and auth: loopback by default; another address needs MPC_STUDIO_TOKEN, and with a
token every API and WebSocket request needs it (Bearer header, or ?token= for WebSocket)."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import httpx
import pytest
from conftest import ROOT, free_port, read_stream, wait_run
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from server.config import Settings

TOKEN = "s3cret-token"


def test_non_loopback_bind_without_token_is_refused(tmp_path) -> None:
    env = {"PATH": "/usr/bin:/bin", "MPC_STUDIO_HOST": "0.0.0.0", "MPC_STUDIO_PORT": str(free_port()), "MPC_STUDIO_DATA_DIR": str(tmp_path)}
    p = subprocess.run([sys.executable, "-m", "server.cli", "serve"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "binding 0.0.0.0 (not loopback) requires MPC_STUDIO_TOKEN" in p.stderr
    assert "Traceback" not in p.stderr and not (tmp_path / "mpc_studio.db").exists()  # nothing started


def test_settings_bind_rules(monkeypatch) -> None:
    import os

    for key in [k for k in os.environ if k.startswith("MPC_STUDIO_")]:
        monkeypatch.delenv(key)
    assert Settings().host == "127.0.0.1" and Settings().token == ""
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert Settings(host=host).token == ""
    for host in ("0.0.0.0", "10.1.2.3", "::", "example.org"):
        with pytest.raises(ValueError, match="requires MPC_STUDIO_TOKEN"):
            Settings(host=host)
        assert Settings(host=host, token="t").host == host


@pytest.fixture(scope="module")
def token_server(tmp_path_factory):
    from conftest import ServerProcess

    s = ServerProcess(tmp_path_factory.mktemp("auth") / "data", env={"MPC_STUDIO_TOKEN": TOKEN}).start()
    yield s
    s.stop()


GOOD = {"Authorization": f"Bearer {TOKEN}"}


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("GET", "/api/health", None),
        ("GET", "/api/problems", None),
        ("GET", "/api/problems/dc_servo", None),
        ("GET", "/api/schema", None),
        ("POST", "/api/problems/validate", {}),
        ("POST", "/api/problems/parse", {"toml": ""}),
        ("GET", "/api/runs", None),
        ("POST", "/api/runs", {"problem": "dc_servo"}),
        ("GET", "/api/runs/x", None),
        ("GET", "/api/runs/x/trajectory", None),
        ("DELETE", "/api/runs/x", None),
        ("PATCH", "/api/runs/x/parameters", {"overrides": {}}),
        ("POST", "/api/batches", {}),
        ("GET", "/api/batches/x", None),
        ("DELETE", "/api/batches/x", None),
    ],
)
def test_every_api_request_needs_the_token(token_server, method: str, path: str, body) -> None:
    url = f"{token_server.url}{path}"
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": TOKEN}, {"Authorization": f"Basic {TOKEN}"}):
        r = httpx.request(method, url, json=body, headers=headers)
        assert r.status_code == 401, (headers, r.text)
        assert r.json()["error"] == "unauthorized" and r.headers["www-authenticate"] == "Bearer"
    r = httpx.request(method, url, json=body, headers=GOOD)
    assert r.status_code != 401
    r = httpx.request(method, url, json=body, params={"token": TOKEN})  # download links
    assert r.status_code != 401


def test_the_token_is_checked_before_anything_else(token_server) -> None:
    u = f"{token_server.url}/api"
    for method, path, content in (("POST", "/runs", b'{"problem":'), ("GET", "/nope", None), ("PUT", "/runs", None), ("GET", "/runs?limit=0", None), ("POST", "/runs", b"x" * 3_000_000)):
        r = httpx.request(method, u + path, content=content, headers={"content-type": "application/json"})
        assert r.status_code == 401 and r.json()["error"] == "unauthorized", (method, path, r.status_code)
    r = httpx.post(f"{u}/runs", content=b'{"problem":', headers={"content-type": "application/json", **GOOD})
    assert r.status_code == 422 and r.json()["detail"][0]["message"].startswith("malformed JSON")
    assert httpx.get(f"{token_server.url}/openapi.json").status_code == 200  # the schema is public


def test_token_run_and_stream(token_server) -> None:
    assert httpx.get(f"{token_server.url}/api/problems", headers=GOOD).status_code == 200
    r = httpx.post(f"{token_server.url}/api/runs", json={"problem": "dc_servo"}, headers=GOOD)
    assert r.status_code == 202
    run_id = r.json()["id"]
    for query in ("", "?token=wrong"):
        with connect(f"{token_server.ws_url}/api/runs/{run_id}/stream{query}") as ws:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401
    messages = asyncio.run(read_stream(token_server.ws_url, run_id, token=TOKEN))
    assert messages[-1]["type"] == "end" and messages[-1]["status"] == "succeeded"
    assert wait_run(token_server.url, run_id, headers=GOOD)["n_samples"] == 80
    # a header works for clients that can set one
    with connect(f"{token_server.ws_url}/api/runs/{run_id}/stream", additional_headers=GOOD) as ws:
        first = json.loads(ws.recv(timeout=10))
        assert first["type"] == "samples" and first["samples"][0]["k"] == 0


def _all_routes() -> list[tuple[str, str, bool]]:
    """(method, path with ids filled in, is_websocket) of every /api route: the HTTP ones from
    the app's own OpenAPI document, the WebSocket ones from the API routers, so that a route
    added later is covered without editing a list here."""
    import importlib
    import pkgutil
    import re

    from fastapi.routing import APIWebSocketRoute

    from server import api
    from server.app import create_app

    doc = create_app(Settings(host="127.0.0.1", token="")).openapi()
    out = []
    for path, ops in doc["paths"].items():
        if path.startswith("/api"):
            out += [(m.upper(), re.sub(r"\{[^}]+\}", "x", path), False) for m in ops if m in ("get", "post", "put", "patch", "delete")]
    for info in pkgutil.iter_modules(api.__path__):  # every router module of server.api
        router = getattr(importlib.import_module(f"server.api.{info.name}"), "router", None)
        for route in router.routes if router is not None else []:
            if isinstance(route, APIWebSocketRoute):
                out.append(("WS", "/api" + re.sub(r"\{[^}]+\}", "x", route.path), True))
    return out


def test_the_token_covers_every_route_including_downloads_and_websockets(token_server) -> None:
    routes = _all_routes()
    assert any(ws for _, _, ws in routes) and any("recording" in p or "export" in p for _, p, _ in routes)
    for method, path, ws in routes:
        if ws:
            for query in ("", "?token=wrong"):
                with connect(f"{token_server.ws_url}{path}{query}") as conn:
                    with pytest.raises(ConnectionClosed) as closed:
                        conn.recv(timeout=10)
                    assert closed.value.rcvd is not None and closed.value.rcvd.code == 4401, (path, query)
            continue
        for headers, params in (({}, {}), ({"Authorization": "Bearer wrong"}, {}), ({}, {"token": "wrong"})):
            r = httpx.request(method, f"{token_server.url}{path}", headers=headers, params=params, json={} if method in ("POST", "PUT", "PATCH") else None)
            assert r.status_code == 401, (method, path, headers, params, r.status_code)
        r = httpx.request(method, f"{token_server.url}{path}", headers=GOOD, json={} if method in ("POST", "PUT", "PATCH") else None)
        assert r.status_code != 401 and r.status_code < 500, (method, path, r.status_code, r.text[:200])
    print(f"{len(routes)} routes checked")


@pytest.mark.parametrize("hostile", ["../../../../etc/passwd", "/etc/passwd", "..%2F..%2Fetc%2Fpasswd", "file:///etc/passwd", "dc_servo/../../etc/passwd"])
def test_no_route_reads_a_path_taken_from_the_request(token_server, hostile: str) -> None:
    """Every id and problem reference that looks like a file path is refused or not found; no
    response carries a file's contents."""
    seen = 0
    for method, path, ws in _all_routes():
        if ws or "x" not in path.split("/"):
            continue
        r = httpx.request(method, f"{token_server.url}{path.replace('/x', '/' + hostile, 1)}", headers=GOOD, json={} if method in ("POST", "PUT", "PATCH") else None)
        assert r.status_code in (404, 405, 422, 409), (method, path, r.status_code)
        assert "root:" not in r.text
        seen += 1
    for body in ({"problem": hostile}, {"problem": "dc_servo", "overrides": {"simulation.x0": hostile}}):
        r = httpx.post(f"{token_server.url}/api/runs", json=body, headers=GOOD)
        assert r.status_code == 422 and "root:" not in r.text
    assert seen >= 5
