"""Rerun recordings: GET /api/runs/{id}/recording.rrd read back with rerun.chunk.RrdReader
(entity names, row counts, exact values against the stored trajectory, the scene's shapes,
transforms and paths), the 404 and 409 cases, and recording_rrd on a trajectory straight
from solvers.closed_loop."""

from __future__ import annotations

import asyncio
import math
import re
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import rerun.chunk
from conftest import wait_run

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
