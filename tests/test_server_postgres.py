"""The server on PostgreSQL (MPC_STUDIO_DATABASE_URL=postgresql+psycopg://...): the same code
and migrations as on SQLite. A real uvicorn server on a fresh database of the throwaway cluster
(tests/pg.py) runs a closed loop and a small batch; a second server on the same database, after
the first has stopped, serves them unchanged and marks a run it finds unfinished interrupted."""

from __future__ import annotations

import httpx
import sqlalchemy as sa
from conftest import wait_batch, wait_run

from solvers import closed_loop, load_problem


def test_runs_and_batches_on_postgres_survive_a_restart(make_server, pg_cluster, tmp_path) -> None:
    url = pg_cluster.new_database()
    env = {"MPC_STUDIO_DATABASE_URL": url, "MPC_STUDIO_WORKERS": "2"}
    s1 = make_server(env=env, data_dir=tmp_path / "d1")
    assert httpx.get(f"{s1.url}/api/health", timeout=30).status_code == 200
    r = httpx.post(f"{s1.url}/api/runs", json={"problem": "dc_servo"}, timeout=30)
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    run = wait_run(s1.url, run_id, timeout=120)
    assert run["status"] == "succeeded", run
    traj = httpx.get(f"{s1.url}/api/runs/{run_id}/trajectory", timeout=30).json()
    ref = closed_loop(load_problem("dc_servo")).to_dict()
    assert traj["u"] == ref["u"] and traj["y"] == ref["y"]  # the stored trajectory is the run's, exactly
    grid = {"controller.weights.input_rates": [[0.05], [0.1], [0.2]]}
    b = httpx.post(f"{s1.url}/api/batches", json={"problem": "dc_servo", "sweep": {"type": "grid", "grid": grid}}, timeout=30)
    assert b.status_code == 202, b.text
    batch_id, members = b.json()["id"], b.json()["runs"]
    batch = wait_batch(s1.url, batch_id, timeout=180)
    assert batch["counts"] == {"succeeded": 3}, batch
    costs = [row["cost"] for row in batch["table"]["rows"]]
    assert len(set(costs)) == 3
    # the rows are in Postgres, not in a file of the data directory
    engine = sa.create_engine(url)
    with engine.begin() as c:
        assert c.execute(sa.text("select count(*) from runs")).scalar_one() == 4
        # a run left "running" by a server that died: the next start interrupts it
        c.execute(sa.text("update runs set status = 'running', finished_at = null where id = :i"), {"i": members[0]})
    engine.dispose()
    assert not list((tmp_path / "d1").rglob("*.db"))
    s1.stop()
    s2 = make_server(env=env, data_dir=tmp_path / "d2")
    assert httpx.get(f"{s2.url}/api/runs/{run_id}/trajectory", timeout=30).json() == traj
    assert httpx.get(f"{s2.url}/api/runs/{members[0]}", timeout=30).json()["status"] == "interrupted"
    listed = httpx.get(f"{s2.url}/api/runs", params={"limit": 50}, timeout=30).json()
    statuses = sorted(r["status"] for r in listed["runs"])
    assert listed["total"] == 4 and statuses == ["interrupted", "succeeded", "succeeded", "succeeded"], statuses
