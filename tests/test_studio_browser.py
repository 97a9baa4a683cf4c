"""The studio's tuning page in a real browser: Debian's chromium driven by Playwright against a
real server (uvicorn subprocess, worker processes, SQLite). Every request the page makes to a
host other than the loopback server is blocked and fails the test (the studio works offline:
no CDN), as does any page error (the ``guarded`` fixture)."""

from __future__ import annotations

import csv
import io
import math
import zipfile
from typing import Any

import httpx
import pytest
from conftest import wait_run

pytestmark = pytest.mark.browser


def plotted(page: Any, div: str, run: str, signal: str, kind: str) -> dict[str, Any]:
    """The trace plotly holds for (run, signal, kind) in a figure div."""
    traces = page.evaluate(
        "([div, run, signal, kind]) => document.getElementById(div).data"
        ".filter(t => t.meta && t.meta.run === run && t.meta.signal === signal && t.meta.kind === kind)"
        ".map(t => ({x: Array.from(t.x), y: Array.from(t.y), meta: t.meta}))",
        [div, run, signal, kind],
    )
    assert len(traces) == 1, f"{len(traces)} traces for {run} {signal} {kind}"
    return traces[0]


def open_studio(guarded: Any, server: Any, problem: str = "dc_servo") -> Any:
    g = guarded()
    page = g.page
    page.goto(f"{server.url}/studio/?problem={problem}")
    page.wait_for_selector("body[data-ready='1']", state="attached", timeout=30_000)
    assert page.input_value("#problem") == problem
    return g


def set_field(page: Any, selector: str, value: str) -> None:
    page.fill(selector, value)
    page.dispatch_event(selector, "change")


def run_and_wait(page: Any, server: Any, timeout: float = 90_000) -> dict[str, Any]:
    before = page.evaluate("window.studio && window.studio.run")
    page.click("#run")
    page.wait_for_function(f"window.studio && window.studio.run && window.studio.run !== {before!r}".replace("None", "null"))
    page.wait_for_selector("#status[data-state='succeeded']", timeout=timeout)
    return page.evaluate("window.studio")


def test_plotly_is_served_from_the_installed_package(server) -> None:
    r = httpx.get(f"{server.url}/vendor/plotly.min.js", timeout=30)
    assert r.status_code == 200 and len(r.content) > 1_000_000 and b"plotly" in r.content[:2000].lower()
    root = httpx.get(f"{server.url}/", timeout=30, follow_redirects=False)
    assert root.status_code in (302, 307) and root.headers["location"] == "/studio/"


def test_change_a_weight_run_and_see_the_plots_fill(server, guarded) -> None:
    g = guarded()
    page = g.page
    page.goto(f"{server.url}/")  # the root redirects to the studio
    page.wait_for_selector("body[data-ready='1']", state="attached", timeout=30_000)
    page.select_option("#problem", "sliding_mode_ocp")
    page.wait_for_function("document.querySelector('#description').textContent.includes('sliding')")
    page.select_option("#problem", "dc_servo")
    page.wait_for_function("document.querySelector('#description').textContent.toLowerCase().includes('servo')")
    options = page.eval_on_selector_all("#problem option", "els => els.map(e => e.value)")
    assert "dc_servo" in options and "sliding_mode_ocp" in options
    assert "servo" in page.inner_text("#description").lower()
    # the form shows the problem's values; a weight has a slider and a number box per signal
    box = "input.weight-value[data-path='controller.weights.outputs.0']"
    assert float(page.input_value(box)) == 0.1
    assert page.locator("input[type=range][data-path='controller.weights.outputs.0']").count() == 1
    set_field(page, box, "0.5")
    shown = run_and_wait(page, server)
    run = wait_run(server.url, shown["run"])
    assert run["problem"]["controller"]["weights"]["outputs"] == [0.5, 0.0]  # the edited weight ran
    assert run["overrides"] == {"controller.weights.outputs": [0.5, 0.0]}
    traj = httpx.get(f"{server.url}/api/runs/{shown['run']}/trajectory", timeout=30).json()
    n = len(traj["t"])
    assert shown["samples"] == run["n_samples"] == n == 80
    # what plotly holds is the stored trajectory: every sample of each output, its reference and the input
    for i, name in enumerate(traj["names"]["outputs"]):
        tr = plotted(page, "plot-main", shown["run"], name, "y")
        assert tr["x"] == traj["t"] and tr["y"] == [y[i] for y in traj["y"]]
    ref = plotted(page, "plot-main", shown["run"], "thetaL_out", "ref")
    assert ref["y"] == [r[0] for r in traj["ref"]]
    assert page.evaluate("document.getElementById('plot-main').data.filter(t => t.meta && t.meta.kind === 'ref').length") == 1  # T has no reference
    v = plotted(page, "plot-main", shown["run"], "V", "u")
    assert v["y"] == [u[0] for u in traj["u"]]
    # the input's bounds are drawn as a band; units in the axis titles
    layout = page.evaluate("(() => { const l = document.getElementById('plot-main').layout; return {shapes: l.shapes, titles: Object.keys(l).filter(k => k.startsWith('yaxis')).map(k => l[k].title.text)}; })()")
    assert "V [V]" in layout["titles"] and "thetaL_out [rad]" in layout["titles"]
    assert any(s["type"] == "rect" and s["y0"] == -220 and s["y1"] == 220 for s in layout["shapes"])
    # solve times per step, in ms
    st = plotted(page, "plot-detail", shown["run"], "solve time", "solve")
    assert all(math.isclose(a, 1e3 * b) for a, b in zip(st["y"], traj["solve_time_s"], strict=True))
    # the metrics table shows the run's metrics
    cost = page.inner_text(f"#metrics tr[data-run='{shown['run']}'] td[data-metric='cost']")
    assert math.isclose(float(cost), run["metrics"]["cost"], rel_tol=1e-3)
    # the C bundle of an exportable controller downloads from the page: the server's zip
    with page.expect_download(timeout=300_000) as dl:
        page.click("#dl-c")
    zpath = dl.value.path()
    names = zipfile.ZipFile(zpath).namelist()
    assert "mpc_dc_servo/include/mpc.h" in names and "mpc_dc_servo/test_vectors.csv" in names
    # the predicted trajectory at a hovered step
    page.hover("#plot-main .nsewdrag", position={"x": 200, "y": 60})
    page.wait_for_function("window.studio.hoverK !== null")
    k = page.evaluate("window.studio.hoverK")
    pred = page.evaluate("document.getElementById('plot-main').data.filter(t => t.meta && t.meta.kind === 'prediction' && t.meta.signal === 'V')[0]")
    assert pred["meta"]["k"] == traj["k"][k] and pred["y"] == [u[0] for u in traj["predicted_u"][k]]
    g.check()


def test_retune_mid_run_restart_overlay_download(server, guarded, tmp_path) -> None:
    g = open_studio(guarded, server)
    page = g.page
    page.select_option("#variant", "sine")
    page.wait_for_function("document.querySelector(\"input[data-path='simulation.duration']\").value === '20'")  # the variant's form
    set_field(page, "input[data-path='simulation.duration']", "300")  # 3000 steps
    page.fill("#pace", "50")  # at 50 x real time they take at least 6 s: time to retune mid-run
    page.click("#run")
    page.wait_for_function("window.studio && window.studio.samples >= 300", timeout=60_000)
    run_id = page.evaluate("window.studio.run")
    k_seen = page.evaluate("window.studio.samples")
    set_field(page, "input.weight-value[data-path='controller.weights.input_rates.0']", "1")
    page.wait_for_function("document.getElementById('live-log').textContent.includes('applies from the next step')")
    page.wait_for_selector("#status[data-state='succeeded']", timeout=120_000)
    run = wait_run(server.url, run_id)
    assert run["info"]["pace"] == 50.0
    assert len(run["changes"]) == 1, run["changes"]
    change = run["changes"][0]
    assert change["overrides"] == {"controller.weights.input_rates": [1.0]}
    k = change["k"]
    assert k_seen <= k < 3000
    # the change took effect in the stored trajectory: same inputs as an unchanged run before k, others after
    ref_id = httpx.post(f"{server.url}/api/runs", json={"problem": "dc_servo:sine", "overrides": {"simulation.duration": 300.0}}, timeout=30).json()["id"]
    wait_run(server.url, ref_id, timeout=120)
    traj = httpx.get(f"{server.url}/api/runs/{run_id}/trajectory", timeout=60).json()
    ref = httpx.get(f"{server.url}/api/runs/{ref_id}/trajectory", timeout=60).json()
    assert traj["u"][:k] == ref["u"][:k] and traj["u"][k:] != ref["u"][k:]
    # the page marks the change and decimates the long run: every plotted point is a stored sample
    # and the extremes are kept
    shapes = page.evaluate("document.getElementById('plot-main').layout.shapes")
    assert any(s["type"] == "line" and s.get("xref") == "x" and math.isclose(s["x0"], change["t"]) for s in shapes)
    tr = plotted(page, "plot-main", run_id, "thetaL_out", "y")
    y_all = [y[0] for y in traj["y"]]
    assert tr["meta"]["decimated"] and 1000 < len(tr["x"]) <= 2100
    by_t = dict(zip(traj["t"], y_all, strict=True))
    assert all(by_t[x] == y for x, y in zip(tr["x"], tr["y"], strict=True))
    assert max(tr["y"]) == max(y_all) and min(tr["y"]) == min(y_all)
    # the CSV download is the server's CSV
    with page.expect_download() as dl:
        page.click("#dl-csv")
    path = tmp_path / "run.csv"
    dl.value.save_as(path)
    rows = list(csv.reader(io.StringIO(path.read_text())))
    assert rows[0][:2] == ["k", "t"] and len(rows) == 3001
    assert path.read_bytes() == httpx.get(f"{server.url}/api/runs/{run_id}/trajectory?format=csv", timeout=60).content
    # restart from t = 0 as a child run (unpaced): both drawn, the parent dashed
    page.fill("#pace", "")
    page.click("#restart")
    page.wait_for_function(f"window.studio.run !== {run_id!r} && window.studio.status === 'succeeded'", timeout=120_000)
    child_id = page.evaluate("window.studio.run")
    child = wait_run(server.url, child_id)
    assert child["parent"] == run_id and child["problem"]["controller"]["weights"]["input_rates"] == [1.0]
    assert [o["id"] for o in page.evaluate("window.studio.overlays")] == [run_id]
    assert plotted(page, "plot-main", run_id, "V", "u")["y"]  # the parent is overlaid
    assert len(page.locator("#metrics tbody tr").all()) == 2
    g.check()


def test_overlay_two_runs_from_the_runs_list(server, guarded) -> None:
    ids = [httpx.post(f"{server.url}/api/runs", json={"problem": "dc_servo", "overrides": {"controller.weights.input_rates": [w]}}, timeout=30).json()["id"] for w in (0.05, 1.0)]
    runs = [wait_run(server.url, i) for i in ids]
    g = open_studio(guarded, server)
    page = g.page
    page.click("nav#tabs button[data-tab='runs']")
    for i in ids:
        page.wait_for_selector(f"#runs-table tr[data-run='{i}']")
        page.check(f"#runs-table tr[data-run='{i}'] input.pick")
    page.click("#runs-overlay")
    page.wait_for_function("window.studio && window.studio.run && window.studio.overlays.length === 1")
    shown = page.evaluate("window.studio")
    assert {shown["run"], shown["overlays"][0]["id"]} == set(ids)
    for run_id, run in zip(ids, runs, strict=True):
        traj = httpx.get(f"{server.url}/api/runs/{run_id}/trajectory", timeout=30).json()
        assert plotted(page, "plot-main", run_id, "V", "u")["y"] == [u[0] for u in traj["u"]]
        cost = page.inner_text(f"#metrics tr[data-run='{run_id}'] td[data-metric='cost']")
        assert math.isclose(float(cost), run["metrics"]["cost"], rel_tol=1e-3)
    assert runs[0]["metrics"]["cost"] != runs[1]["metrics"]["cost"]
    g.check()


def test_field_error_from_a_wrong_value(server, guarded) -> None:
    g = open_studio(guarded, server)
    page = g.page
    set_field(page, "input[data-path='controller.horizon']", "-3")
    page.click("#run")
    err = page.wait_for_selector(".field.invalid[data-path='controller.horizon'] .error", timeout=30_000)
    assert "greater than 0" in err.inner_text()
    assert page.get_attribute("#status", "data-state") == "error"
    # fixing it clears the error and the run goes through
    set_field(page, "input[data-path='controller.horizon']", "12")
    assert page.locator(".field.invalid[data-path='controller.horizon']").count() == 0
    shown = run_and_wait(page, server)
    assert wait_run(server.url, shown["run"])["problem"]["controller"]["horizon"] == 12
    g.check()


def test_open_a_toml_problem(server, guarded) -> None:
    g = open_studio(guarded, server)
    page = g.page
    toml = """name = "pasted_integrator"
kind = "linear"
title = "Pasted double integrator"
[model]
time = "discrete"
A = [[1.0, 1.0], [0.0, 1.0]]
B = [[0.0], [1.0]]
C = [[1.0, 0.0]]
[controller]
ts = 1.0
horizon = 8
[controller.bounds.inputs.u1]
min = -1.0
max = 1.0
[simulation]
duration = 20.0
x0 = [5.0, 0.0]
"""
    page.click("#source-box summary")
    page.fill("#source", toml)
    page.click("#load-source")
    page.wait_for_function("document.querySelector('#description').textContent.includes('Pasted double integrator')")
    shown = run_and_wait(page, server)
    run = wait_run(server.url, shown["run"])
    assert run["problem"]["name"] == "pasted_integrator" and run["n_samples"] == 20
    assert max(abs(u[0]) for u in httpx.get(f"{server.url}/api/runs/{shown['run']}/trajectory", timeout=30).json()["u"]) <= 1.0 + 1e-6
    # a broken TOML names the problem in the error box, without a page error
    page.fill("#source", "name = ")
    page.click("#load-source")
    page.wait_for_selector("#form-errors .error")
    g.check()
