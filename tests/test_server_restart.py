"""Stopping and restarting the server on the same data directory: finished runs stay exactly as
they were; runs that were queued or running read ``interrupted`` afterwards (SIGTERM: the
server marks them on the way out), never ``running``. SIGKILL of the server, where the next
start marks them, is in tests/test_hardening.py (mid-batch and mid-search)."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path
from typing import Any

import httpx
from conftest import read_stream, stream_samples, wait_batch, wait_run

LONG = {"problem": "dc_servo:sine", "overrides": {"simulation.duration": 2000.0}}  # 20000 steps


def post(url: str, body: dict[str, Any]) -> str:
    r = httpx.post(f"{url}/api/runs", json=body, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def snapshot(url: str, ids: list[str]) -> dict[str, Any]:
    out = {}
    for run_id in ids:
        run = httpx.get(f"{url}/api/runs/{run_id}", timeout=30).json()
        traj = httpx.get(f"{url}/api/runs/{run_id}/trajectory", timeout=30).json()
        out[run_id] = (run, traj)
    return out


def test_restart_keeps_finished_runs_and_interrupts_unfinished(make_server, tmp_path: Path) -> None:
    data = tmp_path / "data"
    env = {"MPC_STUDIO_WORKERS": "1"}  # one worker: one run running, the next queued
    s1 = make_server(env=env, data_dir=data)
    finished = [
        post(s1.url, {"problem": "dc_servo"}),
        post(s1.url, {"problem": "double_integrator:lqr_terminal"}),
        post(s1.url, {"problem": "mass_spring"}),
    ]
    r = httpx.post(f"{s1.url}/api/batches", json={"problem": "afti16", "sweep": {"type": "list", "overrides": [{}, {"controller.weights.input_rates": [1.0, 1.0]}]}})
    batch_id = r.json()["id"]
    finished += r.json()["runs"]
    for run_id in finished:
        wait_run(s1.url, run_id)
    wait_batch(s1.url, batch_id)
    # a failed run: its worker is killed while it runs
    failing = post(s1.url, LONG)
    run = wait_run(s1.url, failing, until=lambda r: r["status"] == "running" and r["n_samples"] > 0)
    pid = httpx.get(f"{s1.url}/api/runs/{failing}").json()["info"]["worker_pid"]
    os.kill(pid, signal.SIGKILL)
    assert wait_run(s1.url, failing)["status"] == "failed"
    finished.append(failing)
    cancelled = post(s1.url, LONG)
    wait_run(s1.url, cancelled, until=lambda r: r["n_samples"] > 0)
    httpx.delete(f"{s1.url}/api/runs/{cancelled}")
    assert wait_run(s1.url, cancelled)["status"] == "cancelled"
    finished.append(cancelled)
    statuses = [httpx.get(f"{s1.url}/api/runs/{i}").json()["status"] for i in finished]
    assert statuses.count("succeeded") == 5 and statuses.count("failed") == 1 and statuses.count("cancelled") == 1
    batch_before = httpx.get(f"{s1.url}/api/batches/{batch_id}").json()

    before = snapshot(s1.url, finished)
    # a long run keeps the worker busy; the next waits in the queue
    running = [post(s1.url, LONG)]
    queued = post(s1.url, LONG)
    for run_id in running:
        wait_run(s1.url, run_id, until=lambda r: r["status"] == "running" and r["n_samples"] > 100)
    assert httpx.get(f"{s1.url}/api/runs/{queued}").json()["status"] == "queued"
    code = s1.stop(signal.SIGTERM)
    assert code in (0, -signal.SIGTERM), s1.log()  # uvicorn re-raises the signal after a clean shutdown

    s2 = make_server(env=env, data_dir=data)
    after = snapshot(s2.url, finished)
    assert after == before  # statuses, timings, metrics, problems, full trajectories
    assert httpx.get(f"{s2.url}/api/batches/{batch_id}").json() == batch_before
    for run_id in [*running, queued]:
        run = httpx.get(f"{s2.url}/api/runs/{run_id}").json()
        assert run["status"] == "interrupted" and "server stopped" in run["error"] and run["finished_at"] is not None
        traj = httpx.get(f"{s2.url}/api/runs/{run_id}/trajectory").json()
        assert traj["k"] == list(range(run["n_samples"]))  # what was computed is kept, without gaps
        messages = asyncio.run(read_stream(s2.ws_url, run_id))
        assert messages[-1]["type"] == "end" and messages[-1]["status"] == "interrupted"
        assert len(stream_samples(messages)[0]) == run["n_samples"]
    assert all(httpx.get(f"{s2.url}/api/runs/{r}").json()["n_samples"] > 100 for r in running)
    assert httpx.get(f"{s2.url}/api/runs/{queued}").json()["n_samples"] == 0
    assert httpx.get(f"{s2.url}/api/runs", params={"status": "running"}).json()["total"] == 0

    # the restarted server runs new work as usual
    fresh = post(s2.url, {"problem": "dc_servo"})
    assert wait_run(s2.url, fresh)["status"] == "succeeded"
