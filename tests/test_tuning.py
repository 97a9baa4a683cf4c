"""Tuning searches (solvers.tuning; POST /api/batches with a search sweep and an objective).

The search is checked on a function with a closed-form constrained optimum, against random
search with the same budget, for reproducibility (same seed and parallel, any order of
results) and for its handling of failed trials; through a real server on dc_servo: the
evidence table's objective values are recomputed from each member's stored metrics and the
best trial's settings are run again through ``closed_loop`` in this process.
"""

from __future__ import annotations

import math
import random
from typing import Any

import httpx
import pytest
from conftest import wait_batch

from solvers import ProblemError, apply_overrides, closed_loop, load_problem, metrics
from solvers.tuning import Constraint, Objective, Param, Search, evidence

# f(a, n) = (log10 a - 1)^2 + 0.1 (n - 7)^2 subject to a <= 8: the optimum is a = 8, n = 7,
# f* = (log10 8 - 1)^2 = 0.009423...
F_STAR = (math.log10(8.0) - 1.0) ** 2
OBJ = Objective("f", (Constraint("a", max=8.0),))
PARAMS = [Param("a", 0.01, 100.0, log=True), Param("n", 1, 20, integer=True)]


def f(o: dict[str, Any]) -> dict[str, Any]:
    return {"f": (math.log10(o["a"]) - 1.0) ** 2 + 0.1 * (o["n"] - 7) ** 2, "a": o["a"]}


def drive(search: Search, shuffle: int | None = None) -> list[tuple[dict[str, Any], dict[str, Any] | None, str]]:
    """Ask and tell until done; ``shuffle`` tells each generation in a random order."""
    asked: dict[int, dict[str, Any]] = {}
    results: dict[int, dict[str, Any]] = {}
    rng = random.Random(shuffle)
    while not search.done:
        gen = search.ask()
        assert gen, "a ready search proposes"
        if shuffle is not None:
            rng.shuffle(gen)
        for i, o in gen:
            asked[i] = o
            results[i] = f(o)
            search.tell(i, results[i])
    return [(asked[i], results[i], "succeeded") for i in sorted(asked)]


def best_of(method: str, seed: int, trials: int = 40) -> float:
    s = Search(PARAMS, OBJ, trials=trials, method=method, seed=seed, parallel=2)
    ev = evidence(OBJ, drive(s))
    assert ev["best"]["feasible"]
    return ev["best"]["objective"]


def test_tpe_approaches_the_closed_form_optimum_and_beats_random_search() -> None:
    tpe = sorted(best_of("tpe", seed) for seed in range(8))
    rnd = sorted(best_of("random", seed) for seed in range(8))
    print(f"f* = {F_STAR:.5f}; best after 40 trials, median over 8 seeds: tpe {tpe[4]:.4f}, random {rnd[4]:.4f}")
    assert all(v >= F_STAR - 1e-12 for v in tpe + rnd)  # nothing feasible beats the optimum
    assert tpe[4] < rnd[4]  # the model-based search beats random draws on the median
    assert tpe[0] < F_STAR + 0.02


def test_proposals_depend_on_seed_and_results_only() -> None:
    a = drive(Search(PARAMS, OBJ, trials=24, seed=3, parallel=3))
    b = drive(Search(PARAMS, OBJ, trials=24, seed=3, parallel=3), shuffle=1)  # told out of order
    c = drive(Search(PARAMS, OBJ, trials=24, seed=4, parallel=3))
    assert [o for o, _, _ in a] == [o for o, _, _ in b]
    assert [o for o, _, _ in a] != [o for o, _, _ in c]
    for o, _, _ in a:  # in range, integers where asked
        assert 0.01 <= o["a"] <= 100 and isinstance(o["n"], int) and 1 <= o["n"] <= 20


def test_a_generation_is_asked_only_when_the_last_is_told() -> None:
    s = Search(PARAMS, OBJ, trials=5, seed=0, parallel=2)
    gen = s.ask()
    assert [i for i, _ in gen] == [0, 1] and s.ask() == []
    s.tell(1, f(gen[1][1]))
    assert s.ask() == []
    with pytest.raises(ValueError):
        s.tell(1, f(gen[1][1]))
    s.tell(0, None)  # a failed run
    assert [i for i, _ in s.ask()] == [2, 3]


def test_failed_and_undefined_trials_are_not_the_best() -> None:
    rows = [
        ({"a": 1.0}, None, "failed"),
        ({"a": 2.0}, {"f": None, "a": 2.0}, "succeeded"),  # objective undefined (e.g. never settled)
        ({"a": 9.0}, {"f": 0.0, "a": 9.0}, "succeeded"),  # infeasible: a > 8
        ({"a": 3.0}, {"f": 0.5, "a": 3.0}, "succeeded"),
        ({"a": 4.0}, {"f": 0.25, "a": 4.0}, "succeeded"),
        ({"a": 5.0}, {"f": 0.1}, "running"),
    ]
    ev = evidence(OBJ, rows)
    assert ev["best"]["trial"] == 4 and ev["feasible"] == 2
    r = ev["rows"]
    assert r[0]["reason"] == "the run failed" and r[1]["reason"] == "f is undefined for this run"
    assert r[2]["reason"] == "violates a" and r[2]["violation"] == pytest.approx(1.0)
    assert r[5]["objective"] is None and not r[5]["feasible"]
    assert [x["best_so_far"] for x in r] == [None, None, None, 0.5, 0.25, 0.25]
    # nothing feasible: the least violation is reported as the best
    assert evidence(OBJ, rows[2:3])["best"]["trial"] == 0


def test_bad_search_settings_name_the_field() -> None:
    with pytest.raises(ProblemError) as e:
        Search([Param("a", 0.0, 1.0, log=True)], OBJ, trials=3)
    assert e.value.issues[0][0] == "ranges.a"
    with pytest.raises(ProblemError) as e:
        Search([Param("n", 1.2, 1.8, integer=True)], OBJ, trials=3)
    assert "no integer" in e.value.issues[0][1]


# ----------------------------------------------------------------------------- server
DC_SEARCH = {
    "problem": "dc_servo",
    "sweep": {
        "type": "search",
        "ranges": {"controller.weights.input_rates.0": [0.01, 10.0], "controller.horizon": [5, 25]},
        "log": ["controller.weights.input_rates.0"],
        "integer": ["controller.horizon"],
        "trials": 10,
        "parallel": 2,
        "seed": 5,
    },
    "objective": {"metric": "iae.thetaL_out", "constraints": [{"metric": "max_violation", "max": 1e-3}, {"metric": "input_tv", "max": 500.0}]},
}


def post(server, body: dict[str, Any]) -> httpx.Response:
    return httpx.post(f"{server.url}/api/batches", json=body, timeout=60)


def test_search_through_the_server(server) -> None:
    r = post(server, DC_SEARCH)
    assert r.status_code == 202, r.text
    batch = wait_batch(server.url, r.json()["id"])
    sr = batch["search"]
    assert batch["size"] == 11 and len(batch["members"]) == 11 and sr["done"] == 10
    assert batch["members"][0]["overrides"] == {}  # the baseline
    runs = {m["id"]: m for m in batch["members"]}
    for row in sr["rows"]:  # each row's numbers are the member run's stored metrics
        m = httpx.get(f"{server.url}/api/runs/{row['id']}").json()
        assert m["status"] == "succeeded" == row["status"]
        assert row["objective"] == m["metrics"]["iae.thetaL_out"]
        ok = m["metrics"]["max_violation"] <= 1e-3 and m["metrics"]["input_tv"] <= 500.0
        assert row["feasible"] == ok
        assert runs[row["id"]]["overrides"] == row["settings"]
        assert isinstance(row["settings"]["controller.horizon"], int)
        assert 0.01 <= row["settings"]["controller.weights.input_rates.0"] <= 10
    feasible = [x for x in sr["rows"] if x["feasible"]]
    assert feasible and sr["best"]["objective"] == min(x["objective"] for x in feasible)
    # the best settings, run again in this process, give the same objective
    p = apply_overrides(load_problem("dc_servo"), sr["best"]["settings"])
    again = metrics(closed_loop(p), p)
    assert again["iae.thetaL_out"] == pytest.approx(sr["best"]["objective"], rel=1e-9)
    assert sr["baseline"]["value"] == pytest.approx(metrics(closed_loop(load_problem("dc_servo")))["iae.thetaL_out"], rel=1e-9)
    print(f"search: best iae {sr['best']['objective']:.4f} at {sr['best']['settings']}, baseline {sr['baseline']['value']:.4f}, {sr['feasible']}/10 feasible")
    # the same search again proposes the same settings (seeded; generations in trial order)
    again_batch = wait_batch(server.url, post(server, DC_SEARCH).json()["id"])
    assert [x["settings"] for x in again_batch["search"]["rows"]] == [x["settings"] for x in sr["rows"]]
    csv = httpx.get(f"{server.url}/api/batches/{batch['id']}?format=csv").text
    assert csv.splitlines()[0].startswith("index,id,status,controller.weights.input_rates.0,controller.horizon")


@pytest.mark.parametrize(
    ("change", "path", "words"),
    [
        ({"objective": {"metric": "iae.nope"}}, "objective.metric", "no output 'nope'"),
        ({"objective": {"metric": "speed"}}, "objective.metric", "unknown metric"),
        ({"objective": {"metric": "iae", "constraints": [{"metric": "cost"}]}}, "objective.constraints.0", "needs max or min"),
        ({"objective": None}, "objective", "needs an objective"),
        ({"sweep": {"type": "grid", "grid": {"controller.horizon": [5]}}}, "sweep.type", "needs a sweep of type 'search'"),
        ({"sweep": {**DC_SEARCH["sweep"], "ranges": {"controller.weights.input_rates.0": [0.0, 1.0]}, "integer": []}}, "sweep.ranges.controller.weights.input_rates.0", "low > 0"),
        ({"sweep": {**DC_SEARCH["sweep"], "ranges": {"controller.horizon": [0, 10]}, "log": [], "integer": ["controller.horizon"]}}, "sweep.ranges.controller.horizon", "at 0"),
        ({"sweep": {**DC_SEARCH["sweep"], "integer": ["controller.ts"]}}, "sweep.integer", "has no range"),
        ({"sweep": {**DC_SEARCH["sweep"], "trials": 10_000}}, "sweep.trials", "MPC_STUDIO_MAX_BATCH_RUNS"),
        ({"sweep": {**DC_SEARCH["sweep"], "ranges": {"controller.nope": [1, 2]}, "log": [], "integer": []}}, "sweep.ranges.controller.nope", ""),
    ],
)
def test_bad_searches_are_refused_naming_the_field(server, change: dict[str, Any], path: str, words: str) -> None:
    body = {**DC_SEARCH, **change}
    r = post(server, body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(d["path"] == path and words in d["message"] for d in detail), detail


def test_cancel_a_search_stops_its_proposals(server) -> None:
    body = {**DC_SEARCH, "overrides": {"simulation.duration": 400.0}, "sweep": {**DC_SEARCH["sweep"], "trials": 40}}
    r = post(server, body)
    assert r.status_code == 202, r.text
    bid = r.json()["id"]
    assert httpx.delete(f"{server.url}/api/batches/{bid}").status_code == 200
    batch = wait_batch(server.url, bid)
    assert batch["sweep"]["stopped"] == "cancelled" and batch["size"] == len(batch["members"]) < 41
    assert batch["search"]["stopped"] == "cancelled"
    assert all(m["status"] in ("cancelled", "succeeded") for m in batch["members"])
