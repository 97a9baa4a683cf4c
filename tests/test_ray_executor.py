"""The Ray executor (MPC_STUDIO_EXECUTOR=ray, server/jobs/ray_backend.py) against a real local
Ray head (`ray start --head`, conftest.ray_head) and a real server subprocess: a batch of 40
runs through the API, one member cancelled (DELETE /api/runs/{id}) and one whose Ray worker
process is killed (SIGKILL) mid-run; Ray retries that task once and the run completes with one
complete, ordered trajectory."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import httpx
import pytest
from conftest import read_stream, stream_samples, wait_batch, wait_run

from solvers import closed_loop, load_problem
from solvers.spec import apply_overrides

pytestmark = pytest.mark.distributed

LONG = 300.0  # s of dc_servo:sine: 3000 steps, a few seconds of running


def test_batch_of_40_on_ray_with_a_cancel_and_a_killed_worker(make_server, ray_head) -> None:
    s = make_server(env={"MPC_STUDIO_EXECUTOR": "ray", "MPC_STUDIO_RAY_ADDRESS": ray_head, "MPC_STUDIO_VISER": "false"})
    assert httpx.get(f"{s.url}/api/health", timeout=30).json()["executor"] == "ray"
    members = [{"controller.weights.input_rates": [0.05 + 0.01 * i]} for i in range(38)]
    # member 38, cancelled below, runs 30000 steps: it cannot end before the DELETE comes
    members += [{"simulation.duration": 10 * LONG}, {"simulation.duration": LONG + 0.1}]
    r = httpx.post(f"{s.url}/api/batches", json={"problem": "dc_servo:sine", "sweep": {"type": "list", "overrides": members}}, timeout=60)
    assert r.status_code == 202, r.text
    batch_id, ids = r.json()["id"], r.json()["runs"]
    assert len(ids) == 40
    cancel_id, kill_id = ids[38], ids[39]
    # kill the Ray worker of member 39 once it has streamed some samples
    run = wait_run(s.url, kill_id, timeout=120, until=lambda run: run["n_samples"] > 100)
    pid = int(run["info"]["worker_pid"])
    os.kill(pid, signal.SIGKILL)
    # cancel member 38 (queued or running)
    d = httpx.delete(f"{s.url}/api/runs/{cancel_id}", timeout=30)
    assert d.status_code in (200, 202), d.text
    batch = wait_batch(s.url, batch_id, timeout=600)
    counts = batch["counts"]
    assert counts.get("cancelled") == 1 and counts.get("succeeded") == 39, counts
    assert httpx.get(f"{s.url}/api/runs/{cancel_id}", timeout=30).json()["status"] == "cancelled"
    killed = httpx.get(f"{s.url}/api/runs/{kill_id}", timeout=30).json()
    assert killed["status"] == "succeeded", killed
    assert int(killed["info"]["worker_pid"]) != pid  # the retry ran in another worker process
    # the retried run's trajectory is complete and equal to a local run of the same problem
    traj = httpx.get(f"{s.url}/api/runs/{kill_id}/trajectory", timeout=60).json()
    problem = apply_overrides(load_problem("dc_servo:sine"), {"simulation.duration": LONG + 0.1})
    ref = closed_loop(problem).to_dict()
    assert len(traj["t"]) == len(ref["t"]) and traj["u"] == ref["u"]
    # every member's metrics are there, and they differ with the weights
    costs = [row["cost"] for row in batch["table"]["rows"][:38]]
    assert len(set(costs)) == 38
    # a subscriber to the retried run (after the fact) gets the complete, ordered stream once
    msgs = asyncio.run(read_stream(s.ws_url, kill_id, timeout=60))
    samples, _ = stream_samples(msgs)
    ks = [x["k"] for x in samples]
    assert ks == list(range(len(ref["t"])))


def test_ray_workers_write_the_store_when_they_can_reach_it() -> None:
    from server.config import Settings
    from server.service import ray_writes_store

    sqlite = {"executor": "ray", "data_dir": "/tmp/x"}
    assert ray_writes_store(Settings(**sqlite, ray_address="127.0.0.1:6379"))  # same machine, same file
    assert ray_writes_store(Settings(**sqlite, ray_address="localhost:6379"))
    assert not ray_writes_store(Settings(**sqlite, ray_address="10.0.0.7:6379"))  # another node: not the file
    assert not ray_writes_store(Settings(**sqlite, ray_address="auto"))
    pg = "postgresql+psycopg://u@db:5432/mpc"
    assert ray_writes_store(Settings(executor="ray", database_url=pg, ray_address="10.0.0.7:6379"))
    assert not ray_writes_store(Settings(executor="ray", database_url=pg, ray_address="10.0.0.7:6379", ray_store="api"))
    assert ray_writes_store(Settings(**sqlite, ray_address="10.0.0.7:6379", ray_store="direct"))


def test_live_update_and_timeout_on_ray(make_server, ray_head) -> None:
    # here the API stores what the Ray workers send (the batch test above has them write)
    env = {"MPC_STUDIO_EXECUTOR": "ray", "MPC_STUDIO_RAY_ADDRESS": ray_head, "MPC_STUDIO_RAY_STORE": "api"}
    s = make_server(env={**env, "MPC_STUDIO_VISER": "false", "MPC_STUDIO_JOB_TIMEOUT_S": "6"})
    # a live retune reaches the running task through its mailbox and is recorded (the run is
    # paced at 100 x real time: 2 s, time enough to retune it)
    r = httpx.post(f"{s.url}/api/runs", json={"problem": "dc_servo:sine", "overrides": {"simulation.duration": 200.0}, "pace": 100}, timeout=30)
    run_id = r.json()["id"]
    wait_run(s.url, run_id, timeout=120, until=lambda run: run["n_samples"] > 50)
    p = httpx.patch(f"{s.url}/api/runs/{run_id}/parameters", json={"overrides": {"controller.weights.outputs": [5.0, 0.0]}}, timeout=30)
    assert p.status_code in (200, 202), p.text
    done = wait_run(s.url, run_id, timeout=120)
    assert done["status"] == "succeeded" and done["changes"] and done["changes"][0]["overrides"] == {"controller.weights.outputs": [5.0, 0.0]}, done
    # each busy actor has one job queued behind its running one: members 0 and 1 run (3000
    # steps each), 2 and 3 wait on the actors, 4 and 5 in the supervisor. A queued one that is
    # cancelled never runs; one retuned while queued starts with the change at k = 0
    members = [{"simulation.duration": LONG}, {"simulation.duration": LONG + 0.1}]
    members += [{"simulation.duration": 20.0 + i} for i in range(4)]
    r = httpx.post(f"{s.url}/api/batches", json={"problem": "dc_servo:sine", "sweep": {"type": "list", "overrides": members}}, timeout=60)
    assert r.status_code == 202, r.text
    batch_id, ids = r.json()["id"], r.json()["runs"]
    for i in (2, 4):
        assert httpx.delete(f"{s.url}/api/runs/{ids[i]}", timeout=30).status_code in (200, 202)
    retune = {"controller.weights.outputs": [3.0, 0.0]}
    assert httpx.patch(f"{s.url}/api/runs/{ids[3]}/parameters", json={"overrides": retune}, timeout=30).status_code in (200, 202)
    batch = wait_batch(s.url, batch_id, timeout=300)
    assert batch["counts"] == {"cancelled": 2, "succeeded": 4}, batch["counts"]
    for i in (2, 4):
        run = httpx.get(f"{s.url}/api/runs/{ids[i]}", timeout=30).json()
        assert run["status"] == "cancelled" and run["n_samples"] == 0 and run["started_at"] is None, run
    run = httpx.get(f"{s.url}/api/runs/{ids[3]}", timeout=30).json()
    assert run["changes"] and run["changes"][0]["k"] == 0 and run["changes"][0]["overrides"] == retune, run
    assert run["status"] == "succeeded" and run["n_samples"] > 100
    # the cancelled queued job ended itself: no actor was killed and replaced for it
    pids = {httpx.get(f"{s.url}/api/runs/{ids[i]}", timeout=30).json()["info"]["worker_pid"] for i in (0, 1, 3, 5)}
    assert len(pids) == 2, pids
    # a job queued behind a long one is taken back for an actor that has gone idle: member 2
    # waits behind member 0 (30000 steps) and still ends while member 0 runs
    members = [{"simulation.duration": 10 * LONG}] + [{"simulation.duration": 20.0 + i} for i in range(5)]
    r = httpx.post(f"{s.url}/api/batches", json={"problem": "dc_servo:sine", "sweep": {"type": "list", "overrides": members}}, timeout=60)
    batch_id, ids = r.json()["id"], r.json()["runs"]
    moved = wait_run(s.url, ids[2], timeout=120)
    assert moved["status"] == "succeeded", moved
    # member 0 has not ended (its start may still be on its way: batch members report every 0.5 s)
    assert httpx.get(f"{s.url}/api/runs/{ids[0]}", timeout=30).json()["status"] in ("queued", "running")
    assert httpx.delete(f"{s.url}/api/runs/{ids[0]}", timeout=30).status_code in (200, 202)
    assert wait_batch(s.url, batch_id, timeout=120)["counts"] == {"cancelled": 1, "succeeded": 5}
    # the job timeout (6 s from the job's start) ends a run that takes too long, saying why
    t0 = time.monotonic()
    r = httpx.post(f"{s.url}/api/runs", json={"problem": "dc_servo:sine", "overrides": {"simulation.duration": 20000.0}}, timeout=30)
    late = wait_run(s.url, r.json()["id"], timeout=120)
    assert late["status"] == "timeout" and "timeout" in (late["error"] or "") and time.monotonic() - t0 < 90, late
    assert 0 < late["n_samples"] < 2_000_000  # it ran, and was stopped long before its end


class _Recorder:
    """Stands in for the outbox actor's handle: ``put.remote(msgs)`` records each call."""

    def __init__(self) -> None:
        self.calls: list[list] = []
        self.put = self

    def remote(self, msgs: list) -> None:
        self.calls.append(list(msgs))


def test_a_ray_task_batches_its_messages_and_puts_a_lonely_start_after_its_interval() -> None:
    from server.jobs.ray_backend import _RayConn

    # a short batch member: no outbox call at all, its messages go back with its return value
    box = _Recorder()
    conn = _RayConn({"id": "a", "chunk_interval_s": 0.5}, box, None)
    conn.send(("started", "a", {}))
    conn.send(("samples", "a", {"k_first": 0}, True))
    conn.send(("end", "a", {"status": "succeeded"}))
    assert box.calls == [] and [m[2][0] for m in conn.unsent()] == ["started", "samples", "end"]
    # a first step that takes long: the start is put on its own after the chunk interval, so
    # the job shows running (and its timeout counts) while it computes
    box = _Recorder()
    conn = _RayConn({"id": "b", "chunk_interval_s": 0.1}, box, None)
    conn.send(("started", "b", {}))
    deadline = time.monotonic() + 5
    while not box.calls and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [[m[1:] for m in call] for call in box.calls] == [[(0, ("started", "b", {}))]]
    # chunks go out at most once per interval, sequence-numbered; the end waits for the return
    time.sleep(0.12)
    conn.send(("samples", "b", {"k_first": 0}, True))
    conn.send(("samples", "b", {"k_first": 1}, True))  # within the interval: kept
    conn.send(("end", "b", {"status": "succeeded"}))
    assert [m[1] for m in box.calls[1]] == [1] and [m[1] for m in conn.unsent()] == [2, 3]
