"""Property-based test of the OpenAPI schema at /openapi.json (schemathesis): generated
requests to every operation, valid and invalid, never get a 5xx, and every error is the
documented JSON body naming a path and a message. The WebSocket stream is not in OpenAPI (it
has its own tests)."""

from __future__ import annotations

import os

import schemathesis
from hypothesis import HealthCheck, Phase, settings

SOAK = os.environ.get("MPC_SOAK") == "1"  # `make soak`: the long version
EXAMPLES_PER_OPERATION = 100 if SOAK else 30  # plus schemathesis' coverage cases: about 2 500 or 800 requests
MIN_REQUESTS = 2000 if SOAK else 300


def _openapi() -> dict:
    """The OpenAPI document the app serves at /openapi.json (made in this process, so the
    operations are known when pytest collects; test_served_schema_is_this_one checks it)."""
    from server.app import create_app
    from server.config import Settings

    return create_app(Settings(host="127.0.0.1", token="")).openapi()


OPENAPI = _openapi()
SEEN: list[tuple[str, str, int]] = []  # (method, path, status) of every generated request
schema = schemathesis.openapi.from_dict(OPENAPI)


def test_served_schema_is_this_one(server) -> None:
    import httpx

    served = httpx.get(f"{server.url}/openapi.json").json()
    assert served == OPENAPI
    assert len([op for path in served["paths"].values() for op in path]) >= 15


@schema.parametrize()
@settings(
    max_examples=EXAMPLES_PER_OPERATION,
    deadline=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
def test_no_server_errors(case, server) -> None:
    response = case.call(base_url=server.url, timeout=30)
    SEEN.append((case.operation.method.upper(), case.operation.path, response.status_code))
    check(case, response)


def check(case, response) -> None:
    """No 5xx; a 4xx is the JSON error body naming a path and a message."""
    assert response.status_code < 500, f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}"
    if response.status_code >= 400:
        body = response.json()
        assert isinstance(body.get("error"), str) and isinstance(body.get("detail"), list) and body["detail"], body
        for item in body["detail"]:
            assert isinstance(item.get("path"), str) and isinstance(item.get("message"), str) and item["message"], body
        assert "Traceback" not in response.text


def test_stateful_sequences(server) -> None:
    """Sequences that follow the links between operations (POST /runs -> GET, PATCH, DELETE
    /runs/{id}, ...): real ids reach the handlers that random ids only see as 404."""
    calls: list[int] = []

    class Workflow(schema.as_state_machine()):  # type: ignore[misc]
        def get_call_kwargs(self, case):
            return {"base_url": server.url, "timeout": 30}

        def validate_response(self, response, case, additional_checks=None, **kwargs) -> None:
            calls.append(response.status_code)
            check(case, response)

    Workflow.run(settings=settings(max_examples=15, stateful_step_count=6, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True))
    print(f"stateful: {len(calls)} requests, {sum(200 <= c < 300 for c in calls)} accepted")
    assert len(calls) >= 30


def test_enough_requests_were_made() -> None:
    """Runs after the parametrized test (file order): a few hundred requests, on every
    operation, with both accepted and refused ones among them."""
    from collections import Counter

    statuses = Counter(code for _, _, code in SEEN)
    operations = {(m, p) for m, p, _ in SEEN}
    print(f"schemathesis: {len(SEEN)} requests on {len(operations)} operations, statuses {dict(sorted(statuses.items()))}")
    assert len(SEEN) >= MIN_REQUESTS
    five = [s for s in SEEN if s[2] >= 500]
    assert not five, five[:5]
    record_fuzz(len(SEEN), len(operations), dict(sorted(statuses.items())))
    assert len(operations) == len([op for path in OPENAPI["paths"].values() for op in path])
    assert any(200 <= c < 300 for c in statuses) and any(400 <= c < 500 for c in statuses)


def record_fuzz(n: int, ops: int, statuses: dict[int, int]) -> None:
    from test_hardening import record

    record("schemathesis", {"requests": n, "operations": ops, "statuses": {str(k): v for k, v in statuses.items()}, "server_errors": 0})
