"""Tuning: a seeded search over problem settings (weights, horizons, ...) for the best value
of one closed-loop metric, subject to bounds on others.

The search proposes override sets (``{dotted.path: value}``, as batches take them), is told
each run's metrics, and proposes the next ones. Two methods, both Optuna samplers:

* ``random``: independent uniform (or log-uniform) draws, the baseline any model-based
  method must beat with the same budget;
* ``tpe``: Optuna's tree-structured Parzen estimator (multivariate, with the constrained
  variant of Watanabe & Hutter, c-TPE): the first ``startup`` trials are random draws, then
  each proposal maximizes the ratio of a density fitted to the best trials to one fitted to
  the rest; infeasible trials rank below every feasible one. TPE was chosen over a Gaussian
  process because closed-loop metrics are not smooth in the settings (a bound that becomes
  active, a settling time that jumps by one sample, a run that fails), it handles integer
  and log-scaled parameters natively, and it costs milliseconds per proposal.

Proposals come in generations of ``parallel`` trials: a generation is asked for only when
every trial of the previous one has been told, in trial order. The proposals therefore
depend on the seed and on the metrics only, not on which run finished first, so a search is
reproducible on any number of workers with the same ``parallel``.

A trial's objective is the metric's value; a constraint ``{metric, max}`` holds when the
metric is <= max (``min`` likewise). A trial whose run failed, or whose objective metric is
undefined (``settling_time_s`` of a run that never settles), is a failed trial: the model
ignores it and the evidence table says why. An undefined constraint metric is a violation.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from .errors import ProblemError

METHODS = ("tpe", "random")


@dataclass(frozen=True)
class Param:
    """One searched setting: a dotted override path and its range."""

    path: str
    low: float
    high: float
    log: bool = False
    integer: bool = False

    def check(self, where: str) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ProblemError("the range must be finite", where)
        if not self.low <= self.high:
            raise ProblemError(f"low ({self.low:g}) is greater than high ({self.high:g})", where)
        if self.log and self.low <= 0:
            raise ProblemError("log-scaled ranges need low > 0", where)
        if self.integer and math.ceil(self.low) > math.floor(self.high):
            raise ProblemError(f"no integer in [{self.low:g}, {self.high:g}]", where)


@dataclass(frozen=True)
class Constraint:
    metric: str
    max: float | None = None
    min: float | None = None

    def violation(self, metrics: Mapping[str, Any]) -> float:
        """How far the metric is outside its bound (0 when it holds; inf when undefined)."""
        v = _number(metrics.get(self.metric))
        if v is None:
            return math.inf
        out = 0.0
        if self.max is not None:
            out = max(out, v - self.max)
        if self.min is not None:
            out = max(out, self.min - v)
        return out


@dataclass(frozen=True)
class Objective:
    """Minimize ``metric`` subject to ``constraints``."""

    metric: str
    constraints: tuple[Constraint, ...] = ()

    def evaluate(self, metrics: Mapping[str, Any] | None) -> dict[str, Any]:
        """{value, violation, feasible, reason} of one trial's metrics (None: the run failed)."""
        if metrics is None:
            return {"value": None, "violation": None, "feasible": False, "reason": "the run did not succeed"}
        value = _number(metrics.get(self.metric))
        viol = sum(c.violation(metrics) for c in self.constraints)
        reason = None
        if value is None:
            reason = f"{self.metric} is undefined for this run" if self.metric in metrics else f"the run has no metric {self.metric!r}"
        elif viol > 0:
            broken = [c.metric for c in self.constraints if c.violation(metrics) > 0]
            reason = "violates " + ", ".join(broken)
        return {"value": value, "violation": viol, "feasible": value is not None and viol == 0, "reason": reason}


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass
class Search:
    """A seeded search: ``ask()`` the next generation, ``tell(i, metrics)`` each result."""

    params: Sequence[Param]
    objective: Objective
    trials: int
    method: str = "tpe"
    seed: int = 0
    parallel: int = 1
    startup: int | None = None  # TPE's random start; default min(10, max(4, trials // 4))
    _asked: list[dict[str, Any]] = field(default_factory=list, init=False)
    _told: dict[int, dict[str, Any] | None] = field(default_factory=dict, init=False)
    _pending: dict[int, Any] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ProblemError(f"unknown method {self.method!r}; one of {', '.join(METHODS)}", "method")
        if not self.params:
            raise ProblemError("needs at least one parameter", "ranges")
        if self.trials < 1:
            raise ProblemError("needs at least one trial", "trials")
        if self.parallel < 1:
            raise ProblemError("must be at least 1", "parallel")
        for p in self.params:
            p.check(f"ranges.{p.path}")
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        if self.method == "random":
            sampler: Any = optuna.samplers.RandomSampler(seed=self.seed)
        else:
            n0 = self.startup if self.startup is not None else min(10, max(4, self.trials // 4))
            with warnings.catch_warnings():  # multivariate TPE and its constraints are "experimental"
                warnings.simplefilter("ignore")
                sampler = optuna.samplers.TPESampler(
                    seed=self.seed,
                    n_startup_trials=n0,
                    multivariate=True,
                    constant_liar=True,  # trials of one generation are asked before any is told
                    constraints_func=_constraints if self.objective.constraints else None,
                )
        self._study = optuna.create_study(direction="minimize", sampler=sampler)
        self._integer = {p.path for p in self.params if p.integer}
        self._dists: dict[str, Any] = {
            p.path: (
                optuna.distributions.IntDistribution(math.ceil(p.low), math.floor(p.high), log=p.log)
                if p.integer
                else optuna.distributions.FloatDistribution(p.low, p.high, log=p.log)
            )
            for p in self.params
        }

    @property
    def asked(self) -> int:
        return len(self._asked)

    @property
    def done(self) -> bool:
        return len(self._told) == self.trials

    def ready(self) -> bool:
        """True when the next generation may be asked for (every asked trial is told)."""
        return len(self._told) == len(self._asked) and len(self._asked) < self.trials

    def ask(self) -> list[tuple[int, dict[str, Any]]]:
        """The next generation: [(trial index, overrides)], up to ``parallel`` of them."""
        if not self.ready():
            return []
        out = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(min(self.parallel, self.trials - len(self._asked))):
                trial = self._study.ask(self._dists)
                values = {p: (int(v) if p in self._integer else float(v)) for p, v in trial.params.items()}
                i = len(self._asked)
                self._asked.append(values)
                self._pending[i] = trial
                out.append((i, dict(values)))
        return out

    def tell(self, index: int, metrics: Mapping[str, Any] | None) -> None:
        """The metrics of trial ``index`` (None: its run failed, was cancelled, ...). A
        generation is handed to the model in trial order once all of it is in."""
        if index in self._told or not 0 <= index < len(self._asked):
            raise ValueError(f"trial {index} was not asked for, or was told already")
        self._told[index] = dict(metrics) if metrics is not None else None
        if len(self._told) < len(self._asked):
            return
        import optuna

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for i in sorted(self._pending):
                trial = self._pending.pop(i)
                ev = self.objective.evaluate(self._told[i])
                if ev["value"] is None:
                    self._study.tell(trial, state=optuna.trial.TrialState.FAIL)
                    continue
                if self.objective.constraints:
                    m = self._told[i] or {}
                    trial.set_user_attr("constraints", [min(c.violation(m), 1e300) for c in self.objective.constraints])
                self._study.tell(trial, ev["value"])

    def stop(self) -> None:
        """No more proposals (a cancelled search): the trials told so far stand."""
        self.trials = len(self._asked)


def _constraints(trial: Any) -> Sequence[float]:
    return trial.user_attrs.get("constraints", [1.0])


def evidence(objective: Objective, trials: Sequence[tuple[dict[str, Any], Mapping[str, Any] | None, str]]) -> dict[str, Any]:
    """The evidence of a search: one row per trial (its settings, the objective's value, the
    constraint metrics, feasible or why not) and the best feasible trial (the one with the
    least violation if none is feasible). ``trials`` are (overrides, metrics or None, status)
    in trial order."""
    rows = []
    for i, (overrides, metrics, status) in enumerate(trials):
        finished = status not in ("queued", "running")
        ev = objective.evaluate(metrics if status == "succeeded" else None) if finished else None
        row: dict[str, Any] = {"trial": i, "status": status, "settings": dict(overrides)}
        row["objective"] = ev["value"] if ev else None
        row["constraints"] = {c.metric: (metrics or {}).get(c.metric) for c in objective.constraints}
        row["feasible"] = bool(ev and ev["feasible"])
        row["violation"] = ev["violation"] if ev else None
        if ev is None:
            row["reason"] = None  # still queued or running
        else:
            row["reason"] = ev["reason"] if status == "succeeded" else f"the run {status}"
        rows.append(row)
    feasible = [r for r in rows if r["feasible"]]
    best = None
    if feasible:
        best = min(feasible, key=lambda r: (r["objective"], r["trial"]))
    else:
        scored = [r for r in rows if r["objective"] is not None and r["violation"] is not None and math.isfinite(r["violation"])]
        if scored:
            best = min(scored, key=lambda r: (r["violation"], r["objective"], r["trial"]))
    running_best: list[float | None] = []
    cur: float | None = None
    for r in rows:
        if r["feasible"] and (cur is None or r["objective"] < cur):
            cur = r["objective"]
        running_best.append(cur)
    for r, b in zip(rows, running_best, strict=True):
        r["best_so_far"] = b
    return {"rows": rows, "best": best, "feasible": len(feasible)}


def objective_from_dict(data: Mapping[str, Any]) -> Objective:
    cons = []
    for i, c in enumerate(data.get("constraints") or []):
        if c.get("max") is None and c.get("min") is None:
            raise ProblemError("needs max or min", f"objective.constraints.{i}")
        cons.append(Constraint(metric=c["metric"], max=c.get("max"), min=c.get("min")))
    return Objective(metric=data["metric"], constraints=tuple(cons))
