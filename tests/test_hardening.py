"""Hardening against a real server: load, faults and their reports (issue 9).

* Load: many runs queued at once by several clients while WebSocket subscribers follow them;
  every run completes and every subscriber gets each of its runs' complete, ordered stream.
  The p95 of GET /api/runs during the load is printed (and written to out/soak.json), never
  asserted. `make test` runs a small version (40 runs, 4 clients, 10 subscribers);
  `make soak` (MPC_SOAK=1) the issue's (200 runs, 10 clients, 50 subscribers).
* Faults: a solver that hangs (the job timeout fires) and one that segfaults, from a test-only
  worker plugin (tests/plugins/fault_plugin.py); kill -9 of a worker mid-batch; kill -9 of the
  whole server mid-batch and mid-search, then a restart; a full store (a size-limited SQLite
  file, PRAGMA max_page_count). In each: no finished run is lost, no run stays running, and
  the API says why.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import psutil
from conftest import ROOT, read_stream, stream_samples, wait_batch, wait_run

SOAK = os.environ.get("MPC_SOAK") == "1"
PLUGINS = {"MPC_STUDIO_WORKER_PLUGINS": "fault_plugin", "PYTHONPATH": str(Path(__file__).parent / "plugins")}


def record(name: str, figures: dict[str, Any]) -> None:
    """Figures of a hardening test, printed and kept in out/soak.json (docs/reliability.md)."""
    print(f"{name}: {json.dumps(figures)}")
    path = ROOT / "out" / "soak.json"
    path.parent.mkdir(exist_ok=True)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        data = {}
    data[f"{name}{' (soak)' if SOAK else ''}"] = {**figures, "at": time.strftime("%Y-%m-%d %H:%M:%S")}
    path.write_text(json.dumps(data, indent=1, sort_keys=True))


def post_run(url: str, body: dict[str, Any]) -> str:
    r = httpx.post(f"{url}/api/runs", json=body, timeout=60)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def inline(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """dc_servo as an inline problem under another name (the fault plugin keys on names)."""
    doc = httpx.get(f"{_URL[0]}/api/problems/dc_servo", timeout=30).json()
    doc = doc.get("problem", doc)
    doc = {k: v for k, v in doc.items() if k != "variants"}
    doc["name"] = name
    return {"problem": doc, "overrides": overrides or {"simulation.duration": 100.0}}  # 1000 steps


_URL = [""]


def snapshot(url: str, ids: list[str]) -> dict[str, Any]:
    return {i: (httpx.get(f"{url}/api/runs/{i}", timeout=30).json(), httpx.get(f"{url}/api/runs/{i}/trajectory", timeout=60).json()) for i in ids}


def no_run_active(url: str) -> None:
    for status in ("running", "queued"):
        assert httpx.get(f"{url}/api/runs", params={"status": status}, timeout=30).json()["total"] == 0, status


# ----------------------------------------------------------------------------- load
def test_load_many_runs_clients_and_subscribers(make_server) -> None:
    n_runs, n_clients, n_subs, steps = (200, 10, 50, 300) if SOAK else (24, 3, 8, 100)
    srv = make_server()
    url = srv.url
    body = {"problem": "dc_servo:sine", "overrides": {"simulation.duration": steps / 10}}  # ts = 0.1 s
    ids: list[str] = []
    lock = threading.Lock()
    stop = threading.Event()
    latencies: list[float] = []

    def poll_list() -> None:  # a dashboard refreshing the runs list during the load
        with httpx.Client(base_url=url, timeout=30) as c:
            while not stop.is_set():
                t0 = time.perf_counter()
                r = c.get("/api/runs", params={"limit": 50})
                latencies.append(time.perf_counter() - t0)
                assert r.status_code == 200
                time.sleep(0.05)

    def client(n: int) -> None:
        with httpx.Client(base_url=url, timeout=60) as c:
            for _ in range(n):
                r = c.post("/api/runs", json=body)
                assert r.status_code == 202, r.text
                with lock:
                    ids.append(r.json()["id"])

    poller = threading.Thread(target=poll_list, daemon=True)
    poller.start()
    t0 = time.monotonic()
    with ThreadPoolExecutor(n_clients) as pool:
        list(pool.map(client, [n_runs // n_clients] * n_clients))
    queued_s = time.monotonic() - t0
    assert len(ids) == n_runs

    # subscribers: each follows its share of the runs, one after another, and several follow
    # the same run (the first runs, while they are live)
    async def subscribe(run_ids: list[str]) -> list[tuple[str, list[dict[str, Any]]]]:
        return [(rid, await read_stream(srv.ws_url, rid, timeout=600)) for rid in run_ids]

    async def all_subscribers() -> list[list[tuple[str, list[dict[str, Any]]]]]:
        shares = [ids[i::n_subs] for i in range(n_subs)]
        shares = [[ids[0], *s] if ids[0] not in s else s for s in shares]  # everyone follows run 0 as well
        return await asyncio.gather(*(subscribe(s) for s in shares))

    got = asyncio.run(all_subscribers())
    for rid in ids:
        wait_run(url, rid, timeout=600)
    stop.set()
    poller.join(10)
    elapsed = time.monotonic() - t0
    runs = {r: httpx.get(f"{url}/api/runs/{r}", timeout=30).json() for r in ids}
    assert all(r["status"] == "succeeded" and r["n_samples"] == steps for r in runs.values()), {r["status"] for r in runs.values()}
    streams, dropped = 0, 0
    for share in got:
        for rid, messages in share:
            samples, d = stream_samples(messages)
            assert [s["k"] for s in samples] == list(range(steps)), rid  # complete and in order
            assert messages[-1]["type"] == "end" and messages[-1]["status"] == "succeeded"
            streams += 1
            dropped += d
    p95 = statistics.quantiles(latencies, n=20)[-1] if len(latencies) >= 20 else max(latencies)
    record("load", {
        "runs": n_runs, "clients": n_clients, "subscribers": n_subs, "streams_checked": streams, "repeated_k_dropped": dropped,
        "steps_per_run": steps, "lost": 0, "queued_in_s": round(queued_s, 2), "all_done_in_s": round(elapsed, 1),
        "get_runs_requests": len(latencies), "get_runs_p50_ms": round(1000 * statistics.median(latencies), 1),
        "get_runs_p95_ms": round(1000 * p95, 1), "workers": 2,
    })


# ----------------------------------------------------------------------------- solver faults
def test_a_hanging_and_a_segfaulting_solver(make_server) -> None:
    """Both from the test-only plugin, on one server with a 3 s job timeout: the hung run ends
    as timeout, the crashed one as failed naming SIGSEGV; the runs beside them succeed and
    replacement workers take the next jobs."""
    srv = make_server(env={**PLUGINS, "MPC_STUDIO_JOB_TIMEOUT_S": "3"})
    _URL[0] = srv.url
    hung = post_run(srv.url, inline("fault_hang"))
    ok = post_run(srv.url, {"problem": "dc_servo"})  # on the other worker meanwhile
    # samples go out every 20 ms: how many precede the hang at step 151 depends on the
    # machine's speed (94 once the steps got faster), so wait for the first ones only
    run = wait_run(srv.url, hung, until=lambda r: r["status"] == "running" and r["n_samples"] > 0, timeout=30)
    seen = run["n_samples"]
    pid = run["info"]["worker_pid"]
    deadline = time.monotonic() + 20  # it computes up to step 150, then blocks in pause()
    while psutil.Process(pid).status() not in (psutil.STATUS_SLEEPING, psutil.STATUS_DISK_SLEEP):
        assert time.monotonic() < deadline, "the hung worker is not blocked"
        time.sleep(0.05)
    t0 = time.monotonic()
    run = wait_run(srv.url, hung, timeout=30)
    ended_after = time.monotonic() - t0
    assert run["status"] == "timeout" and "3 s" in run["error"], run
    assert seen <= run["n_samples"] <= 150  # the chunks sent before the hang are kept
    assert wait_run(srv.url, ok)["status"] == "succeeded"
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    record("hanging solver", {"timeout_s": 3, "ended_after_s": round(ended_after, 2), "samples_kept": run["n_samples"], "status": run["status"]})

    ids = [post_run(srv.url, {"problem": "dc_servo"}) for _ in range(2)]
    bad = post_run(srv.url, inline("fault_segv"))
    ids += [post_run(srv.url, {"problem": "dc_servo"}) for _ in range(2)]
    crashed = wait_run(srv.url, bad, timeout=60)
    assert crashed["status"] == "failed" and "SIGSEGV" in crashed["error"], crashed
    assert crashed["n_samples"] <= 150
    for rid in ids:
        assert wait_run(srv.url, rid)["status"] == "succeeded"
    log = srv.log_path.read_text(errors="replace")
    assert "Segmentation fault" in log and "fault_plugin.py" in log  # faulthandler: where it crashed
    no_run_active(srv.url)
    record("segfaulting solver", {"status": crashed["status"], "other_runs": len(ids), "other_runs_succeeded": len(ids)})


# ----------------------------------------------------------------------------- killed processes
BATCH = {"problem": "dc_servo:sine", "overrides": {"simulation.duration": 40.0}, "sweep": {"type": "grid", "grid": {"controller.weights.outputs.0": [0.05, 0.1, 0.2, 0.4], "controller.weights.input_rates.0": [0.05, 0.1]}}}


def test_kill9_of_a_worker_mid_batch(make_server) -> None:
    # batch members store their samples every 0.5 s by default; the 0.3 s members here would
    # store nothing before they end: chunks of 20 ms, so the victim dies with samples stored
    srv = make_server(env={"MPC_STUDIO_BATCH_CHUNK_INTERVAL_S": "0.02"})
    # the victim, member 3, runs 3000 steps (a 400-step member could end before the poll
    # below sees it running: it did once members stopped being validated twice)
    members = [{"controller.weights.outputs.0": w} for w in (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 6.4)]
    members[3]["simulation.duration"] = 300.0
    kill_batch = {**BATCH, "sweep": {"type": "list", "overrides": members}}
    b = httpx.post(f"{srv.url}/api/batches", json=kill_batch, timeout=60).json()
    _URL[0] = srv.url
    plain = post_run(srv.url, inline("fault_segv"))  # without the plugin setting: an ordinary dc_servo
    victim = b["runs"][3]
    run = wait_run(srv.url, victim, until=lambda r: r["status"] == "running" and r["n_samples"] > 10, timeout=120)
    os.kill(run["info"]["worker_pid"], signal.SIGKILL)
    batch = wait_batch(srv.url, b["id"], timeout=300)
    status = {m["id"]: m["status"] for m in batch["members"]}
    assert status.pop(victim) == "failed" and set(status.values()) == {"succeeded"}
    killed = httpx.get(f"{srv.url}/api/runs/{victim}").json()
    assert "SIGKILL" in killed["error"] and killed["n_samples"] > 10
    traj = httpx.get(f"{srv.url}/api/runs/{victim}/trajectory").json()
    assert traj["k"] == list(range(killed["n_samples"]))  # what it computed is kept, without gaps
    assert wait_run(srv.url, plain)["status"] == "succeeded"
    no_run_active(srv.url)
    record("kill -9 worker mid-batch", {"members": len(b["runs"]), "succeeded": len(status), "failed": 1, "lost": 0})


SEARCH = {
    "problem": "dc_servo",
    "overrides": {"simulation.duration": 60.0},
    "sweep": {"type": "search", "ranges": {"controller.weights.input_rates.0": [0.01, 10.0]}, "log": ["controller.weights.input_rates.0"], "trials": 200, "parallel": 1},
    "objective": {"metric": "iae"},
}


def test_kill9_of_the_server_mid_batch_and_mid_search(make_server, tmp_path: Path) -> None:
    data = tmp_path / "data"
    s1 = make_server(data_dir=data)
    # members of 3000 steps (about 1.6 s each, 8 on 2 workers): when 2 have finished, the
    # others are still running or queued at the kill (the 400-step ones could all end first)
    long_batch = {**BATCH, "overrides": {"simulation.duration": 300.0}}
    b = httpx.post(f"{s1.url}/api/batches", json=long_batch, timeout=60).json()
    search = httpx.post(f"{s1.url}/api/batches", json=SEARCH, timeout=60).json()
    # wait until some members are done and others are running
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        counts = httpx.get(f"{s1.url}/api/batches/{b['id']}").json()["counts"]
        if counts.get("succeeded", 0) >= 2:
            break
        time.sleep(0.1)
    assert s1.proc is not None
    workers = [p.pid for p in psutil.Process(s1.proc.pid).children(recursive=True)]
    done_before = [m["id"] for m in httpx.get(f"{s1.url}/api/batches/{b['id']}").json()["members"] if m["status"] == "succeeded"]
    before = snapshot(s1.url, done_before)
    search_before = httpx.get(f"{s1.url}/api/batches/{search['id']}").json()
    assert s1.stop(signal.SIGKILL) == -signal.SIGKILL
    def alive(pid: int) -> bool:
        try:
            return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    deadline = time.monotonic() + 15
    while any(alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    lingering = [p for p in workers if alive(p)]
    for p in lingering:  # clean up before failing
        os.kill(p, signal.SIGKILL)
    assert workers and not lingering, f"worker processes outlived a killed server: {lingering}"
    s2 = make_server(data_dir=data)
    assert snapshot(s2.url, done_before) == before  # finished members: unchanged, trajectories too
    batch = httpx.get(f"{s2.url}/api/batches/{b['id']}").json()
    assert batch["status"] == "finished" and batch["size"] == 8
    unfinished = [m for m in batch["members"] if m["status"] != "succeeded"]
    assert unfinished and all(m["status"] == "interrupted" and "server stopped" in m["error"] for m in unfinished)
    sb = httpx.get(f"{s2.url}/api/batches/{search['id']}").json()
    assert sb["status"] == "finished" and sb["search"]["stopped"] == "the server restarted during the search"
    assert sb["size"] == len(sb["members"]) >= len(search_before["members"])
    assert sb["search"]["done"] == len(sb["members"]) - 1
    no_run_active(s2.url)
    assert wait_run(s2.url, post_run(s2.url, {"problem": "dc_servo"}))["status"] == "succeeded"
    record("kill -9 server mid-batch", {
        "members": 8, "finished_before_kill": len(done_before), "unchanged_after_restart": len(done_before),
        "interrupted": len(unfinished), "search_trials_kept": sb["search"]["done"], "lost": 0,
    })


# ----------------------------------------------------------------------------- a full store
def test_a_full_store_refuses_new_work_and_keeps_what_it_has(make_server, tmp_path: Path) -> None:
    data = tmp_path / "data"
    env = {"MPC_STUDIO_SQLITE_MAX_PAGES": "250"}  # 1 MB
    s1 = make_server(env=env, data_dir=data)
    first = [post_run(s1.url, {"problem": "dc_servo"}) for _ in range(2)]
    for rid in first:
        assert wait_run(s1.url, rid)["status"] == "succeeded"
    before = snapshot(s1.url, first)
    long = {"problem": "dc_servo:sine", "overrides": {"simulation.duration": 200.0}}  # 2000 steps: about 0.3 MB each
    ids, refusal = [], None
    for _ in range(30):
        r = httpx.post(f"{s1.url}/api/runs", json=long, timeout=60)
        if r.status_code != 202:
            refusal = r
            break
        ids.append(r.json()["id"])
        time.sleep(0.3)
    assert refusal is not None, "the store never filled"
    assert refusal.status_code == 507 and refusal.json()["error"] == "store_full"
    assert "MPC_STUDIO_SQLITE_MAX_PAGES" in refusal.json()["detail"][0]["message"]
    runs = [wait_run(s1.url, rid, timeout=120) for rid in ids]
    failed = [r for r in runs if r["status"] == "failed"]
    assert failed and all("the store is full" in r["error"] and "Traceback" not in r["error"] for r in failed)
    for r in runs:  # what a run stored before the store filled is readable, without gaps
        traj = httpx.get(f"{s1.url}/api/runs/{r['id']}/trajectory", timeout=60).json()
        assert traj["k"] == list(range(r["n_samples"]))
    assert snapshot(s1.url, first) == before
    no_run_active(s1.url)
    assert httpx.get(f"{s1.url}/api/runs", timeout=30).status_code == 200
    r = httpx.post(f"{s1.url}/api/batches", json={"problem": "dc_servo", "sweep": {"type": "list", "overrides": [{}]}}, timeout=60)
    assert r.status_code == 507
    s1.stop()
    # a larger limit: the same store takes new work again
    s2 = make_server(env={"MPC_STUDIO_SQLITE_MAX_PAGES": "100000"}, data_dir=data)
    assert wait_run(s2.url, post_run(s2.url, {"problem": "dc_servo"}))["status"] == "succeeded"
    assert snapshot(s2.url, first) == before
    record("full store", {
        "max_pages": 250, "runs_accepted": len(ids), "failed_store_full": len(failed),
        "succeeded": sum(r["status"] == "succeeded" for r in runs), "refused_with": refusal.status_code, "lost": 0,
        "still_running": 0,
    })

