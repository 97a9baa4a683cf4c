# ruff: noqa: T201
"""Screenshots of the studio for the README (docs/img/*.png).

    .venv/bin/python docs/screenshots.py [--out docs/img]

Starts a server on a free loopback port with a throwaway data directory, drives Debian's
chromium through Playwright (non-loopback requests are blocked, as in the tests) and writes:
studio-tune.png (a finished dc_servo run), studio-compare.png (the quadrotor under Ipopt,
SQP-RTI, C/GMRES and ParNMPC overlaid with the metrics table), studio-analyses.png (the
frequency analysis and review of dc_servo), studio-batches.png (a weight sweep),
studio-search.png (a TPE search of dc_servo's weights for the least tracking error) and
studio-3d.png (cartpole in the viser view). ``--only search`` takes one of them.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait(url: str, run_id: str, timeout: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = httpx.get(f"{url}/api/runs/{run_id}", timeout=10).json()
        if run["status"] not in ("queued", "running"):
            return run
        time.sleep(0.2)
    raise SystemExit(f"run {run_id} did not finish")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    ap.add_argument("--only", choices=["search"], help="take only this screenshot")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import sync_playwright

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as data:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MPC_STUDIO_")}
        env.update(MPC_STUDIO_DATA_DIR=data, MPC_STUDIO_PORT=str(port), MPC_STUDIO_VISER_PORT="0", MPC_STUDIO_WORKERS="2")
        proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--log-level", "warning"], cwd=ROOT, env=env)
        try:
            for _ in range(300):
                try:
                    if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=CHROMIUM, args=["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run"])
                ctx = browser.new_context(viewport={"width": 1440, "height": 960}, device_scale_factor=1)
                external: list[str] = []

                def guard(route) -> None:  # noqa: ANN001
                    if urlparse(route.request.url).hostname in ("127.0.0.1", "localhost"):
                        route.continue_()
                    else:
                        external.append(route.request.url)
                        route.abort()

                ctx.route("**/*", guard)
                page = ctx.new_page()
                if args.only == "search":
                    search_shot(page, url, args.out)
                else:
                    shots(page, url, args.out)
                    search_shot(page, url, args.out)
                browser.close()
                if external:
                    raise SystemExit(f"the studio tried non-loopback requests: {external}")
        finally:
            proc.terminate()
            proc.wait(timeout=30)


def open_page(page, url: str, problem: str) -> None:  # noqa: ANN001
    page.goto(f"{url}/studio/?problem={problem}")
    page.wait_for_selector("body[data-ready='1']", state="attached", timeout=60_000)


def shots(page, url: str, out: Path) -> None:  # noqa: ANN001
    # 1. the tuning page with a finished dc_servo run, the prediction at a hovered step
    open_page(page, url, "dc_servo")
    page.click("#run")
    page.wait_for_selector("#status[data-state='succeeded']", timeout=120_000)
    page.hover("#plot-main .nsewdrag", position={"x": 260, "y": 80})
    page.wait_for_timeout(600)
    page.screenshot(path=str(out / "studio-tune.png"))
    print("studio-tune.png")

    # 2. one nonlinear problem under four solvers, overlaid
    ids = []
    for ref in ("quadrotor", "quadrotor:rti", "quadrotor:cgmres", "quadrotor:parnmpc"):
        ids.append(httpx.post(f"{url}/api/runs", json={"problem": ref}, timeout=30).json()["id"])
    for i in ids:
        wait(url, i)
    open_page(page, url, "quadrotor")
    page.click("nav#tabs button[data-tab='runs']")
    for i in ids:
        page.wait_for_selector(f"#runs-table tr[data-run='{i}']")
        page.check(f"#runs-table tr[data-run='{i}'] input.pick")
    page.click("#runs-overlay")
    page.wait_for_function("window.studio && window.studio.overlays.length === 3")
    page.wait_for_timeout(800)
    page.screenshot(path=str(out / "studio-compare.png"))
    print("studio-compare.png")

    # 3. analyses of dc_servo
    open_page(page, url, "dc_servo")
    page.click("nav#tabs button[data-tab='analyses']")
    page.click("#an-run-all")
    page.wait_for_function("window.studioAnalyses && window.studioAnalyses.frequency && window.studioAnalyses.review && window.studioAnalyses.qp", timeout=120_000)
    page.wait_for_timeout(800)
    page.screenshot(path=str(out / "studio-analyses.png"), full_page=True)
    print("studio-analyses.png")

    # 4. a batch sweep over two weights (a 5 x 4 grid)
    page.click("nav#tabs button[data-tab='batches']")
    page.wait_for_function("document.querySelector('#batch-problem').textContent.startsWith('dc_servo')")
    page.fill("#batch-rows .sweep-row:first-child input.path", "controller.weights.outputs.0")
    page.fill("#batch-rows .sweep-row:first-child input.values", "0.02, 0.05, 0.1, 0.2, 0.5")
    page.click("#batch-add")
    page.fill("#batch-rows .sweep-row:nth-child(2) input.path", "controller.weights.input_rates.0")
    page.fill("#batch-rows .sweep-row:nth-child(2) input.values", "0.02, 0.05, 0.1, 0.2")
    page.click("#batch-launch")
    page.wait_for_selector("#batch-progress[data-state='done']", timeout=300_000)
    page.wait_for_timeout(800)
    page.screenshot(path=str(out / "studio-batches.png"), full_page=True)
    print("studio-batches.png")

    # 5. cartpole in the 3-D view, at the end of a finished run
    open_page(page, url, "cartpole")
    page.click("#run")
    page.wait_for_selector("#status[data-state='succeeded']", timeout=180_000)
    run_id = page.evaluate("window.studio.run")
    page.click("nav#tabs button[data-tab='view3d']")
    page.wait_for_timeout(4000)
    httpx.put(f"{url}/api/viewer", json={"run": run_id, "k": 30, "playing": False}, timeout=30).raise_for_status()
    # viser's notice about software WebGL (headless chromium has no GPU): its close button
    # sits at the top left of the embedded view
    box = page.locator("#view3d-frame").bounding_box()
    if box:
        page.mouse.click(box["x"] + 288, box["y"] + 82)
    page.wait_for_timeout(1500)
    page.screenshot(path=str(out / "studio-3d.png"))
    print("studio-3d.png")


def search_shot(page, url: str, out: Path) -> None:  # noqa: ANN001
    """A 40-trial TPE search over dc_servo's two weights: the least integrated tracking error
    of the load angle, with the input's total variation and the soft torque bound held."""
    open_page(page, url, "dc_servo")
    page.click("nav#tabs button[data-tab='batches']")
    page.wait_for_function("document.querySelector('#batch-problem').textContent.startsWith('dc_servo')")
    page.select_option("#batch-mode", "search")
    rows = "#batch-rows .sweep-row"
    for i, (path, lo, hi) in enumerate([("controller.weights.outputs.0", "0.01", "10"), ("controller.weights.input_rates.0", "0.01", "10")]):
        if i:
            page.click("#batch-add")
        row = f"{rows}:nth-child({i + 1})"
        page.fill(f"{row} input.path", path)
        page.fill(f"{row} input.low", lo)
        page.fill(f"{row} input.high", hi)
        page.check(f"{row} input.log")
    page.fill("#search-trials", "40")
    page.fill("#objective-metric", "iae.thetaL_out")
    for metric, bound in (("input_tv", "450"), ("max_violation", "0.001")):
        page.click("#objective-add")
        page.fill("#objective-constraints .constraint-row:last-child input.path", metric)
        page.fill("#objective-constraints .constraint-row:last-child input.num", bound)
    page.click("#batch-launch")
    page.wait_for_function("document.querySelector('#search-summary').textContent.includes('40/40 trials')", timeout=300_000)
    page.wait_for_timeout(800)
    page.screenshot(path=str(out / "studio-search.png"), full_page=True)
    print("studio-search.png", page.inner_text("#search-summary"))


if __name__ == "__main__":
    main()
