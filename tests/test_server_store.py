"""The store on its own: the sample-chunk codec and the SQLAlchemy repository, on SQLite files
and on a throwaway PostgreSQL cluster (tests/pg.py) with the same code and migrations."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.store import Store
from server.store.codec import decode, dumps, encode, encode_samples, json_safe
from solvers import closed_loop, load_problem


def sample(k: int, **over: Any) -> dict[str, Any]:
    s: dict[str, Any] = {
        "k": k,
        "t": 0.1 * k,
        "x": [1.0 * k, -0.5, 2.25],
        "y": [0.5],
        "meas": [0.25],
        "u": [float(k) / 3],
        "ref": [1.0],
        "md": [],
        "status": "solved",
        "iterations": 12,
        "solve_time_s": 1e-4,
        "cost": 0.5,
        "predicted_x": [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],
        "predicted_u": [[0.1], [0.2]],
        "info": {"slack_max": 0.0, "kkt_residual": None},
        "poses": None,
        "events": [],
    }
    s.update(over)
    return s


# ---------------------------------------------------------------- codec
def test_codec_round_trip_with_none_values() -> None:
    chunk = [
        sample(0),
        sample(1, x=[None, 2.0, None], cost=None, info={"slack_max": None}),
        sample(2, predicted_x=[[None, 1.0, 2.0], [3.0, None, 5.0]], u=[-0.0]),
        sample(3, md=[], events=[{"kind": "switch", "t": 0.31}], poses={"cart": [0.0, 0.0, 1.0]}),
    ]
    out = decode(encode(chunk))
    assert out == chunk
    assert math.copysign(1.0, out[2]["u"][0]) == -1.0  # -0.0 kept
    assert [type(v) for v in out[1]["x"]] == [type(None), float, type(None)]


def test_codec_keeps_irregular_fields_in_json() -> None:
    # a field missing (None) in one sample, ragged predictions, ints, bools and strings
    chunk = [
        sample(0, predicted_x=None),
        sample(1, predicted_x=[[1.0], [2.0, 3.0]], ref=[1, 2], y=[True], meas=["a"]),
    ]
    out = decode(encode(chunk))
    assert out == chunk
    assert out[1]["ref"] == [1, 2] and all(type(v) is int for v in out[1]["ref"])
    assert out[1]["y"] == [True] and type(out[1]["y"][0]) is bool
    assert decode(encode([])) == []


def test_codec_round_trip_of_a_real_closed_loop() -> None:
    traj = closed_loop(load_problem("dc_servo"))
    assert traj.n == 80
    from solvers.simulate import iter_closed_loop

    samples = [s.to_dict() for s in iter_closed_loop(load_problem("dc_servo"))]
    payload = encode(samples)
    assert decode(payload) == samples
    assert len(payload) < len(json.dumps(samples))  # compact: binary arrays, compressed header


def _first_samples(name: str, n: int) -> list[Any]:
    from solvers.simulate import iter_closed_loop

    out = []
    for s in iter_closed_loop(load_problem(name)):
        out.append(s)
        if len(out) == n:
            break
    return out


@pytest.mark.parametrize("name", ["dc_servo:sine", "cartpole", "thermostat", "bouncing_ball_2d"])
def test_encode_samples_of_the_worker_equals_encode_of_the_dicts(name: str) -> None:
    """The worker's fast path (straight from Sample objects) decodes to what the dict path
    gives, for a linear, a nonlinear (poses, predicted poses) and nonsmooth problems."""
    chunk = _first_samples(name, 12)
    dicts = [s.to_dict() for s in chunk]
    assert decode(encode_samples(chunk)) == dicts == decode(encode(dicts))


def test_encode_samples_with_non_finite_values_missing_and_ragged_predictions() -> None:
    import numpy as np

    chunk = _first_samples("dc_servo", 4)
    chunk[0].x = np.array([np.nan, np.inf, 1.0, -np.inf])[: chunk[0].x.size]
    chunk[1].predicted_x = None  # no prediction at one step: the field goes to the JSON part
    chunk[2].predicted_u = chunk[2].predicted_u[:-1]  # a shorter one: ragged, JSON part too
    chunk[3].cost = math.nan
    dicts = [s.to_dict() for s in chunk]
    assert dicts[0]["x"][:2] == [None, None] and dicts[3]["cost"] is None
    assert decode(encode_samples(chunk)) == dicts
    assert decode(encode_samples([])) == []


def test_codec_refuses_foreign_bytes() -> None:
    with pytest.raises(ValueError, match="not a sample chunk"):
        decode(b"{}")


def test_json_safe_and_strict_dumps() -> None:
    v = {"a": math.nan, "b": [1.0, math.inf, -math.inf, {"c": (math.nan, 2)}], "d": "x", "e": 3, "f": True}
    assert json_safe(v) == {"a": None, "b": [1.0, None, None, {"c": [None, 2]}], "d": "x", "e": 3, "f": True}
    assert json.loads(dumps(v)) == json_safe(v)
    assert "NaN" not in dumps(v) and "Infinity" not in dumps(v)


finite = st.floats(allow_nan=False, allow_infinity=False)
maybe = st.one_of(st.none(), finite)
vec = st.lists(maybe, min_size=0, max_size=4)


@st.composite
def chunks(draw: st.DrawFn) -> list[dict[str, Any]]:
    n = draw(st.integers(0, 6))
    nx, nu = draw(st.integers(0, 3)), draw(st.integers(1, 2))
    out = []
    for k in range(n):
        s = sample(k)
        s["t"] = draw(finite)
        s["x"] = draw(st.lists(maybe, min_size=nx, max_size=nx))
        s["u"] = draw(st.one_of(st.lists(maybe, min_size=nu, max_size=nu), vec))
        s["cost"] = draw(maybe)
        s["iterations"] = draw(st.integers(-(2**62), 2**62))
        s["info"] = draw(st.dictionaries(st.text(max_size=5), maybe, max_size=3))
        s["predicted_x"] = draw(st.one_of(st.none(), st.lists(st.lists(maybe, min_size=nx, max_size=nx), max_size=3)))
        s["status"] = draw(st.sampled_from(["solved", "fallback", "max_iter"]))
        out.append(s)
    return out


@settings(max_examples=150, deadline=None)
@given(chunks())
def test_codec_round_trip_property(chunk: list[dict[str, Any]]) -> None:
    assert decode(encode(chunk)) == chunk


# ---------------------------------------------------------------- repository
@pytest.fixture
def store(store_url: str):
    """The repository on SQLite and on PostgreSQL (conftest.store_url): the same code and migrations."""
    s = Store(store_url)
    yield s
    s.close()


def new_run(store: Store, name: str = "dc_servo") -> str:
    return store.create_run(problem={"name": name, "kind": "linear"}, problem_ref=name, overrides={})


def test_append_drops_repeated_k(store: Store) -> None:
    run = new_run(store)
    assert store.append_samples(run, [sample(0), sample(1), sample(2)]) == 3
    assert store.append_samples(run, [sample(1), sample(2)]) == 0  # a retry: all seen
    assert store.append_samples(run, [sample(2), sample(3), sample(4)]) == 2  # the seam
    assert store.append_samples(run, []) == 0
    assert store.append_samples("no-such-run", [sample(0)]) == 0
    got = store.read_samples(run)
    assert [s["k"] for s in got] == [0, 1, 2, 3, 4]
    assert got == [sample(k) for k in range(5)]
    assert [s["k"] for s in store.read_samples(run, from_k=3)] == [3, 4]
    assert store.read_samples(run, from_k=10) == []
    assert store.get_run(run)["n_samples"] == 5  # type: ignore[index]


def test_append_encoded_drops_repeated_k_as_append_samples_does(store: Store) -> None:
    run = new_run(store)
    assert store.append_encoded(run, 0, 2, encode([sample(0), sample(1), sample(2)])) == 3
    assert store.append_encoded(run, 1, 2, encode([sample(1), sample(2)])) == 0  # a retry: all seen
    assert store.append_encoded(run, 2, 4, encode([sample(2), sample(3), sample(4)])) == 2  # the seam
    assert store.append_encoded("no-such-run", 0, 0, encode([sample(0)])) == 0
    assert store.read_samples(run) == [sample(k) for k in range(5)]
    assert store.get_run(run)["n_samples"] == 5  # type: ignore[index]


def test_finish_run_stores_the_last_chunk_in_the_same_transaction(store: Store) -> None:
    run = new_run(store)
    store.mark_started(run)
    store.append_encoded(run, 0, 1, encode([sample(0), sample(1)]))
    # the last chunk overlaps what is stored (a retry's seam): its fresh part is kept
    assert store.finish_run(run, "succeeded", metrics={"cost": 2.0}, chunk=(1, 3, encode([sample(k) for k in (1, 2, 3)])))
    r = store.get_run(run)
    assert r is not None and r["status"] == "succeeded" and r["n_samples"] == 4 and r["metrics"] == {"cost": 2.0}
    assert store.read_samples(run) == [sample(k) for k in range(4)]
    # a run that has already ended keeps its ending and stores no late chunk
    assert not store.finish_run(run, "failed", error="late", chunk=(4, 4, encode([sample(4)])))
    assert store.get_run(run)["n_samples"] == 4  # type: ignore[index]
    assert store.read_samples(run) == [sample(k) for k in range(4)]
    assert not store.finish_run("no-such-run", "succeeded", chunk=(0, 0, encode([sample(0)])))


def test_finish_run_sets_the_status_only_once(store: Store) -> None:
    run = new_run(store)
    store.mark_started(run, info={"ts": 0.1, "bad": math.nan}, versions={"python": "3"})
    r = store.get_run(run)
    assert r is not None and r["status"] == "running" and r["started_at"] is not None and r["info"] == {"ts": 0.1, "bad": None}
    assert store.finish_run(run, "succeeded", metrics={"cost": 1.5, "nan": math.nan}, x_final=[1.0, math.inf])
    assert not store.finish_run(run, "failed", error="late")
    assert not store.finish_run(run, "cancelled")
    r = store.get_run(run)
    assert r is not None
    assert r["status"] == "succeeded" and r["error"] is None
    assert r["metrics"] == {"cost": 1.5, "nan": None}  # stored as strict JSON
    assert r["x_final"] == [1.0, None]
    assert r["wall_time_s"] is not None and r["wall_time_s"] >= 0
    store.mark_started(run)  # a late start never reopens a finished run
    assert store.get_run(run)["status"] == "succeeded"  # type: ignore[index]
    with pytest.raises(AssertionError):
        store.finish_run(run, "running")


def test_interrupt_unfinished(store: Store) -> None:
    queued, running, done = new_run(store), new_run(store), new_run(store)
    store.mark_started(running)
    store.append_samples(running, [sample(0), sample(1)])
    store.mark_started(done)
    store.finish_run(done, "succeeded", metrics={"cost": 1.0})
    assert store.interrupt_unfinished() == 2
    assert store.interrupt_unfinished() == 0
    for run in (queued, running):
        r = store.get_run(run)
        assert r is not None and r["status"] == "interrupted" and r["finished_at"] is not None and "server stopped" in r["error"]
    assert store.get_run(done)["status"] == "succeeded"  # type: ignore[index]
    assert len(store.read_samples(running)) == 2  # what was stored stays
    assert not store.finish_run(running, "succeeded")  # a late end of an interrupted run is ignored


def test_list_runs_paging_and_filters(store: Store) -> None:
    ids = [new_run(store, "dc_servo" if i % 2 else "afti16") for i in range(7)]
    for run in ids[:3]:
        store.mark_started(run)
        store.finish_run(run, "succeeded")
    page1, total = store.list_runs(limit=4)
    page2, _ = store.list_runs(offset=4, limit=4)
    assert total == 7 and len(page1) == 4 and len(page2) == 3
    assert {r["id"] for r in page1 + page2} == set(ids)
    assert [r["id"] for r in page1 + page2] == ids[::-1]  # newest first
    assert "problem" not in page1[0]  # the list is light
    assert store.list_runs(status="succeeded")[1] == 3
    assert store.list_runs(problem="dc_servo")[1] == 3
    assert store.list_runs(problem="dc_servo", status="succeeded")[1] == 1
    assert store.list_runs(problem="nope")[1] == 0


def test_batches_and_change_log(store: Store) -> None:
    members = [({"name": "dc_servo"}, {"w": i}) for i in range(3)]
    batch, ids = store.create_batch(base={"name": "dc_servo"}, sweep={"type": "list"}, members=members, problem_ref="dc_servo")
    store.mark_started(ids[0])
    store.finish_run(ids[0], "succeeded", metrics={"cost": 2.0})
    b = store.get_batch(batch)
    assert b is not None
    assert b["size"] == 3 and b["finished"] == 1 and b["status"] == "running" and b["counts"] == {"succeeded": 1, "queued": 2}
    assert [m["id"] for m in b["members"]] == ids and [m["index"] for m in b["members"]] == [0, 1, 2]
    assert store.list_runs(batch_id=batch)[1] == 3
    assert store.get_batch("nope") is None
    store.add_change(ids[1], {"k": 5, "t": 0.5, "overrides": {"a": 1}, "result": {"x": math.nan}})
    store.add_change(ids[1], {"k": 9, "t": 0.9, "overrides": {"a": 2}, "result": {}})
    assert [c["k"] for c in store.get_run(ids[1])["changes"]] == [5, 9]  # type: ignore[index]
    assert store.get_run(ids[1])["changes"][0]["result"] == {"x": None}  # type: ignore[index]


def test_reopening_keeps_everything(store_url: str) -> None:
    url = store_url
    s1 = Store(url)
    run = new_run(s1)
    s1.append_samples(run, [sample(0), sample(1)])
    s1.finish_run(run, "succeeded", metrics={"cost": 3.0}, x_final=[1.0])
    before = s1.get_run(run)
    s1.close()
    s2 = Store(url)  # migrations are idempotent
    assert s2.migrate() == 1
    assert s2.get_run(run) == before
    assert s2.read_samples(run) == [sample(0), sample(1)]
    s2.close()


def test_backlog_messages_are_shared_and_cut_at_the_seam(store: Store) -> None:
    import json as _json

    from server.api.stream import CACHE, WireCache, backlog

    run = new_run(store)
    store.append_samples(run, [sample(0), sample(1), sample(2)])
    store.append_samples(run, [sample(3), sample(4)])
    assert [(seq, a, b) for seq, a, b, _ in store.read_chunks(run)] == [(0, 0, 2), (1, 3, 4)]
    assert [seq for seq, *_ in store.read_chunks(run, from_k=3)] == [1]
    texts, next_k = backlog(store, run, 0)
    assert next_k == 5 and [[s["k"] for s in _json.loads(t)["samples"]] for t in texts] == [[0, 1, 2], [3, 4]]
    again, _ = backlog(store, run, 0)
    assert all(a is b for a, b in zip(texts, again, strict=True))  # serialized once, shared
    assert CACHE.get((run, 0)) is texts[0]
    seam, next_k = backlog(store, run, 2)
    assert next_k == 5 and [[s["k"] for s in _json.loads(t)["samples"]] for t in seam] == [[2], [3, 4]]
    assert backlog(store, run, 5) == ([], 5)
    small = WireCache(max_bytes=10)
    small.put(("r", 0), "abcdef")
    small.put(("r", 1), "ghijkl")  # evicts the oldest
    assert small.get(("r", 0)) is None and small.get(("r", 1)) == "ghijkl"
    small.put(("r", 2), "x" * 11)  # larger than the cache: not kept
    assert small.get(("r", 2)) is None


def test_search_batches_grow_and_close(store: Store) -> None:
    """A search's batch is created with its planned size, gets members added generation by
    generation (an invalid proposal stored as failed), and is closed when cancelled or when a
    restart left it unfilled."""
    base = {"name": "dc_servo", "kind": "linear"}
    bid, ids = store.create_batch(base=base, sweep={"type": "search"}, members=[(base, {})], problem_ref="dc_servo", size=5)
    assert store.get_batch(bid)["size"] == 5 and store.get_batch(bid)["status"] == "running"
    more = store.add_batch_members(bid, [(base, {"w": 1}, 1), ({}, {"w": -1}, 2)], "dc_servo", failed={2: "invalid: w"})
    b = store.get_batch(bid)
    assert [m["index"] for m in b["members"]] == [0, 1, 2] and [m["id"] for m in b["members"]] == [*ids, *more]
    assert b["members"][2]["status"] == "failed" and b["members"][2]["error"] == "invalid: w"
    assert b["members"][1]["overrides"] == {"w": 1}
    other, _ = store.create_batch(base=base, sweep={"type": "search"}, members=[(base, {})], problem_ref="dc_servo", size=3)
    full, _ = store.create_batch(base=base, sweep={"type": "grid"}, members=[(base, {})], problem_ref="dc_servo")
    store.close_batch(bid, "cancelled")
    b = store.get_batch(bid)
    assert b["size"] == 3 and b["sweep"]["stopped"] == "cancelled"
    assert store.close_unfilled_batches("restarted") == 1  # only `other` is unfilled now
    assert store.get_batch(other)["size"] == 1 and store.get_batch(other)["sweep"]["stopped"] == "restarted"
    assert "stopped" not in store.get_batch(full)["sweep"] and store.get_batch(bid)["sweep"]["stopped"] == "cancelled"
