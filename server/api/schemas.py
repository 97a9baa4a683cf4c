"""Wire schemas: request and response bodies and the stream messages, defined once."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

ProblemRef = str | dict[str, Any]


class ErrorItem(BaseModel):
    path: str = Field(description="Dotted field path ('' for the whole body).")
    message: str


class ErrorBody(BaseModel):
    error: str = Field(description="What kind of error: invalid_problem, invalid_request, not_found, ...")
    detail: list[ErrorItem] = Field(default_factory=list)


class RunRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    problem: ProblemRef = Field(description="A library reference name[:variant] or an inline problem.")
    overrides: dict[str, Any] = Field(default_factory=dict, description="{dotted.path: value}")
    parent: str | None = Field(None, description="The run this one was derived from.")
    pace: float | None = Field(
        None,
        gt=0,
        le=1e6,
        description="Real-time factor: simulated seconds per wall-clock second (1 = real time, 10 = ten "
        "times faster). Unset, the run goes as fast as the solver does.",
    )


class Created(BaseModel):
    id: str


class ParseRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    toml: str = Field(max_length=1_000_000)


class ParametersRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    overrides: dict[str, Any]


class GridSweep(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["grid"] = "grid"
    grid: dict[str, list[Any]] = Field(description="{path: [values]}; the members are the Cartesian product.")


class ListSweep(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["list"] = "list"
    overrides: list[dict[str, Any]] = Field(description="One override set per member.")


class RandomSweep(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["random"] = "random"
    ranges: dict[str, tuple[float, float]] = Field(
        description="{path: [low, high]}, uniform; a list value is sampled per element when the path holds a list."
    )
    samples: int = Field(gt=0, le=100_000)
    seed: int = 0
    log: list[str] = Field(default_factory=list, description="Paths sampled log-uniformly (low, high > 0).")


class SearchSweep(BaseModel):
    """A tuning search: the members are proposed one generation at a time by a seeded
    optimizer (solvers.tuning) from the metrics of the members before them."""

    model_config = ConfigDict(extra="forbid")
    type: Literal["search"] = "search"
    ranges: dict[str, tuple[float, float]] = Field(description="{path: [low, high]} of the searched settings.")
    log: list[str] = Field(default_factory=list, description="Paths searched on a log scale (low > 0).")
    integer: list[str] = Field(default_factory=list, description="Paths that take integers (horizons).")
    trials: int = Field(gt=0, le=10_000, description="Runs the search may make (the baseline not counted).")
    method: Literal["tpe", "random"] = Field("tpe", description="Optuna's TPE (random start, then model-based) or random search.")
    seed: int = Field(0, ge=0, le=2**32 - 1)
    parallel: int | None = Field(
        None, gt=0, le=256, description="Trials per generation (default: the server's workers); same seed and parallel, same proposals."
    )
    startup: int | None = Field(None, ge=1, le=10_000, description="TPE's random trials before the model is used.")
    baseline: bool = Field(True, description="Also run the problem as given (member 0), for comparison.")


class ObjectiveConstraint(BaseModel):
    model_config = ConfigDict(extra="forbid")
    metric: str = Field(max_length=200)
    max: float | None = Field(None, allow_inf_nan=False)
    min: float | None = Field(None, allow_inf_nan=False)


class Objective(BaseModel):
    model_config = ConfigDict(extra="forbid")
    metric: str = Field(max_length=200, description="The run metric to minimize (GET /runs/{id} metrics), e.g. iae or settling_time_s.")
    constraints: list[ObjectiveConstraint] = Field(default_factory=list, max_length=50)


class BatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    problem: ProblemRef
    overrides: dict[str, Any] = Field(default_factory=dict, description="Applied to every member first.")
    sweep: GridSweep | ListSweep | RandomSweep | SearchSweep = Field(discriminator="type")
    objective: Objective | None = Field(None, description="With a search sweep: the metric to minimize and bounds on others.")


class BatchCreated(BaseModel):
    id: str
    runs: list[str]


class AnalysisRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    problem: ProblemRef = Field(description="A library reference name[:variant] or an inline problem (linear).")
    overrides: dict[str, Any] = Field(default_factory=dict, description="{dotted.path: value}")
    analysis: Literal["frequency", "review", "qp"] = Field(
        description="frequency: Bode data of S and T of the unconstrained loop and the closed-loop poles; "
        "review: design findings; qp: the condensed QP matrices."
    )


class AnalysisRecord(BaseModel):
    """An analysis job: ``result`` when it succeeded, ``error`` when it failed (see
    docs/analyses.md for the result fields)."""

    id: str
    status: Literal["queued", "running", "succeeded", "failed"]
    analysis: Literal["frequency", "review", "qp"]
    problem_name: str = ""
    problem_ref: str = ""
    overrides: dict[str, Any] = Field(default_factory=dict)
    created_at: str | None = None
    started_at: str | None = None
    finished_at: str | None = None
    result: dict[str, Any] | None = None
    error: str | None = None


class SamplesMessage(BaseModel):
    """Stream message: samples in order of k (a k may repeat across the backlog/live seam or
    a retry: drop it)."""

    type: Literal["samples"] = "samples"
    samples: list[dict[str, Any]] = Field(
        description="Sample fields: k, t, x, y, meas, u, ref, md, status, iterations, solve_time_s, cost, predicted_x, predicted_u, info, poses, events."
    )
    created_at: list[float] | None = Field(
        None, description="Unix time at which the worker made each sample (live messages only)."
    )


class ChangeMessage(BaseModel):
    """Stream message: a live retuning was applied from step k."""

    type: Literal["change"] = "change"
    k: int
    t: float
    overrides: dict[str, Any]
    result: dict[str, Any] = Field(default_factory=dict)


class UpdateErrorMessage(BaseModel):
    """Stream message: a live retuning (PATCH /runs/{id}/parameters) that the running
    controller refused; the run goes on unchanged."""

    type: Literal["update_error"] = "update_error"
    k: int
    overrides: dict[str, Any]
    errors: list[ErrorItem]


class EndMessage(BaseModel):
    """The last stream message of a run."""

    type: Literal["end"] = "end"
    status: Literal["succeeded", "failed", "cancelled", "interrupted", "timeout"]
    error: str | None = None
    metrics: dict[str, Any] = Field(default_factory=dict)
    x_final: list[float] | None = None


STREAM_MESSAGES = (SamplesMessage, ChangeMessage, UpdateErrorMessage, EndMessage)
