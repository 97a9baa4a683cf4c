"""Rerun recordings: GET /api/runs/{id}/recording.rrd read back with rerun.chunk.RrdReader
(entity names, row counts, exact values against the stored trajectory, the scene's shapes,
transforms and paths), the 404 and 409 cases, recording_rrd on a trajectory straight from
solvers.closed_loop, and the live logger (``mpc-studio rerun-live``) against the download."""

from __future__ import annotations

import asyncio
import math
import re
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import rerun.chunk
from conftest import ROOT, free_port, read_stream, wait_run

from problems import library_path
from server.views.recording import SOLVER_SERIES, application_id, quaternion_xyzw, recording_rrd

SUMMARY_LINE = re.compile(r"^(\S+)\s+rows=(\d+)\s+static=(True|False)\s+timelines=\[(.*?)\]\s+cols=\[(.*)\]$")


def read_rrd(path: Path) -> tuple[Any, rerun.chunk.ChunkStore, Counter[str], set[str]]:
    """The file's recording entry, its store, the rows per time-varying entity (summed over
    chunks) and the static entities."""
    reader = rerun.chunk.RrdReader(path)
    (entry,) = reader.recordings()
    store = reader.store()
    rows: Counter[str] = Counter()
    static: set[str] = set()
    for line in store.summary().splitlines():
        m = SUMMARY_LINE.match(line.strip())
        assert m, line
        entity, n, is_static, timelines = m.group(1), int(m.group(2)), m.group(3) == "True", m.group(4)
        if is_static:
            static.add(entity)
        else:
            assert set(re.findall(r"'([^']+)'", timelines)) == {"step", "sim_time"}, line
            rows[entity] += n
    return entry, store, rows, static


def column(store: rerun.chunk.ChunkStore, entity: str, component: str) -> dict[int, Any]:
    """{step: value} of one component of a time-varying entity."""
    out: dict[int, Any] = {}
    for chunk in store.stream():
        if chunk.entity_path == entity and not chunk.is_static:
            d = chunk.to_record_batch().to_pydict()
            out.update(zip(d["step"], d[component], strict=True))
    return out


def static_values(store: rerun.chunk.ChunkStore, entity: str) -> dict[str, Any]:
    """{component: value} of a static entity, the last logged (static data may be logged
    again, replacing it)."""
    rows: list[tuple[bytes, str, Any]] = []
    for chunk in store.stream():
        if chunk.entity_path == entity and chunk.is_static:
            d = chunk.to_record_batch().to_pydict()
            ids = d.pop("rerun.controls.RowId")
            rows += [(ids[i], comp, vals[i]) for comp, vals in d.items() for i in range(len(ids))]
    return {comp: value for _, comp, value in sorted(rows, key=lambda r: r[0])}


def contents(store: rerun.chunk.ChunkStore) -> dict[str, list[str]]:
    """Every time-varying row of a store, as text ({entity: sorted rows}), to compare two
    recordings whatever their chunking."""
    out: dict[str, list[str]] = defaultdict(list)
    for chunk in store.stream():
        if chunk.is_static:
            continue
        d = chunk.to_record_batch().to_pydict()
        d.pop("rerun.controls.RowId", None)
        keys = sorted(d)
        for i in range(len(d["step"])):
            out[chunk.entity_path].append(repr([(k, d[k][i]) for k in keys]))
    return {e: sorted(v) for e, v in out.items()}


def scene_entities(traj: dict[str, Any]) -> set[str]:
    """The time-varying scene entities: one per body, when the samples have poses."""
    if not traj.get("poses"):
        return set()
    return {f"/scene/{b['name']}" for b in traj["problem"]["scene"]["bodies"]}


def expected_scalar_entities(traj: dict[str, Any]) -> set[str]:
    names = traj["names"]
    out = {f"/states/{n}" for n in names["states"]}
    out |= {f"/outputs/{n}" for n in names["outputs"]} | {f"/references/{n}" for n in names["outputs"]}
    out |= {f"/inputs/{n}" for n in names["inputs"]} | {f"/measurements/{n}" for n in names["measurements"]}
    out |= {f"/disturbances/{n}" for n in names["measured_disturbances"]}
    out |= {f"/solver/{k}" for k in SOLVER_SERIES} | {f"/info/{k}" for k in traj["info"]}
    return out


def check_recording(path: Path, run: dict[str, Any], traj: dict[str, Any]) -> Counter[str]:
    n = len(traj["t"])
    entry, store, rows, static = read_rrd(path)
    assert entry.application_id == application_id(run) and entry.recording_id == run["id"]
    scalar = expected_scalar_entities(traj)
    preds = {f"/predictions/states/{s}" for s in traj["names"]["states"]} | {
        f"/predictions/inputs/{s}" for s in traj["names"]["inputs"]
    }
    text = {e for e in ("/events", "/changes", "/solver/status") if e in rows}
    scene = scene_entities(traj)
    assert set(rows) == scalar | preds | text | scene, set(rows) ^ (scalar | preds | text | scene)
    for entity in scalar | preds | scene:
        assert rows[entity] == n, (entity, rows[entity], n)  # one row per sample
    assert "/run" in static and "/states/" + traj["names"]["states"][0] in static  # summary, series names
    # exact values against the trajectory
    u0 = traj["names"]["inputs"][0]
    u = column(store, f"/inputs/{u0}", "Scalars:scalars")
    assert u[10] == [traj["u"][10][0]]  # the exact float
    assert sorted(u) == traj["k"]
    x0 = traj["names"]["states"][0]
    assert column(store, f"/states/{x0}", "Scalars:scalars")[n - 1] == [traj["x"][n - 1][0]]
    times = column(store, "/solver/solve_time_s", "sim_time")
    assert math.isclose(times[10].total_seconds(), traj["t"][10], abs_tol=1e-9)
    # the prediction at step 10 is a strip of (t_10 + j ts, predicted x_j) over the horizon
    (strip,) = column(store, f"/predictions/states/{x0}", "LineStrips2D:strips")[10]
    assert [p[1] for p in strip] == pytest.approx([row[0] for row in traj["predicted_x"][10]], rel=1e-6, abs=1e-6)
    assert strip[1][0] == pytest.approx(traj["t"][10] + traj["ts"], rel=1e-6)
    return rows


def test_recording_download(server, tmp_path: Path) -> None:
    api = f"{server.url}/api"
    r = httpx.post(f"{api}/runs", json={"problem": "dc_servo"}, timeout=30)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    assert wait_run(server.url, run_id)["status"] == "succeeded"
    run = httpx.get(f"{api}/runs/{run_id}", timeout=30).json()
    traj = httpx.get(f"{api}/runs/{run_id}/trajectory", timeout=30).json()
    r = httpx.get(f"{api}/runs/{run_id}/recording.rrd", timeout=60)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    assert r.headers["content-disposition"] == f'attachment; filename="dc_servo-{run_id}.rrd"'
    path = tmp_path / f"dc_servo-{run_id}.rrd"
    path.write_bytes(r.content)
    assert len(traj["t"]) == run["n_samples"] == 80
    rows = check_recording(path, run, traj)
    assert {
        "/inputs/V",
        "/states/thetaL",
        "/outputs/thetaL_out",
        "/references/thetaL_out",
        "/solver/iterations",
        "/info/primal_residual",
    } <= set(rows)
    assert "/events" not in rows  # a linear plant has no events
    # the scene: the load disk (a cylinder turned by thetaL) and the mark on it
    _, store, _, static = read_rrd(path)
    assert {"/scene/load_disk", "/scene/mark"} <= set(rows) and "/scene/path/mark" in static
    assert "/scene/path/load_disk" not in static  # it turns but does not move
    assert static_values(store, "/scene/load_disk") == {
        "Cylinders3D:lengths": [pytest.approx(0.05)],
        "Cylinders3D:radii": [pytest.approx(0.2)],
        "Cylinders3D:colors": [0x4C78A8FF],
    }
    pose = traj["poses"][30]["load_disk"]
    (quat,) = column(store, "/scene/load_disk", "Transform3D:quaternion")[30]
    assert quat == pytest.approx(quaternion_xyzw(*pose["rotation"]), abs=1e-6)
    assert pose["rotation"][0] == traj["x"][30][traj["names"]["states"].index("thetaL")]

    r = httpx.get(f"{api}/runs/nope/recording.rrd", timeout=30)
    assert r.status_code == 404 and r.json()["error"] == "not_found" and "nope" in r.json()["detail"][0]["message"]


def test_a_run_without_samples_is_a_conflict(tmp_path: Path) -> None:
    """A queued run (no samples) is a 409 with the app's JSON error body: the real app
    with a stand-in service (no lifespan, no workers), called in process."""
    from server.api.common import get_service
    from server.app import create_app
    from server.config import Settings

    class Store:
        def get_run(self, run_id: str, full: bool = True) -> dict[str, Any] | None:
            return (
                {"id": run_id, "status": "queued", "problem_name": "dc_servo", "info": {}}
                if run_id == "queued"
                else None
            )

        def read_samples(self, run_id: str, from_k: int = 0) -> list[dict[str, Any]]:
            return []

    class Service:
        store = Store()

    app = create_app(Settings(data_dir=tmp_path))
    app.dependency_overrides[get_service] = lambda: Service()

    async def get(path: str) -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
            return await client.get(path)

    r = asyncio.run(get("/api/runs/queued/recording.rrd"))
    assert r.status_code == 409, r.text
    body = r.json()
    assert body["error"] == "conflict" and "no samples" in body["detail"][0]["message"]
    assert asyncio.run(get("/api/runs/other/recording.rrd")).status_code == 404


def test_recording_of_a_closed_loop_trajectory(tmp_path: Path) -> None:
    """recording_rrd straight from Trajectory.to_dict(), with a synthetic plant event, a
    fallback step and a retuning change to exercise the text logs."""
    from solvers import apply_overrides, closed_loop, load_problem

    problem = apply_overrides(load_problem(library_path("dc_servo")), {"simulation.duration": 2.0})
    traj = closed_loop(problem).to_dict()
    n = len(traj["t"])
    assert n == 20
    traj["k"] = list(range(n))  # Trajectory.to_dict() has no k column; the stored one does
    traj["events"][5] = [{"t": traj["t"][5] + 0.03, "type": "mode", "name": "A->B", "x": [1.0, 0.0]}]
    traj["status"][7] = "fallback"
    traj["changes"] = [{"k": 12, "t": traj["t"][12], "overrides": {"controller.weights.input_rates": [0.5]}}]
    traj["info"]["slack_max"][3] = None  # a null stays a row (NaN)
    run = {"id": "unit-1", "problem_name": "dc_servo", "status": "succeeded", "metrics": {"cost": 1.0}}
    path = tmp_path / "unit.rrd"
    path.write_bytes(recording_rrd(run, traj))
    rows = check_recording(path, run, traj)
    assert rows["/events"] == 1 and rows["/changes"] == 1 and rows["/solver/status"] == 1
    _, store, _, _ = read_rrd(path)
    (event,) = column(store, "/events", "TextLog:text").values()
    assert event == ['mode A->B {"x": [1.0, 0.0]}']
    ev_time = next(iter(column(store, "/events", "sim_time").values()))
    assert math.isclose(ev_time.total_seconds(), traj["t"][5] + 0.03, abs_tol=1e-9)
    assert column(store, "/solver/status", "TextLog:text") == {7: ["fallback"]}
    assert math.isnan(column(store, "/info/slack_max", "Scalars:scalars")[3][0])
    # an empty trajectory still gives a valid file (the summary document only)
    empty = {k: ([] if isinstance(v, list) else v) for k, v in traj.items()}
    path.write_bytes(recording_rrd(run, empty))
    assert read_rrd(path)[2] == Counter()


def test_quaternion_is_rerun_xyzw_of_roll_pitch_yaw() -> None:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (solvers/scene.py) as rerun's (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    for rpy in ([0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 1.2], [0.4, -1.1, 2.5], [math.pi, 0.5 * math.pi, 0.1]):
        q = quaternion_xyzw(*rpy)
        ref = Rotation.from_euler("xyz", rpy).as_quat()  # extrinsic x, y, z = Rz Ry Rx; (x, y, z, w)
        assert q == pytest.approx(ref, abs=1e-12) or q == pytest.approx(-ref, abs=1e-12)
        R = (
            np.array(
                [
                    [math.cos(rpy[2]), -math.sin(rpy[2]), 0],
                    [math.sin(rpy[2]), math.cos(rpy[2]), 0],
                    [0, 0, 1],
                ]
            )
            @ np.array([[math.cos(rpy[1]), 0, math.sin(rpy[1])], [0, 1, 0], [-math.sin(rpy[1]), 0, math.cos(rpy[1])]])
            @ np.array([[1, 0, 0], [0, math.cos(rpy[0]), -math.sin(rpy[0])], [0, math.sin(rpy[0]), math.cos(rpy[0])]])
        )
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)


def f32(values: Any) -> list[Any]:
    return np.asarray(values, dtype=np.float32).tolist()


def check_cartpole_scene(path: Path, traj: dict[str, Any]) -> None:
    """The cart-pole's scene against the stored poses: shapes, one transform per sample,
    the exact (float32) translations, the pole's strips and the paths."""
    n = len(traj["t"])
    _, store, rows, static = read_rrd(path)
    bodies = {"/scene/rail", "/scene/cart", "/scene/pole", "/scene/tip"}
    assert {e for e in rows if e.startswith("/scene")} == bodies
    assert {e for e in static if e.startswith("/scene")} == bodies | {"/scene", "/scene/path/cart", "/scene/path/tip"}
    assert all(rows[e] == n for e in bodies)
    assert static_values(store, "/scene/cart") == {
        "Boxes3D:half_sizes": [f32([0.15, 0.1, 0.05])],
        "Boxes3D:colors": [0x4C78A8FF],
    }
    assert static_values(store, "/scene/tip")["Ellipsoids3D:half_sizes"] == [f32([0.05] * 3)]
    assert static_values(store, "/scene/pole") == {
        "LineStrips3D:colors": [0xE45756FF],
        "LineStrips3D:radii": [f32(0.01)],
    }
    poses = traj["poses"]
    cart = column(store, "/scene/cart", "Transform3D:translation")
    assert sorted(cart) == traj["k"]
    for k in (0, n // 2, n - 1):
        assert cart[k] == [f32(poses[k]["cart"]["position"])]
        assert column(store, "/scene/tip", "Transform3D:translation")[k] == [f32(poses[k]["tip"]["position"])]
        assert column(store, "/scene/pole", "LineStrips3D:strips")[k] == [f32(poses[k]["pole"]["points"])]
    assert poses[n // 2]["cart"]["position"][0] == traj["x"][n // 2][0]  # the cart is at p
    assert column(store, "/scene/cart", "Transform3D:quaternion")[n - 1] == [[0.0, 0.0, 0.0, 1.0]]
    assert column(store, "/scene/rail", "Transform3D:translation")[3] == [f32([0, 0, -0.06])]
    assert static_values(store, "/scene/path/tip")["LineStrips3D:strips"] == [
        f32([p["tip"]["position"] for p in poses])
    ]


def test_cartpole_scene_and_live_logger_equal_the_download(server, tmp_path: Path) -> None:
    """A cart-pole run, followed live two ways while it runs: ``mpc-studio rerun-live
    --save`` (a subprocess with its own WebSocket) and the LiveLogger fed the messages of
    read_stream; both files have the download's entities, rows and values."""
    from server.views.recording import new_stream
    from server.views.rerun_live import LiveLogger

    api = f"{server.url}/api"
    r = httpx.post(f"{api}/runs", json={"problem": "cartpole"}, timeout=30)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    cli_file = tmp_path / "cli.rrd"
    cli = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "rerun-live", run_id, "--server", server.url, "--save", str(cli_file)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        run0 = httpx.get(f"{api}/runs/{run_id}", timeout=30).json()
        rec = new_stream(run0)
        live_file = tmp_path / "live.rrd"
        rec.save(str(live_file))
        live = LiveLogger(rec, run0, fetch_run=lambda: httpx.get(f"{api}/runs/{run_id}", timeout=30).json())
        messages = asyncio.run(read_stream(server.ws_url, run_id, on_message=live.handle))
        rec.flush()
        rec.disconnect()
        out, err = cli.communicate(timeout=120)
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.wait(10)
    assert cli.returncode == 0, err
    assert f"run {run_id} succeeded: 100 samples logged" in out and "Traceback" not in err
    assert live.ended and run0["status"] in ("queued", "running")  # followed from the start
    assert sum(m["type"] == "samples" for m in messages) > 1  # more than one batch

    run = httpx.get(f"{api}/runs/{run_id}", timeout=30).json()
    traj = httpx.get(f"{api}/runs/{run_id}/trajectory", timeout=30).json()
    download = tmp_path / "download.rrd"
    download.write_bytes(httpx.get(f"{api}/runs/{run_id}/recording.rrd", timeout=60).content)
    assert len(traj["t"]) == 100 and traj["poses"] is not None
    rows = check_recording(download, run, traj)
    check_cartpole_scene(download, traj)
    _, store, _, static = read_rrd(download)
    want = contents(store)
    doc = static_values(store, "/run")
    assert "succeeded" in doc["TextDocument:text"][0] and "100 samples" in doc["TextDocument:text"][0]
    for path in (live_file, cli_file):
        entry, other, other_rows, other_static = read_rrd(path)
        assert entry.application_id == application_id(run) and entry.recording_id == run_id
        assert other_rows == rows and other_static == static, path
        assert contents(other) == want, path
        assert static_values(other, "/run") == doc  # the final status, metrics and sample count
        assert static_values(other, "/scene/path/tip") == static_values(store, "/scene/path/tip")


def test_live_logger_batches_equal_one_recording(tmp_path: Path) -> None:
    """Offline: the samples of a closed loop fed as stream messages with a repeated seam, a
    solver info key that first appears late (NaN rows before it), changes before and after
    the first samples and an end message give the recording_rrd file's rows and values."""
    from server.api.runs import assemble
    from server.views.recording import new_stream
    from server.views.rerun_live import LiveLogger
    from solvers import apply_overrides, closed_loop, load_problem

    problem = apply_overrides(load_problem(library_path("dc_servo")), {"simulation.duration": 2.0})
    traj = closed_loop(problem).to_dict()
    n = len(traj["t"])
    samples = []
    for i in range(n):
        s = {
            key: traj[key][i]
            for key in (
                "t",
                "x",
                "y",
                "meas",
                "u",
                "ref",
                "md",
                "status",
                "iterations",
                "solve_time_s",
                "cost",
                "predicted_x",
                "predicted_u",
                "poses",
                "events",
            )
        }
        s["k"] = i
        s["info"] = {key: vals[i] for key, vals in traj["info"].items() if key != "slack_max" or i >= 9}
        samples.append(s)
    changes = [
        {"type": "change", "k": 0, "t": 0.0, "overrides": {"controller.weights.inputs": [0.1]}, "result": {}},
        {
            "type": "change",
            "k": 12,
            "t": traj["t"][12],
            "overrides": {"controller.weights.input_rates": [0.5]},
            "result": {},
        },
    ]
    info = {key: traj[key] for key in ("mode", "ts", "names", "units")}
    run = {
        "id": "live-1",
        "problem_name": "dc_servo",
        "status": "running",
        "info": info,
        "problem": traj["problem"],
        "changes": [],
    }
    final = {
        **run,
        "status": "succeeded",
        "metrics": {"cost": 2.0},
        "changes": [{k: c[k] for k in ("k", "t", "overrides")} for c in changes],
    }

    expected = tmp_path / "expected.rrd"
    expected.write_bytes(recording_rrd(final, assemble(final, samples)))
    rec = new_stream(run)
    got = tmp_path / "live.rrd"
    rec.save(str(got))
    live = LiveLogger(rec, run)
    messages = [
        changes[0],
        {"type": "samples", "samples": samples[:6]},
        {"type": "samples", "samples": samples[4:13]},  # the seam: k 4, 5 again
        changes[1],
        {"type": "samples", "samples": samples[13:]},
        {"type": "end", "status": "succeeded", "error": None, "metrics": {"cost": 2.0}, "x_final": None},
    ]
    assert [live.handle(m) for m in messages] == [False] * 5 + [True]
    rec.flush()
    rec.disconnect()
    _, want_store, want_rows, want_static = read_rrd(expected)
    _, got_store, got_rows, got_static = read_rrd(got)
    assert got_rows == want_rows and got_static == want_static
    assert want_rows["/info/slack_max"] == n and want_rows["/changes"] == 2 and want_rows["/scene/mark"] == n
    assert contents(got_store) == contents(want_store)
    assert static_values(got_store, "/run") == static_values(want_store, "/run")
    assert math.isnan(column(got_store, "/info/slack_max", "Scalars:scalars")[3][0])


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--web-port", "0"], "--web-port: expected a port number 1-65535, got '0'"),
        (["--grpc-port", "http"], "--grpc-port: expected a port number 1-65535"),
        (["--server", "localhost:8000"], "--server: expected http://host:port"),
        (["--web-port", "9100", "--grpc-port", "9100"], "--web-port and --grpc-port are both 9100"),
        (["--server", "http://127.0.0.1:{free}"], "cannot reach http://127.0.0.1:"),
    ],
)
def test_rerun_live_bad_input_exits_2(args: list[str], needle: str, tmp_path: Path) -> None:
    args = [a.replace("{free}", str(free_port())) for a in args]
    r = subprocess.run(
        [sys.executable, "-m", "server.cli", "rerun-live", "some-run", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert needle in r.stderr and "Traceback" not in r.stderr


def test_rerun_live_unknown_run_exits_2(server) -> None:
    """The run record is read before any port opens: a wrong id is a message and exit 2."""
    r = subprocess.run(
        [sys.executable, "-m", "server.cli", "rerun-live", "nope", "--server", server.url],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and f"no run 'nope' on {server.url}" in r.stderr, r.stderr
    assert "rerun viewer" not in r.stdout
