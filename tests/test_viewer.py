"""The viser 3-D view of runs (server/views/viewer.py, /api/viewer): a real server with viser
on a free loopback port, cartpole streamed into it, Debian's chromium as viser's client.

The poses checked come back from viser's scene handles (GET /api/viewer/poses reads
``handle.position`` / ``wxyz`` / ``points``) and are compared with the pendulum's geometry
evaluated here from the stored states: cart at (p, 0, 0), tip at (p + l sin(theta), 0,
l cos(theta)), l = 0.5."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import FINISHED, ServerProcess, free_port, wait_run

L = 0.5  # cartpole's pole length


@pytest.fixture(scope="module")
def vserver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    s = ServerProcess(
        tmp_path_factory.mktemp("viewer") / "data", env={"MPC_STUDIO_VISER_PORT": str(free_port())}
    ).start()
    yield s
    s.stop()


def _run(url: str, problem: str, overrides: dict[str, Any] | None = None) -> str:
    r = httpx.post(f"{url}/api/runs", json={"problem": problem, "overrides": overrides or {}}, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _poses(url: str) -> dict[str, Any]:
    r = httpx.get(f"{url}/api/viewer/poses", timeout=10)
    assert r.status_code == 200, r.text
    return r.json()


def _put(url: str, body: dict[str, Any]) -> httpx.Response:
    return httpx.put(f"{url}/api/viewer", json=body, timeout=30)


def _close(got: Any, want: Any, atol: float = 2e-8) -> bool:
    """viser skips a pose assignment that is np.allclose (rtol 1e-5, atol 1e-8) to the pose
    it holds, so the node can lag the sample by that much (and no more)."""
    return bool(np.allclose(np.asarray(got, float), np.asarray(want, float), rtol=2e-5, atol=atol))


def _check_pose(obs: dict[str, Any], x: list[float]) -> None:
    """The nodes viser holds at k against cartpole's geometry from the state x[k]."""
    p, theta = x[0], x[1]
    nodes = obs["nodes"]
    k = obs["k"]
    assert _close(nodes["/bodies/cart"]["position"], [p, 0.0, 0.0]), (k, nodes["/bodies/cart"], x)
    assert nodes["/bodies/cart"]["wxyz"] == [1.0, 0.0, 0.0, 0.0]
    tip = [p + L * math.sin(theta), 0.0, L * math.cos(theta)]
    assert _close(nodes["/bodies/tip"]["position"], tip), (k, nodes["/bodies/tip"], x)
    # the pole is a line: viser stores its points as float32
    assert _close(nodes["/bodies/pole"]["points"], [[p, 0.0, 0.0], tip], atol=1e-6), (k, nodes["/bodies/pole"], x)


def test_predicted_paths_pose_every_predicted_state() -> None:
    from solvers import load_problem
    from solvers.scene import make_poser
    from solvers.scene_predict import predicted_paths

    poser = make_poser(load_problem("cartpole"))
    assert poser is not None
    rng = np.random.default_rng(3)
    X = rng.normal(size=(6, 4))
    paths = predicted_paths(poser, X, np.zeros((5, 1)), 0.0, 0.05)
    assert set(paths) == {"rail", "cart", "pole", "tip"}
    assert np.allclose(paths["cart"], np.c_[X[:, 0], 0 * X[:, 0], 0 * X[:, 0]])
    tip = np.c_[X[:, 0] + L * np.sin(X[:, 1]), 0 * X[:, 0], L * np.cos(X[:, 1])]
    assert np.allclose(paths["tip"], tip) and np.allclose(paths["pole"], tip)  # a line: its last point
    assert predicted_paths(poser, X[:, :3]) == {} and predicted_paths(poser, None) == {}


def test_viewer_refuses_unknown_runs_and_runs_without_a_scene(vserver: ServerProcess) -> None:
    url = vserver.url
    v = httpx.get(f"{url}/api/viewer", timeout=10).json()
    assert v["enabled"] is True and v["url"].startswith("http://127.0.0.1:") and v["url"].endswith("/")
    assert httpx.get(v["url"], timeout=10).status_code == 200  # viser's own client, from the wheel

    r = _put(url, {"run": "nope"})
    assert r.status_code == 404 and r.json()["detail"][0]["path"] == "run"

    rid = _run(url, "double_integrator")
    wait_run(url, rid)
    r = _put(url, {"run": rid})
    assert r.status_code == 422, r.text
    body = r.json()
    assert (
        body["error"] == "no_scene" and body["detail"][0]["path"] == "run" and "scene" in body["detail"][0]["message"]
    )
    assert httpx.get(f"{url}/api/viewer", timeout=10).json()["run"] != rid

    r = _put(url, {"speed": 9})
    assert r.status_code == 422 and r.json()["detail"][0]["path"] == "speed"


def test_viser_can_be_disabled(make_server: Any) -> None:
    s = make_server(env={"MPC_STUDIO_VISER": "false"})
    v = httpx.get(f"{s.url}/api/viewer", timeout=10).json()
    assert v["enabled"] is False and v["url"] is None and v["clients"] == 0
    r = _put(s.url, {"run": "x"})
    assert r.status_code == 409 and "disabled" in r.json()["detail"][0]["message"]


@pytest.mark.browser
def test_cartpole_pose_follows_the_streamed_states_in_chromium(vserver: ServerProcess, guarded: Any) -> None:
    url = vserver.url
    view = httpx.get(f"{url}/api/viewer", timeout=10).json()
    # viser's client in chromium first, so that it watches the run stream in
    g = guarded()
    g.page.goto(view["url"])
    deadline = time.monotonic() + 60
    while httpx.get(f"{url}/api/viewer", timeout=10).json()["clients"] < 1:
        assert time.monotonic() < deadline, "viser got no client from chromium"
        time.sleep(0.2)

    # a long cartpole (swing-up, then balancing), so that it streams for several seconds
    rid = _run(url, "cartpole", {"simulation.duration": 15.0})
    wait_run(url, rid, until=lambda run: run["status"] != "queued")
    r = _put(url, {"run": rid})
    assert r.status_code == 200, r.text
    assert r.json()["run"] == rid and r.json()["follow"] is True

    live: list[dict[str, Any]] = []  # poses read back from viser while the run streams
    while True:
        state = httpx.get(f"{url}/api/viewer", timeout=10).json()
        obs = _poses(url)
        run = httpx.get(f"{url}/api/runs/{rid}", timeout=10).json()
        if run["status"] in FINISHED:
            break
        assert state["clients"] >= 1
        if obs["k"] is not None:
            live.append(obs)
        time.sleep(0.1)
    assert run["status"] == "succeeded", run
    ks = [o["k"] for o in live]
    assert len(set(ks)) >= 3, f"the view did not follow the stream: k seen {ks}"
    assert ks == sorted(ks)  # following live: never back

    traj = httpx.get(f"{url}/api/runs/{rid}/trajectory", timeout=30).json()
    x = traj["x"]
    for o in live:
        _check_pose(o, x[o["k"]])

    # after the end, follow shows the last sample
    deadline = time.monotonic() + 10
    while _poses(url)["k"] != len(x) - 1:
        assert time.monotonic() < deadline, "the view did not reach the last sample"
        time.sleep(0.1)
    _check_pose(_poses(url), x[-1])

    # scrub to a chosen k: the bodies, the prediction and the reference at that sample
    k = 37
    r = _put(url, {"k": k})
    assert r.status_code == 200 and r.json()["k"] == k and r.json()["follow"] is False
    obs = _poses(url)
    assert obs["k"] == k
    _check_pose(obs, x[k])
    pred = np.asarray(traj["predicted_x"][k], float)
    cart_pred = np.asarray(obs["nodes"]["/predicted/cart"]["points"], float)
    assert cart_pred.shape == (pred.shape[0], 3)
    assert np.allclose(cart_pred[:, 0], pred[:, 0], atol=1e-5) and np.allclose(cart_pred[:, 1:], 0)
    ref = obs["nodes"]["/reference/cart"]
    assert ref["visible"] and ref["position"] == pytest.approx([traj["ref"][k][0], 0.0, 0.0])
    path = np.asarray(obs["nodes"]["/path/cart"]["points"], float)
    assert path[:, 0].min() == pytest.approx(min(row[0] for row in x), abs=1e-5)

    # play from k = 0 at 4x, then pause: the shown k advances, then stays
    r = _put(url, {"k": 0, "speed": 4, "playing": True})
    assert r.status_code == 200 and r.json()["playing"] is True and r.json()["speed"] == 4
    time.sleep(1.0)
    r = _put(url, {"playing": False})
    k_paused = r.json()["k"]
    assert k_paused > 10, r.json()  # 1 s at 4x of ts = 0.05: about 80 samples
    time.sleep(0.5)
    obs = _poses(url)
    assert obs["k"] == k_paused
    _check_pose(obs, x[k_paused])
    r = _put(url, {"k": len(x) + 5})
    assert r.status_code == 422 and r.json()["detail"][0]["path"] == "k"
    # viser's page did not fail (the guarded fixture also checks it made no outside request)
    assert g.page.title() != ""


@pytest.mark.browser
def test_view3d_module_embeds_viser_and_explains_a_missing_scene(vserver: ServerProcess, guarded: Any) -> None:
    url = vserver.url
    with_scene = _run(url, "mass_spring")
    without = _run(url, "afti16")
    wait_run(url, with_scene)
    wait_run(url, without)
    g = guarded()
    g.page.goto(f"{url}/studio/")
    g.page.evaluate(
        """async (first) => {
            const { mountView3d } = await import("/studio/view3d.js");
            const root = document.createElement("div");
            root.id = "view3d-test";
            document.body.append(root);
            const listeners = [];
            let current = first;
            mountView3d(root, { currentRun: () => current, onRunChange: (cb) => listeners.push(cb) });
            window.view3dTest = { change: (id) => { current = id; listeners.forEach((cb) => cb(id)); } };
        }""",
        with_scene,
    )
    viser_url = httpx.get(f"{url}/api/viewer", timeout=10).json()["url"]
    frame = g.page.locator("#view3d-test iframe")
    frame.wait_for(state="visible", timeout=20_000)
    assert frame.get_attribute("src") == viser_url
    assert httpx.get(f"{url}/api/viewer", timeout=10).json()["run"] == with_scene

    g.page.evaluate("(id) => window.view3dTest.change(id)", without)
    msg = g.page.locator("#view3d-test [role=status]")
    g.page.wait_for_function(
        "() => document.querySelector('#view3d-test [role=status]').dataset.state === 'warn'", timeout=20_000
    )
    assert "no scene" in msg.inner_text()
    assert frame.is_hidden()
    assert httpx.get(f"{url}/api/viewer", timeout=10).json()["run"] == with_scene  # refused: unchanged
