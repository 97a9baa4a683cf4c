"""A rerun recording (.rrd) of a stored run, built from its Trajectory dict.

``recording_rrd(run, traj)`` takes the run record (``id``, ``problem_name``, ``status``,
``metrics``, ``problem``, as GET /api/runs/{id} gives it) and the Trajectory dict (GET
/api/runs/{id}/trajectory, or ``Trajectory.to_dict()``) and returns the bytes of an .rrd
file. It is pure data conversion: one private ``rr.RecordingStream`` per call, written
into memory (no global recording, no file, no network, no viewer), so concurrent calls in
the API's threads do not interfere.

The logging itself is :class:`RunLogger`, which takes samples in batches (time-first
arrays, a slice of a Trajectory dict); the live viewer (``server.views.rerun_live``) feeds
it the batches of the run's WebSocket stream, so the live view and the downloaded file
have the same entities and one row per sample in each.

Entity layout, every time-varying entity on two timelines, ``step`` (the sample index k)
and ``sim_time`` (t, a duration in seconds):

- ``states/<name>``, ``outputs/<name>``, ``measurements/<name>``, ``inputs/<name>``,
  ``references/<output name>``, ``disturbances/<name>`` (measured disturbances):
  ``rr.Scalars``, one row per sample; each also has a static ``rr.SeriesLines`` whose
  name carries the unit (``thetaL [rad]``).
- ``solver/solve_time_s``, ``solver/iterations``, ``solver/cost`` and ``info/<key>``
  (the solver's per-step info): ``rr.Scalars``, one row per sample. A value the
  trajectory holds as null (non-finite, or an info key a step did not report) is NaN,
  which the viewer draws as a gap, so every scalar entity has exactly one row per sample.
- ``solver/status``: ``rr.TextLog`` (level WARN) at the steps whose status is not
  ``solved`` (fallback, max_iter, ...); absent when every step solved.
- ``predictions/states/<name>`` and ``predictions/inputs/<name>``: when the trajectory has
  predictions, one ``rr.LineStrips2D`` per sample whose points are (time, value) over the
  horizon, time = t_k + j*ts (j = 0..N; float32, as rerun stores points).
- ``scene``: when the samples have poses (the problem's ``scene`` section, evaluated by
  the worker), a static ``rr.ViewCoordinates`` (right-handed, z up) and one entity per
  body, ``scene/<body name>``:

  - box, sphere, cylinder, arrow: a static shape in the body's own frame, with its
    colour — ``rr.Boxes3D`` (half sizes lx/2, ly/2, lz/2), ``rr.Ellipsoids3D`` (a sphere
    of the radius), ``rr.Cylinders3D`` (radius, length along the body's z, centred),
    ``rr.Arrows3D`` (from the body's origin along its +x, of the length, radius width/2)
    — and an ``rr.Transform3D`` per sample: the translation is the pose's position and
    the rotation a quaternion (rerun's x, y, z, w order) of the pose's roll, pitch, yaw
    (R = Rz(yaw) Ry(pitch) Rx(roll)). A size with fewer entries than the shape uses
    repeats its last one (a box of size [0.2] is a cube).
  - line: ``rr.LineStrips3D``, one strip per sample (its points are expressions of the
    state, in scene coordinates), with a static colour and radius width/2.
  - ``scene/path/<body name>``: a static ``rr.LineStrips3D`` through the positions the
    body took over the run, for every non-line body that moves (``scene/path_/...``
    if a body is itself called ``path``).

  Floats are float32 there too, as rerun stores them.
- ``events``: the hybrid plant's events as ``rr.TextLog`` at the event's own time (its
  ``t``) and the step it fell in; ``changes``: live retuning changes (``{k, t,
  overrides}``) as ``rr.TextLog``.
- ``run``: a static markdown ``rr.TextDocument`` with the problem, run id, status and
  metrics.

The application id is ``mpc-studio-<problem>-<run id>`` (characters outside
``[A-Za-z0-9_-]`` become ``_``) and the recording id is the run id.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

#: (trajectory key, names group, entity prefix)
SIGNALS = (
    ("x", "states", "states"),
    ("y", "outputs", "outputs"),
    ("meas", "measurements", "measurements"),
    ("u", "inputs", "inputs"),
    ("ref", "outputs", "references"),
    ("md", "measured_disturbances", "disturbances"),
)
SOLVER_SERIES = ("solve_time_s", "iterations", "cost")
SHAPES = ("box", "sphere", "cylinder", "arrow", "line")
_UNSAFE = re.compile(r"[^A-Za-z0-9_\-]")
#: a body "moves" (gets a path) when a coordinate of its position spans more than this (m)
PATH_MIN_SPAN = 1e-9


def application_id(run: dict[str, Any]) -> str:
    problem = str(run.get("problem_name") or "problem")
    return _UNSAFE.sub("_", f"mpc-studio-{problem}-{run.get('id') or 'run'}")


def new_stream(run: dict[str, Any]) -> Any:
    """A private RecordingStream for a run (application id, recording id = run id, name)."""
    import rerun as rr

    run_id = str(run.get("id") or "run")
    rec = rr.RecordingStream(application_id(run), recording_id=run_id, make_default=False, make_thread_default=False)
    if not rr.is_enabled(recording=rec):
        raise RuntimeError("rerun logging is disabled in this process (RERUN=off in the environment)")
    return rec


def recording_rrd(run: dict[str, Any], traj: dict[str, Any]) -> bytes:
    """The .rrd bytes of a run's recording (see the module docstring for the layout)."""
    rec = new_stream(run)
    mem = rec.memory_recording()
    try:
        logger = RunLogger(rec, run, traj)
        logger.log_batch(traj)
        logger.log_changes(traj.get("changes") or [])
        logger.finish()
        rec.flush()
        return mem.drain_as_bytes()
    finally:
        rec.disconnect()


def _floats(values: Sequence[Any]) -> np.ndarray:
    """A float column with None (and anything non-numeric) as NaN."""
    out = np.full(len(values), np.nan)
    for i, v in enumerate(values):
        try:
            out[i] = float(v)
        except (TypeError, ValueError):
            pass
    return out


def _matrix(rows: Sequence[Any], n: int) -> np.ndarray:
    if not n:
        return np.zeros((0, 0))
    try:
        arr = np.array(rows, dtype=float)  # None -> NaN
    except (TypeError, ValueError):
        return np.zeros((n, 0))
    return arr.reshape(n, -1)


def _labels(group: Sequence[str], width: int) -> list[str]:
    return [str(group[i]) if i < len(group) else str(i) for i in range(width)]


def quaternion_xyzw(roll: Any, pitch: Any, yaw: Any) -> Any:
    """The unit quaternion (x, y, z, w: rerun's order) of R = Rz(yaw) Ry(pitch) Rx(roll):
    a list for floats, an array (..., 4) for arrays of angles."""
    r, p, y = (np.asarray(a, dtype=float) / 2 for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    q = np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )
    return q.tolist() if q.ndim == 1 else q


def _rgb(color: Any) -> tuple[int, int, int]:
    text = str(color or "#4c78a8").lstrip("#")
    try:
        return int(text[0:2], 16), int(text[2:4], 16), int(text[4:6], 16)
    except ValueError:
        return 76, 120, 168


def _size(body: dict[str, Any], count: int) -> list[float]:
    """The body's first ``count`` sizes, the last one repeated if it gives fewer."""
    size = [float(v) for v in body.get("size") or [0.1]] or [0.1]
    return (size + [size[-1]] * count)[:count]


def scene_bodies(problem: Any) -> list[dict[str, Any]]:
    """The scene's bodies (name, shape, size, color) of a problem dict, [] without a scene."""
    scene = problem.get("scene") if isinstance(problem, dict) else None
    bodies = scene.get("bodies") if isinstance(scene, dict) else None
    return [b for b in bodies or [] if isinstance(b, dict) and b.get("name") and b.get("shape") in SHAPES]


class RunLogger:
    """Logs one run into a RecordingStream ``rec``, in batches of samples.

    ``run`` is the run record (for the ``run`` document and the scene's problem), ``traj``
    any dict with the run's ``names``, ``units``, ``ts``, ``mode`` and ``problem`` (the
    Trajectory dict, or the run record's ``info`` plus ``problem``). Call :meth:`log_batch` with consecutive batches (time-first arrays as in a Trajectory
    dict: ``t``, ``k``, ``x``, ..., ``info``, ``poses``, ``events``), :meth:`log_changes`,
    and :meth:`finish` (the path of the scene and the ``run`` document). Static data
    (series names, the scene's shapes) is logged once, with the first batch that has it."""

    def __init__(self, rec: Any, run: dict[str, Any], traj: dict[str, Any]) -> None:
        import rerun as rr

        self.rr, self.rec, self.run = rr, rec, run
        self.names: dict[str, list[str]] = traj.get("names") or {}
        self.units: dict[str, list[str]] = traj.get("units") or {}
        self.ts = traj.get("ts")
        self.mode = traj.get("mode", "closed_loop")
        self.bodies = scene_bodies(traj.get("problem") or run.get("problem"))
        names = {str(b["name"]) for b in self.bodies}
        self.path_root = "scene/path"
        while self.path_root.split("/")[1] in names:
            self.path_root += "_"
        self.n = 0
        self._static: set[str] = set()
        self._info_keys: list[str] = []
        self._steps: list[int] = []
        self._times: list[float] = []
        self._positions: dict[str, list[np.ndarray]] = {}  # per batch, (rows, 3)
        self._changes: set[str] = set()

    # ------------------------------------------------------------------ run document
    def log_document(self) -> None:
        """The static ``run`` document: the run record's status and metrics, the samples
        logged so far (logged again, replacing the last one, whenever called)."""
        text = _summary(self.run, self.mode, self.ts, self.n)
        self.rec.log("run", self.rr.TextDocument(text, media_type=self.rr.MediaType.MARKDOWN), static=True)

    def finish(self) -> None:
        """The scene's paths and the ``run`` document with the samples logged so far."""
        self.log_paths()
        self.log_document()

    # ------------------------------------------------------------------ samples
    def _static_once(self, path: str, archetype: Any) -> None:
        if path not in self._static:
            self._static.add(path)
            self.rec.log(path, archetype, static=True)

    def log_batch(self, traj: dict[str, Any]) -> None:
        """One batch of consecutive samples (time-first arrays); empty batches do nothing."""
        n = len(traj.get("t") or [])
        if not n:
            return
        rr, rec = self.rr, self.rec
        esc = rr.escape_entity_path_part
        t = _floats(traj["t"])
        steps = np.asarray(traj.get("k") or range(self.n, self.n + n), dtype=np.int64)
        index = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=t)]

        def scalars(path: str, column: np.ndarray, label: str | None = None) -> None:
            rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=column))
            if label is not None:
                self._static_once(path, rr.SeriesLines(names=label))

        for key, group, prefix in SIGNALS:
            arr = _matrix(traj.get(key) or [], n)
            labels = _labels(self.names.get(group, []), arr.shape[1])
            group_units = self.units.get(group, [])
            for i, name in enumerate(labels):
                unit = group_units[i] if i < len(group_units) else ""
                label = f"{name} ref" if prefix == "references" else name
                scalars(f"{prefix}/{esc(name)}", arr[:, i], f"{label} [{unit}]" if unit else label)
        for key in SOLVER_SERIES:
            if traj.get(key) is not None:
                scalars(f"solver/{key}", _floats(traj[key]), key)
        info = traj.get("info") or {}
        for key in info:
            if key not in self._info_keys:  # a key first reported now: NaN rows before
                self._info_keys.append(key)
                if self._steps:
                    rec.send_columns(
                        f"info/{esc(str(key))}",
                        indexes=[
                            rr.TimeColumn("step", sequence=self._steps),
                            rr.TimeColumn("sim_time", duration=self._times),
                        ],
                        columns=rr.Scalars.columns(scalars=np.full(len(self._steps), np.nan)),
                    )
        for key in self._info_keys:
            values = info.get(key)
            scalars(f"info/{esc(str(key))}", _floats(values if values is not None else [None] * n), str(key))

        status = traj.get("status") or []
        bad = [i for i, s in enumerate(status) if s != "solved"]
        if bad:
            rec.send_columns(
                "solver/status",
                indexes=[rr.TimeColumn("step", sequence=steps[bad]), rr.TimeColumn("sim_time", duration=t[bad])],
                columns=rr.TextLog.columns(text=[str(status[i]) for i in bad], level=["WARN"] * len(bad)),
            )

        for key, group in (("predicted_x", "states"), ("predicted_u", "inputs")):
            self._log_predictions(traj.get(key), self.names.get(group, []), f"predictions/{group}", index, t, n)
        self._log_poses(traj.get("poses"), steps, t, n)

        ev_k, ev_t, ev_text = [], [], []
        for i, evs in enumerate(traj.get("events") or []):
            for e in evs or []:
                ev_k.append(int(steps[i]))
                et = e.get("t") if isinstance(e, dict) else None
                ev_t.append(float(et) if isinstance(et, int | float) and math.isfinite(et) else float(t[i]))
                ev_text.append(_event_text(e))
        if ev_text:
            rec.send_columns(
                "events",
                indexes=[rr.TimeColumn("step", sequence=ev_k), rr.TimeColumn("sim_time", duration=ev_t)],
                columns=rr.TextLog.columns(text=ev_text, level=["INFO"] * len(ev_text)),
            )
        self._steps += [int(s) for s in steps]
        self._times += [float(v) for v in t]
        self.n += n

    def log_changes(self, changes: Iterable[Any]) -> None:
        """Live retuning changes (``{k, t, overrides}``) as text logs; one already logged
        (the same k and overrides) is skipped."""
        fresh = []
        for c in changes:
            if not isinstance(c, dict):
                continue
            key = json.dumps([c.get("k"), c.get("overrides", c)], sort_keys=True, default=str)
            if key not in self._changes:
                self._changes.add(key)
                fresh.append(c)
        if not fresh:
            return
        rr = self.rr
        self.rec.send_columns(
            "changes",
            indexes=[
                rr.TimeColumn("step", sequence=[int(c.get("k") or 0) for c in fresh]),
                rr.TimeColumn("sim_time", duration=[float(c.get("t") or 0.0) for c in fresh]),
            ],
            columns=rr.TextLog.columns(
                text=[json.dumps(c.get("overrides", c)) for c in fresh], level=["INFO"] * len(fresh)
            ),
        )

    def _log_predictions(
        self, pred: Any, group: Sequence[str], prefix: str, index: list[Any], t: np.ndarray, n: int
    ) -> None:
        """One line strip of (time, value) per sample and signal; skipped when any sample of
        the batch has no prediction or the horizons are ragged."""
        if not pred or len(pred) != n or any(p is None for p in pred):
            return
        try:
            arr = np.array(pred, dtype=float)  # (n, N, width)
        except (TypeError, ValueError):
            return
        if arr.ndim != 3 or arr.shape[1] == 0:
            return
        ts = self.ts
        dt = float(ts) if isinstance(ts, int | float) and ts > 0 else 1.0
        times = t[:, None] + dt * np.arange(arr.shape[1])[None, :]  # (n, N)
        esc = self.rr.escape_entity_path_part
        for i, name in enumerate(_labels(group, arr.shape[2])):
            strips = np.stack([times, arr[:, :, i]], axis=-1)  # (n, N, 2)
            self.rec.send_columns(
                f"{prefix}/{esc(name)}",
                indexes=index,
                columns=self.rr.LineStrips2D.columns(strips=np.ascontiguousarray(strips, dtype=np.float32)),
            )

    # ------------------------------------------------------------------ scene
    def _log_scene_statics(self) -> None:
        rr = self.rr
        self._static_once("scene", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        esc = rr.escape_entity_path_part
        for body in self.bodies:
            shape, color = body["shape"], _rgb(body.get("color"))
            archetype: Any
            if shape == "box":
                archetype = rr.Boxes3D(half_sizes=[[s / 2 for s in _size(body, 3)]], colors=[color])
            elif shape == "sphere":
                archetype = rr.Ellipsoids3D(half_sizes=[_size(body, 1) * 3], colors=[color])
            elif shape == "cylinder":
                radius, length = _size(body, 2)
                archetype = rr.Cylinders3D(lengths=[length], radii=[radius], colors=[color])
            elif shape == "arrow":
                length, width = _size(body, 2)
                archetype = rr.Arrows3D(vectors=[[length, 0.0, 0.0]], radii=[width / 2], colors=[color])
            else:  # line: the strips come per sample
                archetype = rr.LineStrips3D.from_fields(colors=[color], radii=[_size(body, 1)[0] / 2])
            self._static_once(f"scene/{esc(str(body['name']))}", archetype)

    def _log_poses(self, poses: Any, steps: np.ndarray, t: np.ndarray, n: int) -> None:
        if not self.bodies or not poses or len(poses) != n or not any(poses):
            return
        rr = self.rr
        self._log_scene_statics()
        esc = rr.escape_entity_path_part
        for body in self.bodies:
            name = str(body["name"])
            rows = [i for i, p in enumerate(poses) if isinstance(p, dict) and isinstance(p.get(name), dict)]
            if not rows:
                continue
            index = [rr.TimeColumn("step", sequence=steps[rows]), rr.TimeColumn("sim_time", duration=t[rows])]
            path = f"scene/{esc(name)}"
            if body["shape"] == "line":
                strips = [poses[i][name].get("points") or [] for i in rows]
                try:
                    arr = np.array(strips, dtype=np.float32)  # (rows, points, 3)
                except ValueError:
                    continue
                if arr.ndim == 3 and arr.shape[2] == 3:
                    self.rec.send_columns(path, indexes=index, columns=rr.LineStrips3D.columns(strips=arr))
                continue
            try:
                pos = np.array([poses[i][name].get("position") or [0.0] * 3 for i in rows], dtype=float)
                rot = np.array([poses[i][name].get("rotation") or [0.0] * 3 for i in rows], dtype=float)
            except ValueError:
                continue
            if pos.shape != (len(rows), 3) or rot.shape != (len(rows), 3):
                continue
            quat = quaternion_xyzw(rot[:, 0], rot[:, 1], rot[:, 2])
            self.rec.send_columns(path, indexes=index, columns=rr.Transform3D.columns(translation=pos, quaternion=quat))
            self._positions.setdefault(name, []).append(pos)

    def log_paths(self) -> None:
        """``<path root>/<body>``: static strips through the positions of the bodies that
        moved (logged again, replacing the last one, whenever called)."""
        rr = self.rr
        esc = rr.escape_entity_path_part
        for body in self.bodies:
            name = str(body["name"])
            pos = np.concatenate([np.zeros((0, 3)), *self._positions.get(name, [])])
            pos = pos[np.all(np.isfinite(pos), axis=1)]
            if len(pos) < 2 or float(np.max(np.ptp(pos, axis=0))) <= PATH_MIN_SPAN:
                continue
            r, g, b = _rgb(body.get("color"))
            self.rec.log(
                f"{self.path_root}/{esc(name)}",
                rr.LineStrips3D([pos.astype(np.float32)], colors=[(r, g, b, 160)], radii=rr.Radius.ui_points(1.0)),
                static=True,
            )


def _event_text(e: Any) -> str:
    if not isinstance(e, dict):
        return str(e)
    head = " ".join(str(e[k]) for k in ("type", "name") if e.get(k) is not None)
    rest = {k: v for k, v in e.items() if k not in ("type", "name", "t")}
    return f"{head} {json.dumps(rest)}".strip() if rest else head or json.dumps(e)


def _summary(run: dict[str, Any], mode: Any, ts: Any, n: int) -> str:
    lines = [
        f"# {run.get('problem_name') or 'problem'}",
        "",
        f"- run: `{run.get('id')}`",
        f"- status: {run.get('status', '?')}",
        f"- mode: {mode}, {n} samples, ts = {ts}",
    ]
    metrics = run.get("metrics") or {}
    if metrics:
        lines += ["", "| metric | value |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in metrics.items()]
    return "\n".join(lines) + "\n"
