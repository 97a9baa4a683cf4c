# ruff: noqa: T201
"""Where a batch spends CPU: the API process against its workers.

    .venv/bin/python benchmarks/batch_cpu.py [--runs 100]

A real server (SQLite store in a temp directory) with 1 and then 2 local workers; after a
4-run warm-up, a dc_servo batch of ``--runs`` members. The psutil CPU times (user + system)
of the API process and of each worker over the batch are printed per run, beside the wall
time. Used to see how much of a run is the closed loop, the store writes and the API's share
(benchmarks/RESULTS.md, batch scaling).
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import httpx
import psutil

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def batch(url: str, n: int) -> None:
    grid = {"controller.weights.input_rates": [[0.05 + 0.001 * i] for i in range(n)]}
    with httpx.Client(base_url=url, timeout=30) as c:  # one keep-alive connection, as batch_scaling.py
        r = c.post("/api/batches", json={"problem": "dc_servo", "sweep": {"type": "grid", "grid": grid}}, timeout=120)
        bid = r.json()["id"]
        while any(  # the light run counts, as batch_scaling.py polls
            c.get("/api/runs", params={"batch": bid, "status": st, "limit": 1}).json()["total"] for st in ("queued", "running")
        ):
            time.sleep(0.1)


def cpu(p: psutil.Process) -> float:
    t = p.cpu_times()
    return t.user + t.system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100)
    n = ap.parse_args().runs
    for workers in (1, 2):
        port = free_port()
        url = f"http://127.0.0.1:{port}"
        env = {**os.environ, "MPC_STUDIO_DATA_DIR": tempfile.mkdtemp(), "MPC_STUDIO_PORT": str(port), "MPC_STUDIO_VISER": "false", "MPC_STUDIO_WORKERS": str(workers)}
        proc = subprocess.Popen([str(ROOT / ".venv/bin/mpc-studio"), "serve", "--log-level", "warning"], env=env, cwd=ROOT)
        try:
            while True:
                try:
                    if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.2)
            batch(url, 4)
            api = psutil.Process(proc.pid)
            kids = [c for c in api.children(recursive=True) if "spawn_main" in " ".join(c.cmdline())]
            a0, k0, t0 = cpu(api), [cpu(k) for k in kids], time.perf_counter()
            batch(url, n)
            wall = time.perf_counter() - t0
            a1, k1 = cpu(api), [cpu(k) for k in kids]
            per = 1e3 / n
            wk = [b - a for a, b in zip(k0, k1, strict=True)]
            print(
                f"{workers} worker(s): wall {wall:.2f} s for {n} runs; API process CPU {a1 - a0:.2f} s "
                f"({(a1 - a0) * per:.1f} ms/run); workers CPU {[round(w, 2) for w in wk]} s ({sum(wk) * per:.1f} ms/run)"
            )
        finally:
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
