"""Iterations per step of dc_servo:sine with output weight 5, OSQP's duality-gap test on vs off.

The controller terminates on the primal and dual residuals only (check_dualgap off; see the
docstring of solvers/linear/controller.py). This script runs the closed loop both ways:

    .venv/bin/python benchmarks/osqp_dualgap.py [--duration 60] [--weight 5]

Measured (osqp 1.1.3, 2 shared vCPUs): 60 s, gap test on: median 150, max 200000 (step 592,
'solved_inaccurate'); off: median 150, max 1150 (step 2). 600 s, on: median 200000, 4478 of 6000
steps above 1000 iterations, 890 s of solve time, 'max_iter' statuses; off: median 150, p99 325,
max 1150, 1.8 s, all 'solved'. The 600 s run with the test on takes about 15 minutes.
"""

from __future__ import annotations

import argparse

import numpy as np

import solvers.linear.controller as controller
from solvers import apply_overrides, closed_loop, load_problem


def run(duration: float, weight: float, dualgap: bool) -> dict[str, object]:
    old = controller._FIXED_SETTINGS["check_dualgap"]
    controller._FIXED_SETTINGS["check_dualgap"] = dualgap
    try:
        p = apply_overrides(
            load_problem("dc_servo:sine"),
            {"controller.weights.outputs": [weight, 0.0], "simulation.duration": duration},
        )
        tr = closed_loop(p).to_dict()
    finally:
        controller._FIXED_SETTINGS["check_dualgap"] = old
    it = np.array(tr["iterations"])
    return {
        "median": float(np.median(it)),
        "p99": float(np.percentile(it, 99)),
        "max": int(it.max()),
        "argmax": int(it.argmax()),
        "steps_over_1000": int((it > 1000).sum()),
        "solve_time_s": round(float(sum(tr["solve_time_s"])), 2),
        "statuses": sorted(set(tr["status"])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--weight", type=float, default=5.0)
    a = ap.parse_args()
    for dualgap in (True, False):
        print(f"check_dualgap={dualgap}:", run(a.duration, a.weight, dualgap), flush=True)


if __name__ == "__main__":
    main()
