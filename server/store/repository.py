"""The store: SQLAlchemy 2 tables and the repository the API and the supervisor use.

SQLite (a file under data/, WAL mode, foreign keys on) by default; any SQLAlchemy URL (Postgres
through ``postgresql+psycopg://``) by MPC_STUDIO_DATABASE_URL. Migrations are an ordered list
of schema versions applied at start-up and recorded in ``schema_version`` (the equivalent of
a linear Alembic history, without the dependency); version 1 is the schema below. The
``analyses`` table (added with issue 7) is new and touches no existing table, so migrate()
creates it when missing, as it does ``schema_version``, on every database whatever its
version; a change to an existing table needs a new step in MIGRATIONS.

Every method opens and closes its own short transaction, so the repository is safe to share
between the API's threads and the supervisor thread.
"""

from __future__ import annotations

import datetime as dt
import uuid
from collections.abc import Callable
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    create_engine,
    event,
    func,
    select,
    update,
)
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, load_only, mapped_column, sessionmaker

from . import codec

FINISHED = ("succeeded", "failed", "cancelled", "interrupted", "timeout")
ACTIVE = ("queued", "running")


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _utc(t: dt.datetime) -> dt.datetime:
    """SQLite hands back naive datetimes; they were stored in UTC."""
    return t if t.tzinfo else t.replace(tzinfo=dt.UTC)


def _iso(t: dt.datetime | None) -> str | None:
    return None if t is None else _utc(t).isoformat()


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class SchemaVersion(Base):
    __tablename__ = "schema_version"
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    applied_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_now)


class Batch(Base):
    __tablename__ = "batches"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_now)
    problem_name: Mapped[str] = mapped_column(String(200), default="")
    base: Mapped[dict[str, Any]] = mapped_column(JSON)
    sweep: Mapped[dict[str, Any]] = mapped_column(JSON)
    size: Mapped[int] = mapped_column(Integer, default=0)


class Run(Base):
    __tablename__ = "runs"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    status: Mapped[str] = mapped_column(String(16), index=True, default="queued")
    problem_name: Mapped[str] = mapped_column(String(200), index=True, default="")
    problem_ref: Mapped[str] = mapped_column(String(300), default="")
    problem: Mapped[dict[str, Any]] = mapped_column(JSON)
    overrides: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    parent_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    batch_id: Mapped[str | None] = mapped_column(ForeignKey("batches.id"), nullable=True, index=True)
    batch_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_now)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    versions: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    info: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)  # names, units, ts, mode
    x_final: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    n_samples: Mapped[int] = mapped_column(Integer, default=0)
    changes: Mapped[list[Any]] = mapped_column(JSON, default=list)  # live retuning: [{k, t, overrides}]


class SampleChunk(Base):
    __tablename__ = "sample_chunks"
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    k_first: Mapped[int] = mapped_column(Integer)
    k_last: Mapped[int] = mapped_column(Integer)
    payload: Mapped[bytes] = mapped_column(LargeBinary)


class Analysis(Base):
    """An analysis job (frequency, review, qp) and its result: queued, running, then
    succeeded (result set) or failed (error set)."""

    __tablename__ = "analyses"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    analysis: Mapped[str] = mapped_column(String(16))
    status: Mapped[str] = mapped_column(String(16), index=True, default="queued")
    problem_name: Mapped[str] = mapped_column(String(200), default="")
    problem_ref: Mapped[str] = mapped_column(String(300), default="")
    problem: Mapped[dict[str, Any]] = mapped_column(JSON)
    overrides: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_now)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)


ANALYSIS_FINISHED = ("succeeded", "failed")


def _analysis_dict(a: Analysis) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": a.id,
        "status": a.status,
        "analysis": a.analysis,
        "problem_name": a.problem_name,
        "problem_ref": a.problem_ref,
        "overrides": a.overrides,
        "created_at": _iso(a.created_at),
        "started_at": _iso(a.started_at),
        "finished_at": _iso(a.finished_at),
    }
    if a.status == "succeeded":
        out["result"] = a.result
    if a.status == "failed":
        out["error"] = a.error
    return out


def _migrate_v1(engine: Engine) -> None:
    Base.metadata.create_all(engine)


#: ordered schema versions; append new ones, never edit an applied one
MIGRATIONS: list[Callable[[Engine], None]] = [_migrate_v1]


#: the columns of a run's summary (GET /runs): what _run_dict(full=False) reads
SUMMARY = (
    Run.id, Run.status, Run.problem_name, Run.problem_ref, Run.parent_id, Run.batch_id, Run.batch_index,
    Run.created_at, Run.started_at, Run.finished_at, Run.error, Run.metrics, Run.n_samples,
)


def _run_dict(r: Run, full: bool = True) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": r.id,
        "status": r.status,
        "problem_name": r.problem_name,
        "problem_ref": r.problem_ref,
        "parent": r.parent_id,
        "batch_id": r.batch_id,
        "batch_index": r.batch_index,
        "created_at": _iso(r.created_at),
        "started_at": _iso(r.started_at),
        "finished_at": _iso(r.finished_at),
        "error": r.error,
        "metrics": r.metrics,
        "n_samples": r.n_samples,
    }
    start, end = r.started_at, r.finished_at
    if start is not None:
        out["wall_time_s"] = (_utc(end) - _utc(start)).total_seconds() if end is not None else None
    if full:
        out.update(
            problem=r.problem,
            overrides=r.overrides,
            versions=r.versions,
            info=r.info,
            x_final=r.x_final,
            changes=r.changes,
        )
    return out


FULL_MESSAGE = "the store is full (free disk space, or raise MPC_STUDIO_SQLITE_MAX_PAGES)"


def is_store_full(err: BaseException) -> bool:
    """True for the database's "no space" errors: SQLite's SQLITE_FULL (also from PRAGMA
    max_page_count), PostgreSQL's disk_full (SQLSTATE 53100)."""
    orig = getattr(err, "orig", err)
    if getattr(orig, "sqlstate", None) == "53100":
        return True
    return "database or disk is full" in str(orig)


class Store:
    """Runs, batches and samples. ``Store(url)`` migrates the schema on start."""

    def __init__(self, url: str) -> None:
        kwargs: dict[str, Any] = {"future": True}
        max_pages = 0
        if url.startswith("sqlite") and "max_page_count=" in url:
            # a size limit of the SQLite file (MPC_STUDIO_SQLITE_MAX_PAGES), set on every connection
            base, _, query = url.partition("?")
            params = dict(p.split("=", 1) for p in query.split("&") if "=" in p)
            max_pages = int(params.pop("max_page_count"))
            url = base + ("?" + "&".join(f"{k}={v}" for k, v in params.items()) if params else "")
        if url.startswith("sqlite"):
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
        self.engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):

            @event.listens_for(self.engine, "connect")
            def _pragmas(conn, _record):  # noqa: ANN001
                cur = conn.cursor()
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
                cur.execute("PRAGMA foreign_keys=ON")
                if max_pages:
                    cur.execute(f"PRAGMA max_page_count={max_pages:d}")
                cur.close()

        self.Session = sessionmaker(self.engine, expire_on_commit=False)
        self.migrate()

    def migrate(self) -> int:
        Base.metadata.tables["schema_version"].create(self.engine, checkfirst=True)
        Base.metadata.tables["analyses"].create(self.engine, checkfirst=True)  # additive (see the module docstring)
        with self.Session() as s:
            current = s.scalar(select(func.max(SchemaVersion.version))) or 0
        for version, step in enumerate(MIGRATIONS, start=1):
            if version > current:
                step(self.engine)
                with self.Session.begin() as s:
                    s.add(SchemaVersion(version=version))
        return len(MIGRATIONS)

    def close(self) -> None:
        self.engine.dispose()

    # ------------------------------------------------------------------ runs
    def create_run(
        self,
        *,
        problem: dict[str, Any],
        problem_ref: str,
        overrides: dict[str, Any],
        parent: str | None = None,
        batch_id: str | None = None,
        batch_index: int | None = None,
        session: Session | None = None,
    ) -> str:
        run_id = uuid.uuid4().hex
        row = Run(
            id=run_id,
            status="queued",
            problem_name=str(problem.get("name", "")),
            problem_ref=problem_ref,
            problem=problem,
            overrides=overrides,
            parent_id=parent,
            batch_id=batch_id,
            batch_index=batch_index,
            changes=[],
        )
        if session is not None:
            session.add(row)
            return run_id
        with self.Session.begin() as s:
            s.add(row)
        return run_id

    def get_run(self, run_id: str, full: bool = True) -> dict[str, Any] | None:
        with self.Session() as s:
            r = s.get(Run, run_id)
            return None if r is None else _run_dict(r, full)

    def run_exists(self, run_id: str) -> bool:
        with self.Session() as s:
            return s.get(Run, run_id) is not None

    def list_runs(
        self,
        *,
        status: str | None = None,
        problem: str | None = None,
        batch_id: str | None = None,
        offset: int = 0,
        limit: int = 50,
    ) -> tuple[list[dict[str, Any]], int]:
        q = select(Run)
        if status:
            q = q.where(Run.status == status)
        if problem:
            q = q.where(Run.problem_name == problem)
        if batch_id:
            q = q.where(Run.batch_id == batch_id)
        with self.Session() as s:
            total = s.scalar(select(func.count()).select_from(q.subquery())) or 0
            order = (Run.batch_index, Run.created_at) if batch_id else (Run.created_at.desc(), Run.id)
            # the summary only: the problem, versions, info, ... columns stay in the database
            rows = s.scalars(q.options(load_only(*SUMMARY)).order_by(*order).offset(offset).limit(limit)).all()
            return [_run_dict(r, full=False) for r in rows], int(total)

    def mark_started(
        self, run_id: str, info: dict[str, Any] | None = None, versions: dict[str, Any] | None = None
    ) -> None:
        with self.Session.begin() as s:
            values: dict[str, Any] = {"status": "running", "started_at": _now()}
            if info is not None:
                values["info"] = codec.json_safe(info)
            if versions is not None:
                values["versions"] = versions
            s.execute(update(Run).where(Run.id == run_id, Run.status.in_(ACTIVE)).values(**values))

    def set_info(self, run_id: str, info: dict[str, Any], versions: dict[str, Any]) -> None:
        with self.Session.begin() as s:
            s.execute(update(Run).where(Run.id == run_id).values(info=info, versions=versions))

    def append_samples(self, run_id: str, samples: list[dict[str, Any]]) -> int:
        """Store a chunk; samples whose k is already stored are dropped (retries). Returns
        the number stored."""
        if not samples:
            return 0
        with self.Session.begin() as s:
            r = s.get(Run, run_id, with_for_update=True)
            if r is None:
                return 0
            fresh = [x for x in samples if int(x["k"]) >= r.n_samples]
            if not fresh:
                return 0
            seq = s.scalar(select(func.count()).where(SampleChunk.run_id == run_id)) or 0
            s.add(
                SampleChunk(
                    run_id=run_id,
                    seq=int(seq),
                    k_first=int(fresh[0]["k"]),
                    k_last=int(fresh[-1]["k"]),
                    payload=codec.encode(fresh),
                )
            )
            r.n_samples = int(fresh[-1]["k"]) + 1
            return len(fresh)

    def append_encoded(self, run_id: str, k_first: int, k_last: int, payload: bytes) -> int:
        """Store a chunk the worker has encoded (``codec.encode_samples``) for samples
        k_first..k_last, as ``append_samples`` does: samples already stored are dropped (a
        chunk that overlaps them is decoded and its fresh part stored). Returns the number
        stored."""
        with self.Session.begin() as s:
            r = s.get(Run, run_id, with_for_update=True)
            return 0 if r is None else self._add_chunk(s, r, k_first, k_last, payload)

    @staticmethod
    def _add_chunk(s: Session, r: Run, k_first: int, k_last: int, payload: bytes) -> int:
        if k_last < r.n_samples:
            return 0
        if k_first < r.n_samples:  # a retry's overlap: rare, so the slow way
            k_first, (payload, _) = r.n_samples, codec.from_k(payload, r.n_samples)
        seq = s.scalar(select(func.count()).where(SampleChunk.run_id == r.id)) or 0
        s.add(SampleChunk(run_id=r.id, seq=int(seq), k_first=k_first, k_last=k_last, payload=payload))
        r.n_samples = k_last + 1
        return k_last - k_first + 1

    def read_samples(self, run_id: str, from_k: int = 0) -> list[dict[str, Any]]:
        with self.Session() as s:
            rows = s.scalars(
                select(SampleChunk)
                .where(SampleChunk.run_id == run_id, SampleChunk.k_last >= from_k)
                .order_by(SampleChunk.seq)
            ).all()
            out: list[dict[str, Any]] = []
            for row in rows:
                out += [x for x in codec.decode(row.payload) if x["k"] >= from_k]
            return out

    def read_chunks(self, run_id: str, from_k: int = 0) -> list[tuple[int, int, int, bytes]]:
        """The stored chunks holding k >= from_k, undecoded: (seq, k_first, k_last, payload)."""
        with self.Session() as s:
            rows = s.execute(
                select(SampleChunk.seq, SampleChunk.k_first, SampleChunk.k_last, SampleChunk.payload)
                .where(SampleChunk.run_id == run_id, SampleChunk.k_last >= from_k)
                .order_by(SampleChunk.seq)
            ).all()
            return [(int(r[0]), int(r[1]), int(r[2]), bytes(r[3])) for r in rows]

    def finish_run(
        self,
        run_id: str,
        status: str,
        *,
        error: str | None = None,
        metrics: dict[str, Any] | None = None,
        x_final: list[Any] | None = None,
        chunk: tuple[int, int, bytes] | None = None,
    ) -> bool:
        """Set a final status once; a run already finished keeps its first one. ``chunk``
        (k_first, k_last, payload), the run's last samples, is stored in the same transaction
        as ``append_encoded`` stores it (and not at all if the run had already ended)."""
        assert status in FINISHED
        with self.Session.begin() as s:
            if chunk is not None:
                r = s.get(Run, run_id, with_for_update=True)
                if r is None or r.status not in ACTIVE:
                    return False
                self._add_chunk(s, r, *chunk)
            res = s.execute(
                update(Run)
                .where(Run.id == run_id, Run.status.in_(ACTIVE))
                .values(
                    status=status,
                    error=error,
                    metrics=codec.json_safe(metrics),
                    x_final=codec.json_safe(x_final),
                    finished_at=_now(),
                )
            )
            return bool(getattr(res, "rowcount", 0))

    def add_change(self, run_id: str, change: dict[str, Any]) -> None:
        with self.Session.begin() as s:
            r = s.get(Run, run_id, with_for_update=True)
            if r is not None:
                r.changes = [*r.changes, codec.json_safe(change)]

    def interrupt_unfinished(self, reason: str = "the server stopped while the run was queued or running") -> int:
        """Runs still queued or running become interrupted (and analyses failed, saying so);
        returns the number of runs."""
        with self.Session.begin() as s:
            res = s.execute(
                update(Run).where(Run.status.in_(ACTIVE)).values(status="interrupted", error=reason, finished_at=_now())
            )
            s.execute(
                update(Analysis)
                .where(Analysis.status.in_(ACTIVE))
                .values(
                    status="failed",
                    error="interrupted: the server stopped while the analysis was queued or running",
                    finished_at=_now(),
                )
            )
            return int(getattr(res, "rowcount", 0) or 0)

    # ------------------------------------------------------------------ analyses
    def create_analysis(
        self, *, analysis: str, problem: dict[str, Any], problem_ref: str, overrides: dict[str, Any]
    ) -> str:
        analysis_id = uuid.uuid4().hex
        with self.Session.begin() as s:
            s.add(
                Analysis(
                    id=analysis_id,
                    analysis=analysis,
                    status="queued",
                    problem_name=str(problem.get("name", "")),
                    problem_ref=problem_ref,
                    problem=problem,
                    overrides=overrides,
                )
            )
        return analysis_id

    def get_analysis(self, analysis_id: str) -> dict[str, Any] | None:
        with self.Session() as s:
            a = s.get(Analysis, analysis_id)
            return None if a is None else _analysis_dict(a)

    def mark_analysis_started(self, analysis_id: str) -> None:
        with self.Session.begin() as s:
            s.execute(
                update(Analysis)
                .where(Analysis.id == analysis_id, Analysis.status.in_(ACTIVE))
                .values(status="running", started_at=_now())
            )

    def finish_analysis(
        self, analysis_id: str, status: str, *, result: dict[str, Any] | None = None, error: str | None = None
    ) -> bool:
        """Set the final status (succeeded or failed) once; the first ending stands."""
        assert status in ANALYSIS_FINISHED
        with self.Session.begin() as s:
            res = s.execute(
                update(Analysis)
                .where(Analysis.id == analysis_id, Analysis.status.in_(ACTIVE))
                .values(status=status, result=codec.json_safe(result), error=error, finished_at=_now())
            )
            return bool(getattr(res, "rowcount", 0))

    # ------------------------------------------------------------------ batches
    def create_batch(
        self,
        *,
        base: dict[str, Any],
        sweep: dict[str, Any],
        members: list[tuple[dict[str, Any], dict[str, Any]]],
        problem_ref: str,
        size: int | None = None,
    ) -> tuple[str, list[str]]:
        """A batch and its member runs, in one transaction: members are (problem, overrides).
        ``size`` is the planned member count when more are added later (a search)."""
        batch_id = uuid.uuid4().hex
        ids: list[str] = []
        planned = len(members) if size is None else max(size, len(members))
        with self.Session.begin() as s:
            s.add(Batch(id=batch_id, problem_name=str(base.get("name", "")), base=base, sweep=sweep, size=planned))
            s.flush()
            for i, (problem, overrides) in enumerate(members):
                ids.append(
                    self.create_run(
                        problem=problem,
                        problem_ref=problem_ref,
                        overrides=overrides,
                        batch_id=batch_id,
                        batch_index=i,
                        session=s,
                    )
                )
        return batch_id, ids

    def add_batch_members(
        self,
        batch_id: str,
        members: list[tuple[dict[str, Any], dict[str, Any], int]],
        problem_ref: str,
        failed: dict[int, str] | None = None,
    ) -> list[str]:
        """More member runs of a batch, (problem, overrides, index) each, in one transaction;
        ``failed`` {index: error} are members that end at once as failed (settings a search
        proposed that do not make a valid problem)."""
        ids = []
        failed = failed or {}
        with self.Session.begin() as s:
            for problem, overrides, index in members:
                run_id = self.create_run(
                    problem=problem, problem_ref=problem_ref, overrides=overrides, batch_id=batch_id, batch_index=index, session=s
                )
                ids.append(run_id)
                if index in failed:
                    s.flush()
                    s.execute(
                        update(Run).where(Run.id == run_id).values(status="failed", error=failed[index], finished_at=_now())
                    )
        return ids

    def close_batch(self, batch_id: str, note: str) -> None:
        """No more members: the batch's size becomes its member count, and its sweep records
        why (``sweep.stopped``)."""
        with self.Session.begin() as s:
            b = s.get(Batch, batch_id)
            if b is None:
                return
            n = s.scalar(select(func.count()).select_from(Run).where(Run.batch_id == batch_id)) or 0
            if n < b.size:
                b.size = int(n)
                b.sweep = {**b.sweep, "stopped": note}

    def close_unfilled_batches(self, note: str) -> int:
        """Close every batch with fewer members than planned (searches a restart stopped)."""
        with self.Session() as s:
            counts = dict(
                s.execute(select(Run.batch_id, func.count()).where(Run.batch_id.is_not(None)).group_by(Run.batch_id)).all()
            )
            unfilled = [bid for bid, size in s.execute(select(Batch.id, Batch.size)).all() if counts.get(bid, 0) < size]
        for batch_id in unfilled:
            self.close_batch(batch_id, note)
        return len(unfilled)

    def get_batch(self, batch_id: str) -> dict[str, Any] | None:
        with self.Session() as s:
            b = s.get(Batch, batch_id)
            if b is None:
                return None
            q = select(Run).options(load_only(Run.id, Run.batch_index, Run.status, Run.overrides, Run.metrics, Run.error))
            rows = s.scalars(q.where(Run.batch_id == batch_id).order_by(Run.batch_index)).all()
            counts: dict[str, int] = {}
            for r in rows:
                counts[r.status] = counts.get(r.status, 0) + 1
            done = sum(counts.get(k, 0) for k in FINISHED)
            return {
                "id": b.id,
                "created_at": _iso(b.created_at),
                "problem_name": b.problem_name,
                "sweep": b.sweep,
                "size": b.size,
                "counts": counts,
                "finished": done,
                "progress": done / b.size if b.size else 1.0,
                "status": "finished" if done == b.size else "running",
                "members": [
                    {
                        "id": r.id,
                        "index": r.batch_index,
                        "status": r.status,
                        "overrides": r.overrides,
                        "metrics": r.metrics,
                        "error": r.error,
                    }
                    for r in rows
                ],
            }
