"""The live 3-D view of a run: one viser server inside the API process, on loopback only.

:class:`Viewer` owns a ``viser.ViserServer(host="127.0.0.1", port=settings.viser_port)``
(``MPC_STUDIO_VISER_PORT=0``: a free port the OS picks; ``MPC_STUDIO_VISER=false``: no
viser at all). It is created in the app's lifespan and stopped on shutdown. One run is
shown at a time (``show(run_id)``, PUT /api/viewer) to every connected client.

What it draws, from the run's stored problem (its ``scene``) and the samples' ``poses``
(computed in the worker; the server only applies them):

- ``/bodies/<name>``: each scene body (box, sphere, cylinder, arrow along the body's z
  axis, line) with its size and colour, posed at the shown sample.
- ``/path/<name>``: the path each moving body took over the samples received so far (a
  line's path is that of its last point), in a paler colour.
- ``/predicted/<name>``: the controller's predicted trajectory at the shown sample: a
  sample's ``predicted_poses`` when the worker attached them (solvers.scene_predict),
  else the bodies whose position is made of bare state names and numbers (``["p", "0",
  "0"]``) read from ``predicted_x`` directly - name lookups, no evaluation.
- ``/reference/<name>`` and ``/reference_path/<name>``: the reference at the shown sample
  (a translucent marker) and over the run, for the bodies whose position is made of
  numbers and names of outputs that carry a reference (the cart's ``p``, the quadrotor's
  ``X, Y, Z``); no other reference can be posed without evaluating the scene.

GUI (viser's panel): Play / Pause, a scrub slider over k, a speed slider (0.25x .. 4x of
real time, ``ts`` per sample), and "follow live" (show the newest sample as it arrives).

Threads: the Hub subscription of the shown run is an asyncio task on the API's loop
(reading the stored backlog first in the thread pool, dropping repeated k); a player
thread advances playback and writes the viser handles; viser's callbacks run on viser's
own threads. All share one lock. :meth:`read_nodes` reads the node state back from the
viser handles (``position``, ``wxyz``, ``points``), not from this module's bookkeeping.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from starlette.concurrency import run_in_threadpool

from ..config import Settings

log = logging.getLogger("mpc_studio.viewer")

FPS = 30.0
SPEED_MIN, SPEED_MAX = 0.25, 4.0
FINISHED = ("succeeded", "failed", "cancelled", "interrupted", "timeout")
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
#: path and reference-path line strips are decimated to at most this many points
MAX_PATH_POINTS = 2000


class ViewerError(Exception):
    """A request the viewer refuses: ``status`` (404, 409, 422), ``path`` and ``message``."""

    def __init__(self, status: int, path: str, message: str) -> None:
        super().__init__(message)
        self.status, self.path, self.message = status, path, message


def _rgb(color: str) -> tuple[int, int, int]:
    c = color.lstrip("#")
    return int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16)


#: the colour of predicted trajectories (the studio's plots draw predictions in the same orange)
PREDICTED_RGB = (255, 127, 14)


def _pale(rgb: tuple[int, int, int], amount: float = 0.55) -> tuple[int, int, int]:
    r, g, b = rgb
    return tuple(int(round(v + (255 - v) * amount)) for v in (r, g, b))  # type: ignore[return-value]


def _size(size: list[float], n: int, default: list[float]) -> list[float]:
    out = [float(v) for v in size[:n]]
    while len(out) < n:
        out.append(out[-1] if out else default[len(out)])
    return out


def _segments(points: Any) -> np.ndarray:
    """A polyline's points (n, 3) as viser line segments (n - 1, 2, 3)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(p) < 2:
        p = np.vstack([p, p]) if len(p) else np.zeros((2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def _decimate(points: list[list[float]]) -> list[list[float]]:
    if len(points) <= MAX_PATH_POINTS:
        return points
    step = math.ceil(len(points) / MAX_PATH_POINTS)
    return points[::step] + ([points[-1]] if (len(points) - 1) % step else [])


def _lookup_map(exprs: list[str], names: list[str]) -> list[tuple[str, float]] | None:
    """A position made only of numbers and bare names: per coordinate ("c", value) or
    ("i", index into names); None when a coordinate is anything else."""
    out: list[tuple[str, float]] = []
    for text in exprs:
        s = str(text).strip()
        if _NUMBER.match(s):
            out.append(("c", float(s)))
        elif s in names:
            out.append(("i", float(names.index(s))))
        else:
            return None
    return out


def _apply_map(m: list[tuple[str, float]], row: Any) -> list[float] | None:
    out = []
    for kind, v in m:
        if kind == "c":
            out.append(v)
        else:
            i = int(v)
            if row is None or i >= len(row) or row[i] is None:
                return None
            out.append(float(row[i]))
    return out


@dataclass
class _Frame:
    """What the viewer keeps of one sample."""

    k: int
    t: float
    poses: dict[str, Any]
    predicted: dict[str, list[list[float]]]
    reference: dict[str, list[float]]


@dataclass
class _Show:
    """The shown run: its scene, the samples received, playback state."""

    run_id: str
    gen: int
    bodies: list[dict[str, Any]]
    status: str
    states: list[str] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)
    ts: float = 0.1
    frames: list[_Frame] = field(default_factory=list)
    ks: list[int] = field(default_factory=list)
    ended: bool = False
    index: int = -1  # the frame shown
    cursor: float = 0.0  # playback position in frames
    dirty_paths: bool = True
    last_paths: float = 0.0
    pred_maps: dict[str, list[tuple[str, float]]] = field(default_factory=dict)
    ref_maps: dict[str, list[tuple[str, float]]] = field(default_factory=dict)

    def set_names(self, run: dict[str, Any]) -> None:
        """The signal names and ts the worker recorded (absent while the run is queued), and
        the lookup maps of predictions and references built from them."""
        info = run.get("info") or {}
        names = info.get("names") or {}
        self.states = list(names.get("states") or [])
        self.outputs = list(names.get("outputs") or [])
        ts = info.get("ts") or ((run.get("problem") or {}).get("controller") or {}).get("ts")
        self.ts = float(ts) if ts else 0.1
        self.pred_maps, self.ref_maps = {}, {}
        for b in self.bodies:
            pos = b["points"][-1] if b.get("shape") == "line" else b.get("position", ["0", "0", "0"])
            m = _lookup_map(pos, self.states) if self.states else None
            if m is not None and any(kind == "i" for kind, _ in m):
                self.pred_maps[b["name"]] = m
            m = _lookup_map(pos, self.outputs) if self.outputs and b.get("shape") != "line" else None
            if m is not None and any(kind == "i" for kind, _ in m):
                self.ref_maps[b["name"]] = m

    def frame_of(self, s: dict[str, Any]) -> _Frame:
        predicted = s.get("predicted_poses")
        if not isinstance(predicted, dict):
            predicted = {}
            px = s.get("predicted_x")
            if px and self.pred_maps and len(px[0]) == len(self.states):
                for name, m in self.pred_maps.items():
                    pts = [p for p in (_apply_map(m, row) for row in px) if p is not None]
                    if len(pts) >= 2:
                        predicted[name] = pts
        reference: dict[str, list[float]] = {}
        ref = s.get("ref")
        if isinstance(ref, list) and ref and not isinstance(ref[0], list):
            for name, m in self.ref_maps.items():
                p = _apply_map(m, ref)
                if p is not None:
                    reference[name] = p
        return _Frame(int(s["k"]), float(s.get("t") or 0.0), s.get("poses") or {}, predicted, reference)


class Viewer:
    """The viser server of the API process and the run it shows (see the module docstring)."""

    def __init__(self, settings: Settings, service: Any) -> None:
        self.settings = settings
        self.service = service
        self.server: Any = None
        self._lock = threading.RLock()
        self._show: _Show | None = None
        self._gen = 0
        self._task: asyncio.Task[None] | None = None
        self._stop = threading.Event()
        self._player: threading.Thread | None = None
        self._nodes: dict[str, Any] = {}  # viser node name -> handle (this run's nodes)
        self._playing = False
        self._follow = True
        self._speed = 1.0
        self._gui: dict[str, Any] = {}
        self._tick_failed = False

    # ------------------------------------------------------------------ lifecycle
    @property
    def enabled(self) -> bool:
        return self.server is not None

    def start(self) -> None:
        if not self.settings.viser:
            return
        import viser

        self.server = viser.ViserServer(
            host="127.0.0.1", port=self.settings.viser_port, label="MPC Studio", verbose=False
        )
        self.server.scene.set_up_direction("+z")
        self._build_gui()
        self._stop.clear()
        self._player = threading.Thread(target=self._play_loop, name="viser-player", daemon=True)
        self._player.start()
        log.info("viser on http://127.0.0.1:%d/", self.server.get_port())

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None
        self._stop.set()
        if self._player is not None:
            self._player.join(timeout=5.0)
            self._player = None
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.stop()
            self.server = None

    @property
    def url(self) -> str | None:
        return f"http://127.0.0.1:{self.server.get_port()}/" if self.server is not None else None

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        self._gui["info"] = gui.add_markdown("No run shown: pick one in the studio.")
        play = gui.add_button("Play", icon=None)
        pause = gui.add_button("Pause")
        follow = gui.add_checkbox("Follow live", initial_value=True, hint="Show the newest sample as it arrives")
        scrub = gui.add_slider("k", min=0, max=1, step=1, initial_value=0, disabled=True)
        speed = gui.add_slider("Speed", min=SPEED_MIN, max=SPEED_MAX, step=0.25, initial_value=1.0, hint="x real time")
        self._gui.update(play=play, pause=pause, follow=follow, scrub=scrub, speed=speed)

        @play.on_click
        def _(_: Any) -> None:
            self.set_playing(True)

        @pause.on_click
        def _(_: Any) -> None:
            self.set_playing(False)

        @follow.on_update
        def _(event: Any) -> None:
            if event.client is not None:  # not our own assignment
                self.set_follow(bool(follow.value))

        @scrub.on_update
        def _(event: Any) -> None:
            if event.client is not None:
                self.scrub(int(scrub.value))

        @speed.on_update
        def _(event: Any) -> None:
            if event.client is not None:
                self.set_speed(float(speed.value))

    def _sync_gui(self) -> None:
        """The GUI's values from the state (our own assignments; callbacks ignore them)."""
        g = self._gui
        sh = self._show
        with contextlib.suppress(Exception):
            g["follow"].value = self._follow
            g["speed"].value = self._speed
            if sh is not None and sh.ks:
                g["scrub"].disabled = False
                g["scrub"].min = sh.ks[0]
                g["scrub"].max = max(sh.ks[-1], sh.ks[0] + 1)
                if sh.index >= 0:
                    g["scrub"].value = sh.ks[sh.index]
            else:
                g["scrub"].disabled = True
            if sh is None:
                g["info"].content = "No run shown: pick one in the studio."
            else:
                k = sh.ks[sh.index] if sh.index >= 0 else None
                t = sh.frames[sh.index].t if sh.index >= 0 else None
                state = "live" if not sh.ended else sh.status
                when = "" if t is None else f", t = {t:.3f} s"
                text = f"**Run** `{sh.run_id}` ({state})  \nk = {k}{when}, {len(sh.ks)} samples"
                g["info"].content = text

    # ------------------------------------------------------------------ controls
    def set_playing(self, playing: bool) -> None:
        with self._lock:
            sh = self._show
            if playing and sh is not None and sh.ended and sh.index >= len(sh.frames) - 1:
                sh.index, sh.cursor = -1, 0.0  # at the end: play from the start
                self._render(0)
            self._playing = playing
            if playing:
                self._follow = False
            self._sync_gui()

    def set_follow(self, follow: bool) -> None:
        with self._lock:
            self._follow = follow
            if follow:
                self._playing = False
            self._sync_gui()

    def set_speed(self, speed: float) -> None:
        with self._lock:
            self._speed = min(SPEED_MAX, max(SPEED_MIN, float(speed)))
            self._sync_gui()

    def scrub(self, k: int) -> None:
        """Show sample k (pausing playback and "follow live")."""
        with self._lock:
            sh = self._show
            if sh is None:
                raise ViewerError(409, "k", "no run is shown")
            i = bisect.bisect_left(sh.ks, k)
            if i >= len(sh.ks) or sh.ks[i] != k:
                span = f"{sh.ks[0]}..{sh.ks[-1]}" if sh.ks else "none yet"
                raise ViewerError(422, "k", f"sample {k} has not arrived (samples {span})")
            self._playing = self._follow = False
            sh.cursor = float(i)
            self._render(i)
            self._sync_gui()

    # ------------------------------------------------------------------ showing a run
    async def show(self, run_id: str) -> None:
        """Show a run: its scene, its stored samples, then live ones (API loop)."""
        if self.server is None:
            raise ViewerError(409, "", "viser is disabled (MPC_STUDIO_VISER=false)")
        store, hub = self.service.store, self.service.hub
        run = await run_in_threadpool(store.get_run, run_id, True)
        if run is None:
            raise ViewerError(404, "run", f"no run {run_id!r}")
        scene = (run.get("problem") or {}).get("scene")
        if not scene or not scene.get("bodies"):
            raise ViewerError(
                422,
                "run",
                f"the problem of run {run_id} ({run.get('problem_name')}) has no scene section, so there is nothing to show in 3-D",
            )
        with self._lock:
            self._gen += 1
            gen = self._gen
        sh = _Show(run_id=run_id, gen=gen, bodies=list(scene["bodies"]), status=run["status"])
        sh.set_names(run)
        if self._task is not None:
            self._task.cancel()
            self._task = None
        queue = hub.subscribe(run_id)  # before the backlog: nothing falls in between
        try:
            samples = await run_in_threadpool(store.read_samples, run_id, 0)
            frames = await run_in_threadpool(lambda: [sh.frame_of(s) for s in samples])
            if run["status"] in FINISHED and samples and not any(f.poses for f in frames):
                raise ViewerError(
                    422, "run", f"run {run_id} has no poses: its plant's states are not the names its scene uses"
                )
            with self._lock:
                self._clear_nodes()
                self._show = sh
                self._add_frames(sh, frames)
                self._build_nodes(sh)
                self._follow = run["status"] not in FINISHED
                self._playing = False
                sh.cursor = 0.0
                self._render(len(sh.frames) - 1 if self._follow else 0)
                self._update_paths(sh)
                self._set_camera(run["problem"]["scene"], sh)
                self._sync_gui()
        except BaseException:
            hub.unsubscribe(run_id, queue)
            raise
        if run["status"] in FINISHED:
            hub.unsubscribe(run_id, queue)
            with self._lock:
                sh.ended = True
                self._sync_gui()
            return
        self._task = asyncio.get_running_loop().create_task(self._follow_live(sh, queue))

    async def _follow_live(self, sh: _Show, queue: asyncio.Queue[dict[str, Any]]) -> None:
        store, hub = self.service.store, self.service.hub
        try:
            # the run may have ended between get_run and subscribe: check once
            run = await run_in_threadpool(store.get_run, sh.run_id, False)
            if run is not None and run["status"] in FINISHED:
                await self._finish(sh, run["status"])
                return
            while True:
                msg = await queue.get()
                if msg.get("type") == "samples":
                    if not sh.states:  # shown while queued: the names came with "started"
                        latest = await run_in_threadpool(store.get_run, sh.run_id, True)
                        if latest is not None:
                            sh.set_names(latest)
                    frames = [sh.frame_of(s) for s in msg.get("samples", [])]
                    with self._lock:
                        if self._show is not sh:
                            return
                        self._add_frames(sh, frames)
                elif msg.get("type") == "end":
                    await self._finish(sh, str(msg.get("status", "succeeded")))
                    return
        except asyncio.CancelledError:
            pass
        except Exception:  # never let the view take the API down
            log.exception("viewer: following run %s failed", sh.run_id)
        finally:
            hub.unsubscribe(sh.run_id, queue)

    async def _finish(self, sh: _Show, status: str) -> None:
        """The run ended: whatever was stored after the last live chunk, then mark it."""
        next_k = sh.ks[-1] + 1 if sh.ks else 0
        samples = await run_in_threadpool(self.service.store.read_samples, sh.run_id, next_k)
        frames = [sh.frame_of(s) for s in samples]
        with self._lock:
            if self._show is not sh:
                return
            self._add_frames(sh, frames)
            sh.ended, sh.status = True, status
            self._sync_gui()

    def _add_frames(self, sh: _Show, frames: list[_Frame]) -> None:
        """Append frames in order of k, dropping repeats (the backlog/live seam)."""
        for f in frames:
            if sh.ks and f.k <= sh.ks[-1]:
                continue
            sh.frames.append(f)
            sh.ks.append(f.k)
        if frames:
            sh.dirty_paths = True

    # ------------------------------------------------------------------ scene nodes
    def _clear_nodes(self) -> None:
        for h in self._nodes.values():
            with contextlib.suppress(Exception):
                h.remove()
        self._nodes.clear()

    def _build_nodes(self, sh: _Show) -> None:
        scene = self.server.scene
        first = sh.frames[0].poses if sh.frames else {}
        # a ground grid just below the bodies' lowest position at the first sample
        zs = [float(p["position"][2]) for p in first.values() if "position" in p]
        zs += [float(q[2]) for p in first.values() for q in p.get("points", [])]
        self._nodes["/grid"] = scene.add_grid(
            "/grid", width=10.0, height=10.0, position=(0.0, 0.0, min(zs, default=0.0) - 0.1)
        )
        for b in sh.bodies:
            name, shape, rgb = b["name"], b.get("shape", "box"), _rgb(b.get("color", "#4c78a8"))
            size = list(b.get("size") or [0.1, 0.1, 0.1])
            node = f"/bodies/{name}"
            if shape == "box":
                h = scene.add_box(node, color=rgb, dimensions=tuple(_size(size, 3, [0.1, 0.1, 0.1])))
            elif shape == "sphere":
                h = scene.add_icosphere(node, radius=_size(size, 1, [0.1])[0], color=rgb)
            elif shape == "cylinder":
                r, length = _size(size, 2, [0.1, 0.1])
                h = scene.add_cylinder(node, radius=r, height=length, color=rgb)
            elif shape == "arrow":
                length = _size(size, 1, [0.1])[0]
                width = float(size[1]) if len(size) > 1 else length / 10
                shaft = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, length]]], np.float32)
                h = scene.add_arrows(
                    node,
                    points=shaft,
                    colors=rgb,
                    shaft_radius=width / 2,
                    head_radius=width,
                    head_length=min(length / 3, 3 * width),
                )
            else:  # line
                width = _size(size, 1, [0.01])[0]
                pts = (first.get(name) or {}).get("points") or [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
                h = scene.add_line_segments(node, points=_segments(pts), colors=rgb, thickness=width)
            self._nodes[node] = h

    def _line(self, node: str, points: list[list[float]], rgb: tuple[int, int, int], thickness: float) -> None:
        h = self._nodes.get(node)
        seg = _segments(points)
        if h is None:
            self._nodes[node] = self.server.scene.add_line_segments(node, points=seg, colors=rgb, thickness=thickness)
        else:
            h.points = seg
            h.visible = True

    def _hide(self, prefix: str, keep: set[str]) -> None:
        for node, h in self._nodes.items():
            if node.startswith(prefix) and node not in keep and h.visible:
                h.visible = False

    def _colour(self, sh: _Show, name: str) -> tuple[int, int, int]:
        for b in sh.bodies:
            if b["name"] == name:
                return _rgb(b.get("color", "#4c78a8"))
        return (76, 120, 168)

    def _render(self, index: int) -> None:
        """Pose every node at frame ``index`` (under the lock)."""
        import viser.transforms as vtf

        sh = self._show
        if sh is None or not sh.frames or self.server is None:
            return
        index = min(max(index, 0), len(sh.frames) - 1)
        f = sh.frames[index]
        with self.server.atomic():
            for b in sh.bodies:
                pose = f.poses.get(b["name"])
                h = self._nodes.get(f"/bodies/{b['name']}")
                if pose is None or h is None:
                    continue
                if "points" in pose:
                    h.points = _segments(pose["points"])
                else:
                    h.position = tuple(float(v) for v in pose["position"])
                    roll, pitch, yaw = (float(v) for v in pose.get("rotation", (0.0, 0.0, 0.0)))
                    h.wxyz = vtf.SO3.from_rpy_radians(roll, pitch, yaw).wxyz
            keep: set[str] = set()
            for name, pts in f.predicted.items():
                if len(pts) < 2 or all(p == pts[0] for p in pts):  # a body that stays put
                    continue
                node = f"/predicted/{name}"
                self._line(node, pts, PREDICTED_RGB, 0.012)  # orange, as the studio's predictions
                keep.add(node)
            self._hide("/predicted/", keep)
            keep = set()
            for name, p in f.reference.items():
                node = f"/reference/{name}"
                h = self._nodes.get(node)
                if h is None:
                    h = self._nodes[node] = self.server.scene.add_icosphere(
                        node, radius=0.03, color=self._colour(sh, name), opacity=0.35
                    )
                h.position = tuple(p)
                h.visible = True
                keep.add(node)
            self._hide("/reference/", keep)
        sh.index = index  # only once every node shows it (a failed render is retried)

    def _update_paths(self, sh: _Show) -> None:
        """The bodies' paths and the reference paths over the samples received (under the lock)."""
        sh.dirty_paths, sh.last_paths = False, time.monotonic()
        if not sh.frames:
            return
        with self.server.atomic():
            for b in sh.bodies:
                name = b["name"]
                pts: list[list[float]] = []
                for f in sh.frames:
                    pose = f.poses.get(name)
                    if pose:
                        pts.append(pose["points"][-1] if "points" in pose else pose["position"])
                arr = np.asarray(pts, float)
                if len(pts) >= 2 and np.ptp(arr, axis=0).max() > 1e-9:
                    self._line(f"/path/{name}", _decimate(pts), _pale(self._colour(sh, name)), 0.005)
                refs = [f.reference[name] for f in sh.frames if name in f.reference]
                rarr = np.asarray(refs, float)
                if len(refs) >= 2 and np.ptp(rarr, axis=0).max() > 1e-9:
                    self._line(f"/reference_path/{name}", _decimate(refs), self._colour(sh, name), 0.004)

    def _set_camera(self, scene: dict[str, Any], sh: _Show) -> None:
        """The scene's camera (or a default) for browsers that connect later and for those
        already connected (an embedded view opened before the run was chosen)."""
        position = tuple(scene["camera"]) if scene.get("camera") else (0.0, -3.0, 1.2)
        look_at = tuple(scene["look_at"]) if scene.get("look_at") else (0.0, 0.0, 0.0)
        cams = [self.server.initial_camera]
        with contextlib.suppress(Exception):
            cams += [c.camera for c in self.server.get_clients().values()]
        for cam in cams:
            with contextlib.suppress(Exception):
                cam.position = position
                cam.look_at = look_at

    # ------------------------------------------------------------------ playback
    def _play_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(1.0 / FPS):
            now = time.monotonic()
            dt, last = now - last, now
            try:
                self._tick(dt, now)
            except Exception:  # the next tick retries; the traceback once
                if not self._tick_failed:
                    log.exception("viewer: playback tick failed")
                self._tick_failed = True

    def _tick(self, dt: float, now: float) -> None:
        with self._lock:
            sh = self._show
            if sh is None or not sh.frames:
                return
            target = sh.index
            if self._follow:
                target = len(sh.frames) - 1
                sh.cursor = float(target)
            elif self._playing:
                sh.cursor += dt * self._speed / max(sh.ts, 1e-6)
                target = int(sh.cursor)
                if target >= len(sh.frames) - 1:
                    target = len(sh.frames) - 1
                    sh.cursor = float(target)
                    if sh.ended:
                        self._playing = False
            changed = target != sh.index
            if changed:
                self._render(target)
            fresh = sh.dirty_paths and now - sh.last_paths > 0.25
            if fresh:  # new samples: the paths and the slider's range (at most 4 times a second)
                self._update_paths(sh)
            if changed or fresh:
                self._sync_gui()

    # ------------------------------------------------------------------ read-outs
    def state(self) -> dict[str, Any]:
        with self._lock:
            sh = self._show
            return {
                "enabled": self.enabled,
                "url": self.url,
                "run": sh.run_id if sh is not None else None,
                "clients": len(self.server.get_clients()) if self.server is not None else 0,
                "k": sh.ks[sh.index] if sh is not None and sh.index >= 0 else None,
                "t": sh.frames[sh.index].t if sh is not None and sh.index >= 0 else None,
                "samples": len(sh.ks) if sh is not None else 0,
                "live": bool(sh is not None and not sh.ended),
                "playing": self._playing,
                "follow": self._follow,
                "speed": self._speed,
            }

    def read_nodes(self) -> dict[str, Any]:
        """The shown k and every node of the run as viser holds it (handle properties)."""
        if self.server is None:
            raise ViewerError(409, "", "viser is disabled (MPC_STUDIO_VISER=false)")
        import viser

        with self._lock:
            sh = self._show
            nodes: dict[str, Any] = {}
            for name, h in self._nodes.items():
                item: dict[str, Any] = {"visible": bool(h.visible)}
                if isinstance(h, viser.LineSegmentsHandle):  # a polyline: its points, world frame
                    seg = np.asarray(h.points, float)
                    item["points"] = (
                        np.concatenate([seg[:, 0], seg[-1:, 1]]).tolist() if seg.ndim == 3 and len(seg) else []
                    )
                item["position"] = [float(v) for v in np.asarray(h.position).ravel()]
                item["wxyz"] = [float(v) for v in np.asarray(h.wxyz).ravel()]
                nodes[name] = item
            return {
                "run": sh.run_id if sh is not None else None,
                "k": sh.ks[sh.index] if sh is not None and sh.index >= 0 else None,
                "nodes": nodes,
            }
