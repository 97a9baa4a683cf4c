"""C bundles through the server (GET /api/runs/{id}/export.zip, a worker job) and the CLI
(`mpc-studio export`): the same problem and trajectory give the same bundle; controllers
without an exporter are refused naming the field."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import httpx
from conftest import ROOT, wait_run


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "server.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=600)


def post_run(server, problem: str, **overrides) -> dict:
    r = httpx.post(f"{server.url}/api/runs", json={"problem": problem, "overrides": overrides}, timeout=30)
    assert r.status_code == 202, r.text
    return wait_run(server.url, r.json()["id"], timeout=120)


def test_refusals_name_the_field(server) -> None:
    assert httpx.get(f"{server.url}/api/runs/nope/export.zip", timeout=30).status_code == 404
    run = post_run(server, "dc_servo", **{"controller.solver": "lp", "controller.solver_options": {}})
    r = httpx.get(f"{server.url}/api/runs/{run['id']}/export.zip", timeout=60)
    assert r.status_code == 422
    item = r.json()["detail"][0]
    assert item["path"] == "controller.solver" and "linear osqp" in item["message"] and "lp" in item["message"]


def test_cli_refuses_and_exits_2(tmp_path: Path) -> None:
    out = run_cli("export", "quadrotor", "--out", str(tmp_path / "q.zip"))
    assert out.returncode == 2 and "controller.solver" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "q.zip").exists()
    bad = tmp_path / "bad.json"
    bad.write_text('{"nothing": 1}')
    out = run_cli("export", "dc_servo", "--trajectory", str(bad), "--out", str(tmp_path / "d.zip"))
    assert out.returncode == 2 and "--trajectory" in out.stderr


def test_server_zip_equals_the_cli_bundle(server, tmp_path: Path) -> None:
    run = post_run(server, "dc_servo")
    r = httpx.get(f"{server.url}/api/runs/{run['id']}/export.zip", timeout=600)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip" and 'filename="mpc_dc_servo.zip"' in r.headers["content-disposition"]
    traj = httpx.get(f"{server.url}/api/runs/{run['id']}/trajectory", timeout=60).json()
    (tmp_path / "problem.json").write_text(json.dumps(run["problem"]))
    (tmp_path / "run.json").write_text(json.dumps(traj))
    out = run_cli("export", str(tmp_path / "problem.json"), "--trajectory", str(tmp_path / "run.json"), "--out", str(tmp_path / "cli.zip"))
    assert out.returncode == 0, out.stderr
    server_zip = zipfile.ZipFile(io.BytesIO(r.content))
    cli_zip = zipfile.ZipFile(tmp_path / "cli.zip")
    assert server_zip.namelist() == cli_zip.namelist()
    names = server_zip.namelist()
    assert "mpc_dc_servo/include/mpc.h" in names and "mpc_dc_servo/test_vectors.csv" in names
    assert any(n.startswith("mpc_dc_servo/src/") and n.endswith(".c") for n in names)
    for name in names:
        assert server_zip.read(name) == cli_zip.read(name), name
    # the test vectors are the run's: its measurements and inputs
    rows = server_zip.read("mpc_dc_servo/test_vectors.csv").decode().splitlines()
    assert len(rows) == 1 + run["n_samples"]
    first = [float(v) for v in rows[1].split(",")]
    assert first[0] == traj["t"][0] and first[-1] == traj["u"][0][-1]
