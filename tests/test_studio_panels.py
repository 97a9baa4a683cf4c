"""The studio's Batches and Analyses panels in a real browser (Debian's chromium via
Playwright) on the real page /studio/ against a real server; every non-loopback request and
every page error fails the test (the ``guarded`` fixture)."""

from __future__ import annotations

import json
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import wait_batch

pytestmark = pytest.mark.browser

#: an unstable plant (|lambda| = 1.05) under a 2-step horizon and a heavy input weight: the
#: unconstrained loop is unstable (as in tests/test_analyses.py)
UNSTABLE_SHORT: dict[str, Any] = {
    "kind": "linear",
    "name": "unstable_short",
    "model": {"time": "discrete", "ts": 1.0, "A": [[1.05]], "B": [[1.0]], "C": [[1.0]]},
    "controller": {"ts": 1.0, "horizon": 2, "weights": {"outputs": [0.1], "inputs": [1.0], "input_rates": [0.0]}},
    "simulation": {"x0": [1.0]},
}
WEIGHT = "controller.weights.outputs.0"
VALUES = [0.05, 0.1, 0.2, 0.4]


def open_studio(guarded: Any, server: Any, problem: str = "dc_servo") -> Any:
    g = guarded()
    page = g.page
    page.goto(f"{server.url}/studio/")
    page.wait_for_selector("body[data-ready='1']", state="attached", timeout=30_000)
    page.select_option("#problem", problem)
    return page


def tab(page: Any, name: str) -> None:
    page.click(f"nav#tabs button[data-tab='{name}']")
    page.wait_for_selector(f"#tab-{name}", state="visible")


def table_from_page(page: Any) -> list[dict[str, Any]]:
    """The members table as shown: every cell's raw value (data-value) by column."""
    return page.eval_on_selector_all(
        "#batch-table tbody tr",
        "trs => trs.map(tr => Object.fromEntries([...tr.querySelectorAll('td[data-col]')]"
        ".map(td => [td.dataset.col, JSON.parse(td.dataset.value)])))",
    )


def test_batch_sweep_progress_table_scatter_and_field_errors(server, guarded) -> None:
    page = open_studio(guarded, server)
    tab(page, "batches")
    page.wait_for_function("document.querySelector('#batch-problem').textContent.startsWith('dc_servo')")
    # the weight paths of dc_servo are suggested, with the signal they weigh
    suggested = page.eval_on_selector_all("#batch-paths option", "os => os.map(o => [o.value, o.label])")
    assert [WEIGHT, "outputs weight of thetaL_out"] in suggested
    assert ["controller.weights.input_rates.0", "input_rates weight of V"] in suggested

    # a bad value: the field error names the member and sits next to its path
    row = "#batch-rows .sweep-row:first-child"
    page.fill(f"{row} input.path", WEIGHT)
    page.fill(f"{row} input.values", "0.05, 0.1, oops")
    assert page.inner_text("#batch-count") == "3 members"
    page.click("#batch-launch")
    page.wait_for_selector(f"{row}.invalid .field-error:not(:empty)")
    err = page.inner_text(f"{row} .field-error")
    assert "member 2" in err and '"oops"' in err and "valid number" in err, err
    assert page.eval_on_selector("#batch-table", "t => t.rows.length") == 0  # nothing launched

    # a 4-member grid over the output weight
    page.fill(f"{row} input.values", ", ".join(map(str, VALUES)))
    assert page.inner_text("#batch-count") == "4 members"
    page.click("#batch-launch")
    page.wait_for_selector("#batch-progress[data-state='done']", timeout=120_000)
    assert page.inner_text(f"{row} .field-error") == ""
    assert (
        page.get_attribute("#batch-progress", "data-finished") == "4"
        and page.get_attribute("#batch-progress", "data-size") == "4"
    )
    assert page.inner_text("#batch-progress-text").startswith("4/4 finished (4 succeeded)")
    batch_id = page.get_attribute("#batches", "data-batch")
    batch = wait_batch(server.url, batch_id)
    api_rows = batch["table"]["rows"]
    assert batch["size"] == 4 and [r[WEIGHT] for r in api_rows] == VALUES

    # the table shows the API's rows: every column, every value
    shown = table_from_page(page)
    assert len(shown) == 4
    assert set(shown[0]) == set(batch["table"]["columns"])
    for got, want in zip(shown, api_rows, strict=True):
        assert got == want
    costs = [r["cost"] for r in api_rows]
    assert all(isinstance(c, float) and c > 0 for c in costs) and len(set(costs)) == 4
    # numbers are formatted (4 significant digits), the raw value is kept
    cell = page.locator("#batch-table tbody tr:first-child td[data-col='cost']")
    assert 1e-3 <= costs[0] < 1e5 and cell.inner_text() == f"{costs[0]:.4g}" and cell.get_attribute("title") is not None

    # the scatter plots the chosen columns
    page.select_option("#batch-x", WEIGHT)
    page.select_option("#batch-y", "settling_time_s")
    trace = page.eval_on_selector(
        "#batch-scatter", "d => ({x: d.data[0].x, y: d.data[0].y, ids: d.data[0].customdata})"
    )
    assert trace["x"] == [r[WEIGHT] for r in api_rows]
    assert trace["y"] == [r["settling_time_s"] for r in api_rows]
    assert trace["ids"] == batch["runs"]
    page.select_option("#batch-y", "cost")
    assert page.eval_on_selector("#batch-scatter", "d => d.data[0].y") == costs
    assert page.eval_on_selector("#batch-scatter", "d => d.layout.yaxis.title.text") == "cost"

    # the CSV link is the API's CSV
    href = page.get_attribute("#batch-csv", "href")
    assert href == f"/api/batches/{batch_id}?format=csv"
    csv_text = httpx.get(f"{server.url}{href}", timeout=30).text
    assert (
        csv_text.splitlines()[0].split(",")[:4] == ["index", "id", "status", WEIGHT] and len(csv_text.splitlines()) == 5
    )

    # select the lowest cost member: highlighted in the table and the plot; overlay enabled
    page.click("#batch-select-best")
    best = api_rows[int(np.argmin(costs))]
    assert page.eval_on_selector_all("#batch-table tbody tr.selected", "trs => trs.map(t => t.dataset.id)") == [
        best["id"]
    ]
    assert page.is_enabled("#batch-overlay") and "1 selected" in page.inner_text("#batch-overlay")
    assert page.is_disabled("#batch-cancel")
    # overlay two members in the Tune tab's plots (ctx.overlay): the page switches to Tune
    other = next(r for r in api_rows if r["id"] != best["id"])
    page.check(f"#batch-table tbody tr[data-id='{other['id']}'] input[type=checkbox]")
    assert "2 selected" in page.inner_text("#batch-overlay")
    page.click("#batch-overlay")
    page.wait_for_selector("#tab-tune", state="visible")
    page.wait_for_function(
        "ids => window.studio && ids.every(id => [window.studio.run, ...window.studio.overlays.map(o => o.id)].includes(id))",
        arg=[best["id"], other["id"]],
        timeout=30_000,
    )


def test_random_sweep_errors_and_cancel(server, guarded) -> None:
    page = open_studio(guarded, server)
    tab(page, "batches")
    page.select_option("#batch-mode", "random")
    row = "#batch-rows .sweep-row:first-child"
    assert page.is_visible(f"{row} input.low") and page.is_hidden(f"{row} input.values")
    page.fill(f"{row} input.path", "simulation.duration")
    # low > high: the server's error sits next to the range
    page.fill(f"{row} input.low", "3000")
    page.fill(f"{row} input.high", "2000")
    page.fill("#batch-samples", "4")
    page.fill("#batch-seed", "7")
    assert page.inner_text("#batch-count") == "4 members"
    page.click("#batch-launch")
    page.wait_for_selector(f"{row}.invalid .field-error:not(:empty)")
    assert "low (3000) is greater than high (2000)" in page.inner_text(f"{row} .field-error")
    # long members (2000 s or more of dc_servo at 10 Hz), cancelled
    page.fill(f"{row} input.low", "2000")
    page.fill(f"{row} input.high", "3000")
    page.click("#batch-launch")
    page.wait_for_selector("#batch-table tbody tr", timeout=30_000)
    page.wait_for_selector("#batch-cancel:enabled")
    page.click("#batch-cancel")
    page.wait_for_selector("#batch-progress[data-state='partial']", timeout=60_000)
    batch = wait_batch(server.url, page.get_attribute("#batches", "data-batch"))
    assert batch["counts"].get("cancelled", 0) >= 2 and batch["size"] == 4
    assert batch["sweep"] == {
        "type": "random",
        "ranges": {"simulation.duration": [2000.0, 3000.0]},
        "samples": 4,
        "seed": 7,
        "log": [],
    }
    durations = [r["simulation.duration"] for r in batch["table"]["rows"]]
    assert all(2000 <= d <= 3000 for d in durations) and len(set(durations)) == 4
    assert table_from_page(page) == batch["table"]["rows"]
    assert "cancelled" in page.inner_text("#batch-progress-text") and page.is_disabled("#batch-cancel")


def _s_magnitude_db(omega: np.ndarray) -> np.ndarray:
    """|S| in dB of dc_servo's unconstrained loop by python-control, independently of the
    server: S = (I + L)^-1 with L = -P K_y, P the model from the inputs to the measured outputs
    and K_y the LTI controller's map from the measurements (tests/test_analyses.py)."""
    import control

    from solvers import load_problem
    from solvers.linear import as_lti, build_model

    p = load_problem("dc_servo")
    model, lti = build_model(p), as_lti(p)
    meas, mv = model.measured, model.mv
    P = control.ss(model.A, model.B[:, mv], model.C[meas], model.D[np.ix_(meas, mv)], dt=p.controller.ts)
    L = -(P * lti[:, list(range(len(meas)))])
    S = control.feedback(control.ss([], [], [], np.eye(len(meas)), dt=p.controller.ts), L)
    return 20 * np.log10(np.abs(control.frequency_response(S, omega=omega).complex.reshape(-1)))


def run_analysis(page: Any, kind: str) -> dict[str, Any]:
    page.click(f"#an-run-{kind}")
    page.wait_for_selector(f"#an-status-{kind}[data-state='succeeded']", timeout=120_000)
    return page.evaluate(f"window.studioAnalyses.{kind}")


def test_frequency_of_dc_servo_plots_the_api_result(server, guarded) -> None:
    page = open_studio(guarded, server)
    tab(page, "analyses")
    page.wait_for_function("document.querySelector('#an-problem').textContent.includes('dc_servo')")
    assert page.is_enabled("#an-run-frequency") and page.is_hidden("#an-kind-note")
    shown = run_analysis(page, "frequency")
    analysis_id = page.get_attribute(".an-card-frequency", "data-id")
    record = httpx.get(f"{server.url}/api/analyses/{analysis_id}", timeout=30).json()
    assert record["status"] == "succeeded" and record["problem_ref"] == "dc_servo" and record["analysis"] == "frequency"
    res = record["result"]
    assert shown == res
    omega = res["omega_rad_s"]
    traces = page.eval_on_selector("#an-bode-mag", "d => d.data.map(t => ({name: t.name, x: t.x, y: t.y}))")
    by_name = {t["name"]: t for t in traces}
    assert set(by_name) == {"S thetaL_out", "T thetaL_out"}
    s = by_name["S thetaL_out"]
    assert s["x"] == omega and s["y"] == res["sensitivity"]["channels"][0]["magnitude_db"]
    assert by_name["T thetaL_out"]["y"] == res["complementary_sensitivity"]["channels"][0]["magnitude_db"]
    assert page.eval_on_selector("#an-bode-mag", "d => d.layout.xaxis.type") == "log"
    phase = page.eval_on_selector("#an-bode-phase", "d => d.data.map(t => ({name: t.name, y: t.y}))")
    assert {t["name"]: t["y"] for t in phase}["S thetaL_out"] == res["sensitivity"]["channels"][0]["phase_deg"]
    # the plotted |S| at some frequencies is python-control's, independently of the server
    picks = [0, 57, 120, 199]
    want = _s_magnitude_db(np.array([omega[i] for i in picks]))
    np.testing.assert_allclose([s["y"][i] for i in picks], want, rtol=0, atol=1e-7)
    # the poles with the unit circle
    poles = page.eval_on_selector("#an-poles", "d => d.data.map(t => ({name: t.name, x: t.x, y: t.y}))")
    circle, pts = poles[0], poles[1]
    assert circle["name"] == "unit circle" and max(abs(np.hypot(circle["x"], circle["y"]) - 1)) < 1e-12
    assert pts["x"] == res["closed_loop_poles"]["real"] and pts["y"] == res["closed_loop_poles"]["imag"]
    assert "closed loop stable" in page.inner_text("#an-frequency-summary")

    # the QP matrices: H as a heatmap (and its numbers) with the decision variables' names
    qp = run_analysis(page, "qp")
    heat = page.eval_on_selector("#an-qp-heatmap", "d => ({z: d.data[0].customdata, x: d.data[0].x, y: d.data[0].y})")
    assert heat["z"] == qp["H"] and heat["x"] == qp["z_names"] == heat["y"]
    tabs = page.eval_on_selector_all("#an-qp-tabs button", "bs => bs.map(b => b.dataset.matrix)")
    assert tabs == ["H", "F", "Y", "G", "W", "S"]
    page.click("#an-qp-tabs button[data-matrix='G']")
    assert page.eval_on_selector("#an-qp-heatmap", "d => d.data[0].customdata") == qp["G"]

    # a nonlinear problem: the buttons are off, with the reason
    page.select_option("#problem", "cartpole")
    page.wait_for_selector("#an-kind-note:not([hidden])")
    assert "nonlinear" in page.inner_text("#an-kind-note")
    assert (
        page.is_disabled("#an-run-frequency") and page.is_disabled("#an-run-review") and page.is_disabled("#an-run-qp")
    )
    assert page.is_visible(".an-card-frequency .stale-note")


def test_review_of_an_unstable_design_shows_the_finding(server, guarded) -> None:
    page = open_studio(guarded, server)
    # paste the bad design as an inline problem (the Tune tab's source box)
    page.click("#source-box summary")
    page.fill("#source", json.dumps(UNSTABLE_SHORT))
    page.click("#load-source")
    tab(page, "analyses")
    page.wait_for_function("document.querySelector('#an-problem').textContent.includes('unstable_short (inline)')")
    res = run_analysis(page, "review")
    assert not res["ok"]
    codes = {f["code"]: f["severity"] for f in res["findings"]}
    assert codes["unstable_closed_loop"] == "error" and codes["short_horizon_unstable_mode"] == "warning"
    item = page.locator("#an-findings li[data-code='unstable_closed_loop']")
    assert item.get_attribute("data-severity") == "error" and "sev-error" in (item.get_attribute("class") or "")
    message = next(f["message"] for f in res["findings"] if f["code"] == "unstable_closed_loop")
    assert message in item.inner_text() and "unstable" in message
    assert (
        page.locator("#an-findings li[data-code='short_horizon_unstable_mode']").get_attribute("data-severity")
        == "warning"
    )
    # errors first, then warnings, then notes
    order = page.eval_on_selector_all("#an-findings li", "ls => ls.map(l => l.dataset.severity)")
    assert order == sorted(order, key=["error", "warning", "info"].index) and len(order) == len(res["findings"])
    verdict = page.locator("#an-review-verdict")
    assert verdict.get_attribute("data-ok") == "false" and "1 error" in verdict.inner_text()


def test_search_shows_its_evidence_and_applies_the_best(server, guarded) -> None:
    page = open_studio(guarded, server)
    tab(page, "batches")
    page.select_option("#batch-mode", "search")
    assert page.is_visible("#objective-metric") and page.is_visible("#search-trials")
    row = "#batch-rows .sweep-row:first-child"
    page.fill(f"{row} input.path", "controller.weights.input_rates.0")
    page.fill(f"{row} input.low", "0.01")
    page.fill(f"{row} input.high", "10")
    page.check(f"{row} input.log")
    page.fill("#search-trials", "6")
    page.fill("#search-seed", "2")
    page.fill("#objective-metric", "nope")
    page.click("#batch-launch")  # an unknown metric: the server's message under the objective
    page.wait_for_selector("#objective-error:not(:empty)")
    assert "unknown metric 'nope'" in page.inner_text("#objective-error")
    page.fill("#objective-metric", "iae.thetaL_out")
    page.click("#objective-add")
    page.fill("#objective-constraints .constraint-row:last-child input.path", "input_tv")
    page.fill("#objective-constraints .constraint-row:last-child input.num", "500")
    assert page.inner_text("#batch-count") == "7 members"
    page.click("#batch-launch")
    page.wait_for_function("document.querySelector('#search-summary') && document.querySelector('#search-summary').textContent.includes('6/6 trials')", timeout=120_000)
    batch = wait_batch(server.url, page.get_attribute("#batches", "data-batch"))
    sr = batch["search"]
    assert batch["sweep"]["objective"] == {"metric": "iae.thetaL_out", "constraints": [{"metric": "input_tv", "max": 500.0, "min": None}]}
    assert batch["sweep"]["seed"] == 2 and batch["sweep"]["log"] == ["controller.weights.input_rates.0"]
    # what the page shows is the API's evidence
    shown = page.eval_on_selector_all("#search-evidence tbody tr", "trs => trs.map(tr => [Number(tr.dataset.trial), tr.dataset.id, tr.classList.contains('best')])")
    assert [(r["trial"], r["id"]) for r in sr["rows"]] == [(t, i) for t, i, _ in shown]
    assert [t for t, _, b in shown if b] == [sr["best"]["trial"]]
    assert float(page.get_attribute("#search-summary", "data-best")) == sr["best"]["objective"]
    assert float(page.get_attribute("#search-summary", "data-baseline")) == sr["baseline"]["value"]
    n_points = page.evaluate("document.querySelector('#search-convergence').data.slice(0, 2).reduce((a, t) => a + t.x.length, 0)")
    assert n_points == sum(r["objective"] is not None for r in sr["rows"])
    # apply the best trial's weight: the Tune form shows it and the next run uses it
    page.click("#search-apply")
    page.wait_for_selector("#tab-tune", state="visible")
    w = sr["best"]["settings"]["controller.weights.input_rates.0"]
    shown_w = float(page.input_value("input.weight-value[data-path='controller.weights.input_rates.0']"))
    assert shown_w == pytest.approx(w, rel=1e-3)
    assert page.evaluate("window.studio.overrides") == {"controller.weights.input_rates.0": w}
    before = page.evaluate("window.studio && window.studio.run")
    page.click("#run")
    page.wait_for_function(f"window.studio && window.studio.run && window.studio.run !== {before!r} && window.studio.status === 'succeeded'".replace("None", "null"), timeout=60_000)
    run_id = page.evaluate("window.studio.run")
    run = httpx.get(f"{server.url}/api/runs/{run_id}", timeout=30).json()
    assert run["problem"]["controller"]["weights"]["input_rates"] == [pytest.approx(w, rel=1e-12)]
    assert run["metrics"]["iae.thetaL_out"] == pytest.approx(sr["best"]["objective"], rel=1e-9)
