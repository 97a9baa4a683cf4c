"""Shared fixtures: a real MPC Studio server (uvicorn in a subprocess on a free loopback port)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def problem_case(case: str) -> Any:
    """A library reference, optionally with ``|form`` for controller.solver_options.qp_form
    (e.g. ``dc_servo|sparse``): the parametrization the QP-form tests share."""
    from solvers import load_problem
    from solvers.spec import apply_overrides

    name, _, form = case.partition("|")
    problem = load_problem(name)
    return apply_overrides(problem, {"controller.solver_options.qp_form": form}) if form else problem


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``mpc-studio serve`` in a subprocess; ``url`` is http://127.0.0.1:<port>."""

    def __init__(self, data_dir: Path, env: dict[str, str] | None = None, host: str = "127.0.0.1") -> None:
        self.data_dir = data_dir
        self.extra_env = dict(env or {})
        self.host = host
        self.port = free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self.log_path = data_dir / f"server-{self.port}.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MPC_STUDIO_")}
        env.update({"MPC_STUDIO_DATA_DIR": str(self.data_dir), "MPC_STUDIO_WORKERS": "2", "MPC_STUDIO_HOST": self.host, "MPC_STUDIO_PORT": str(self.port)})
        env["MPC_STUDIO_VISER_PORT"] = "0"  # viser on a free loopback port: servers started together never collide
        env.update(self.extra_env)
        return env

    def start(self, timeout: float = 60.0) -> ServerProcess:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--log-level", "warning"], cwd=ROOT, env=self.env(), stdout=log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + timeout
        headers = {"Authorization": f"Bearer {self.extra_env['MPC_STUDIO_TOKEN']}"} if "MPC_STUDIO_TOKEN" in self.extra_env else {}
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log()}")
            try:
                if httpx.get(f"{self.url}/api/health", timeout=1.0, headers=headers).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"server did not come up in {timeout} s: {self.log()}")

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        code = self.proc.returncode
        self.proc = None
        return code

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-4000:]
        except OSError:
            return ""


# ---------------------------------------------------------------- client helpers
FINISHED = ("succeeded", "failed", "cancelled", "interrupted", "timeout")


def wait_run(url: str, run_id: str, timeout: float = 60.0, headers: dict[str, str] | None = None, until: Callable[[dict[str, Any]], bool] | None = None) -> dict[str, Any]:
    """Poll GET /api/runs/{id} until it is finished (or ``until(run)`` holds); the run."""
    deadline = time.monotonic() + timeout
    while True:
        run = httpx.get(f"{url}/api/runs/{run_id}", headers=headers, timeout=10).json()
        if (until(run) if until is not None else run["status"] in FINISHED):
            return run
        if time.monotonic() > deadline:
            raise AssertionError(f"run {run_id} still {run['status']} after {timeout} s ({run.get('n_samples')} samples)")
        time.sleep(0.05)


def wait_batch(url: str, batch_id: str, timeout: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        b = httpx.get(f"{url}/api/batches/{batch_id}", timeout=10).json()
        if b["status"] == "finished":
            return b
        if time.monotonic() > deadline:
            raise AssertionError(f"batch {batch_id} not finished after {timeout} s: {b['counts']}")
        time.sleep(0.1)


async def read_stream(ws_url: str, run_id: str, token: str | None = None, timeout: float = 60.0, on_message: Callable[[dict[str, Any]], Any] | None = None) -> list[dict[str, Any]]:
    """Every message of WS /api/runs/{id}/stream until the server closes it (the last is
    the end message). ``on_message`` may be a coroutine function."""
    import asyncio
    import inspect
    import json

    from websockets.asyncio.client import connect

    q = f"?token={token}" if token else ""
    out: list[dict[str, Any]] = []
    async with asyncio.timeout(timeout), connect(f"{ws_url}/api/runs/{run_id}/stream{q}", max_size=None, open_timeout=20) as ws:
        async for raw in ws:
            msg = json.loads(raw, parse_constant=_refuse_constant)  # strict JSON: no NaN
            out.append(msg)
            if on_message is not None:
                res = on_message(msg)
                if inspect.isawaitable(res):
                    await res
    return out


def _refuse_constant(name: str) -> Any:
    raise AssertionError(f"non-JSON constant {name} on the stream")


def stream_samples(messages: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """The samples of a stream with repeated k dropped (as a client must), checked to come in
    order; also the number dropped."""
    seen: list[dict[str, Any]] = []
    dropped = 0
    for m in messages:
        if m["type"] != "samples":
            continue
        ks = [s["k"] for s in m["samples"]]
        assert ks == sorted(ks) and len(set(ks)) == len(ks), f"a message out of order: {ks[:5]}..."
        for s in m["samples"]:
            if seen and s["k"] <= seen[-1]["k"]:
                dropped += 1
                continue
            seen.append(s)
    return seen, dropped


SAMPLE_ARRAYS = ("t", "k", "x", "y", "meas", "u", "ref", "md", "status", "iterations", "solve_time_s", "cost", "predicted_x", "predicted_u")


def assert_stream_equals_trajectory(messages: list[dict[str, Any]], traj: dict[str, Any]) -> list[dict[str, Any]]:
    """Each sample exactly once and in order (k = 0..n-1), the end message last, and the
    stream equal to the stored trajectory field by field (x_final from the end message)."""
    samples, _ = stream_samples(messages)
    assert [s["k"] for s in samples] == list(range(len(samples))), "samples missing"
    assert messages[-1]["type"] == "end" and sum(m["type"] == "end" for m in messages) == 1
    assert len(traj["k"]) == len(samples)
    for key in SAMPLE_ARRAYS:
        if traj[key] is None:  # predictions: left out when a step has none (as in Trajectory)
            assert key.startswith("predicted_") and any(s[key] is None for s in samples), key
        else:
            assert traj[key] == [s[key] for s in samples], key
    keys = sorted({k for s in samples for k in (s["info"] or {})})
    assert sorted(traj["info"]) == keys
    for key in keys:
        assert traj["info"][key] == [(s["info"] or {}).get(key) for s in samples], f"info.{key}"
    assert traj["events"] == [s["events"] or [] for s in samples]
    assert traj["x_final"] == messages[-1]["x_final"]
    return samples


@pytest.fixture
def make_server(tmp_path: Path) -> Iterator:
    """Factory: ``make_server(env={...})`` starts a server; all are stopped at teardown."""
    started: list[ServerProcess] = []

    def factory(env: dict[str, str] | None = None, data_dir: Path | None = None, host: str = "127.0.0.1") -> ServerProcess:
        s = ServerProcess(data_dir or tmp_path / "data", env, host)
        started.append(s)
        return s.start()

    yield factory
    for s in started:
        s.stop()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """One server (2 workers) shared by a test module."""
    s = ServerProcess(tmp_path_factory.mktemp("server") / "data").start()
    yield s
    s.stop()


# --- the browser: Debian's chromium driven by Playwright (never `playwright install`) ---
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
LOOPBACK = ("127.0.0.1", "localhost")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


class GuardedPage:
    """A page whose requests to any non-loopback host are aborted and recorded
    (``external``), with page errors recorded (``errors``); ``check()`` asserts both are
    empty."""

    def __init__(self, browser: Any, viewport: dict[str, int] | None = None, **context: Any) -> None:
        from urllib.parse import urlparse

        self.context = browser.new_context(viewport=viewport or {"width": 1400, "height": 900}, **context)
        self.page = self.context.new_page()
        self.external: list[str] = []
        self.errors: list[str] = []

        def guard(route: Any) -> None:
            if urlparse(route.request.url).hostname in LOOPBACK:
                route.continue_()
            else:
                self.external.append(route.request.url)
                route.abort()

        self.context.route("**/*", guard)
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))

    def check(self) -> None:
        assert self.external == [], f"the page tried non-loopback requests: {self.external}"
        assert self.errors == [], f"page errors: {self.errors}"

    def close(self) -> None:
        self.context.close()


@pytest.fixture
def guarded(browser: Any) -> Iterator[Callable[..., GuardedPage]]:
    """Factory of GuardedPage objects; each is checked (no external request, no page error)
    and closed at teardown."""
    made: list[GuardedPage] = []

    def factory(**kw: Any) -> GuardedPage:
        g = GuardedPage(browser, **kw)
        made.append(g)
        return g

    yield factory
    try:
        for g in made:
            g.check()
    finally:
        for g in made:
            g.close()


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[Any]:
    """A throwaway PostgreSQL cluster for the whole test run (tests/pg.py)."""
    from pg import PgCluster

    cluster = PgCluster().start()
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(params=["sqlite", "postgres"])
def store_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh, empty store database: an SQLite file, or a new database on the Postgres cluster."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'store.db'}"
    return request.getfixturevalue("pg_cluster").new_database()


@pytest.fixture(scope="session")
def ray_head() -> Iterator[str]:
    """A local Ray head for the whole test run (`ray start --head` on a free loopback port,
    2 CPUs, no dashboard, no usage stats): its GCS address. `ray stop` at the end."""
    ray_bin = str(Path(sys.executable).with_name("ray"))
    port = free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    cmd = [ray_bin, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
           "--disable-usage-stats", "--include-dashboard=false"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_bin, "stop", "--force"], capture_output=True, timeout=120, env=env)
