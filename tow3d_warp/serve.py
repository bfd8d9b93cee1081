"""``tow3d serve``: the interactive editor in the browser, on viser (its web client ships inside its wheel, so the
page works offline and makes no request beyond the server it came from).

    tow3d serve --category chair --seed 3          # prints http://127.0.0.1:8080/

What the page does (everything runs in the server process; the browser only draws and sends clicks):

* the generated mesh with its vertex colours; **click on the surface** to add a handle (the click ray is
  intersected with the mesh on the server, :func:`ray_mesh_intersect`); every handle (red sphere) gets a target
  gizmo (blue) to drag in 3D; click a handle sphere to select it; remove one or all;
* **Run / Stop**: the edit engine (:class:`~tow3d_warp.edit.EditSession`) runs in a worker thread; the mesh, the
  tracked handles and the structure points update live, at most ``max_rate`` (12) times a second, always the
  newest state (stale ones are dropped, never queued); the panel shows iteration, handle distances, losses, it/s
  and a loss plot;
* the method (ToW3D, the Drag3D baseline, the two ablations), the main EditConfig settings, an optional keep region
  (sphere or box), **Undo** (back to before the last drag), **Reset** (back to the generated shape), a new seed or
  category;
* **Export**: the edited mesh (OBJ/GLB/PLY) and the USD timeline of the session as browser downloads, also written
  under ``usd_out/`` with a timestamped name. The server picks every file name; it never takes a path from the
  browser.

Robustness: binds 127.0.0.1 unless told otherwise; one job (run, undo, reset, new shape) at a time, a second Run
while one runs is ignored with a message; a client that disconnects mid-run does not disturb the run (the scene is
broadcast, per-client sends are guarded); a failed step (NaN, an error in the engine) shows its message in the page
and the session keeps the last good state.

:class:`EditorServer` is the whole editor as an object (``start()`` / ``stop()``); its public methods are the same
commands the page's buttons queue, and its properties expose the server-side state (handles, targets, mesh), so
tests can drive it with or without a browser.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import ipaddress
import math
import queue
import shutil
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["EditorServer", "RayHit", "Throttle", "ray_mesh_intersect", "ray_sphere_intersect", "serve_main",
           "MESH_FORMATS", "is_loopback"]

#: mesh formats of the Export button
MESH_FORMATS = ("obj", "glb", "ply")
#: methods of the method switch, with their labels in the page
METHOD_LABELS = {"tow3d": "ToW3D", "drag3d": "Drag3D baseline", "structure-only": "structure only (ablation)",
                 "semantic-only": "semantic only (ablation)"}
_CATEGORIES = ("chair", "table", "car")

HANDLE_RADIUS = 0.012
TARGET_OFFSET = 0.05  # a new handle's target starts this far off the surface, along the normal toward the viewer


# --------------------------------------------------------------------------------------------------------------
# geometry: click rays


@dataclass(frozen=True)
class RayHit:
    """The first hit of a ray: ``point`` (3,) float64, ``t`` (distance along the unit direction), ``face`` index,
    ``normal`` (3,) unit face normal turned toward the ray origin."""

    point: np.ndarray
    t: float
    face: int
    normal: np.ndarray


def _unit(direction) -> np.ndarray:
    d = np.asarray(direction, dtype=np.float64)
    n = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
    if d.shape != (3,) or not math.isfinite(n) or n == 0:
        raise ValueError(f"a ray direction must be a non-zero 3-vector, got {direction!r}")
    return d / n


def ray_mesh_intersect(origin, direction, verts, faces, *, eps: float = 1e-12) -> RayHit | None:
    """First intersection of one ray with a triangle mesh (both sides), or None.

    Moller-Trumbore over all faces at once, vectorised in float64 numpy (~50 ms for the default models' ~50k
    faces on a busy 2-core CPU; measured 15x faster there than the same in torch, whose thread pool costs more
    than the arithmetic). ``origin`` (3,), ``direction`` (3,) (need not be unit; ``t`` is measured along the unit
    direction), ``verts`` (V, 3), ``faces`` (F, 3), numpy or torch (any device).
    """
    o = np.asarray(origin, dtype=np.float64)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ValueError(f"a ray origin must be a finite 3-vector, got {origin!r}")
    d = _unit(direction)
    v = _np(verts, np.float64)
    f = _np(faces, np.int64).reshape(-1, 3)
    if len(f) == 0:
        return None
    v0 = v[f[:, 0]]
    e1 = v[f[:, 1]] - v0
    e2 = v[f[:, 2]] - v0
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > eps
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = o - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    w = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    tol = 1e-9
    hit = ok & (u >= -tol) & (w >= -tol) & (u + w <= 1 + tol) & (t > 1e-9)
    if not hit.any():
        return None
    t = np.where(hit, t, np.inf)
    k = int(np.argmin(t))
    n = np.cross(e1[k], e2[k])
    n = n / max(float(np.linalg.norm(n)), 1e-300)
    if float(n @ d) > 0:
        n = -n
    tk = float(t[k])
    return RayHit(point=o + tk * d, t=tk, face=k, normal=n)


def ray_sphere_intersect(origin, direction, centers, radius: float) -> tuple[int, float] | None:
    """(index, t) of the nearest sphere (``centers`` (n, 3), one ``radius``) that the ray enters, or None."""
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if len(c) == 0:
        return None
    o = np.asarray(origin, dtype=np.float64)
    d = _unit(direction)
    oc = o - c
    b = oc @ d
    disc = b * b - ((oc * oc).sum(1) - radius * radius)
    t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t = np.where(t > 0, t, np.where(disc >= 0, -b + np.sqrt(np.maximum(disc, 0)), np.inf))  # origin inside
    t = np.where(t > 0, t, np.inf)
    k = int(np.argmin(t))
    return None if not np.isfinite(t[k]) else (k, float(t[k]))


# --------------------------------------------------------------------------------------------------------------
# throttling


class Throttle:
    """At most ``rate_hz`` events a second: :meth:`wait_time` says how long to wait before the next one may go,
    :meth:`mark` records that one went. ``clock`` is injectable for tests."""

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic):
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
        self.interval = 1.0 / rate_hz
        self.clock = clock
        self._last = -math.inf

    def wait_time(self) -> float:
        return max(0.0, self._last + self.interval - self.clock())

    def ready(self) -> bool:
        return self.wait_time() <= 0.0

    def mark(self) -> None:
        self._last = self.clock()


# --------------------------------------------------------------------------------------------------------------
# the editor


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _np(x, dtype=np.float32) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(x, dtype=dtype))


@dataclass(frozen=True)
class _View:
    """An immutable snapshot of what the page shows (numpy, CPU)."""

    verts: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) int64
    colors: np.ndarray  # (V, 3) float32 in [0, 1]
    structure: np.ndarray | None = None  # (m, 3)
    tracked: np.ndarray | None = None  # (n, 3) handles as tracked by a run (None outside runs)


@dataclass
class _Handle:
    hid: int  # stable id (scene node names)
    point: np.ndarray  # (3,) on the surface (as clicked, snapped or tracked)
    target: np.ndarray  # (3,)


class EditorServer:
    """The browser editor of one model (see the module docstring).

    Args:
        model: a TrainedModel (``load_default("chair")``; anything ``session_factory`` accepts).
        seed: the shape's seed.
        name: shown in the page and used in exported file names (default: the model's category).
        host, port: where to serve (port 0: a free port; a busy port moves to the next free one).
        device: the torch device of the model (for loading another category).
        out_dir: where exports are written (created on first export).
        config: the EditConfig the page's settings start from (fields without a control keep this value).
        categories: the categories the page offers (None: the shipped defaults when ``name`` is one of them).
        model_loader: ``(category, device) -> model`` for a category switch (default ``models.load_default``).
        session_factory: ``(model, seed) -> EditSession``-like (default ``EditSession(model, seed=seed)``).
        max_rate: most scene updates a second during a run.
        timeline: record the session as a USD timeline (Export timeline needs it).

    Thread model: page callbacks (viser's thread pool) only change the handle list under ``_lock`` and queue jobs;
    one worker thread runs the jobs (run, undo, reset, new shape) and owns the EditSession; one pusher thread sends
    the newest snapshot to the browser at most ``max_rate`` times a second.
    """

    def __init__(self, model, seed: int = 0, *, name: str | None = None, host: str = "127.0.0.1", port: int = 8080,
                 device=None, out_dir="usd_out", config=None, categories=None, model_loader=None,
                 session_factory=None, max_rate: float = 12.0, timeline: bool = True):
        from .edit import EditConfig

        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.model = model
        self.seed = seed
        self.name = name or str(getattr(model, "category", None) or "model")
        self.host = host
        self.requested_port = int(port)
        self.device = torch.device(device) if device is not None else None
        self.out_dir = Path(out_dir)
        self.base_config = EditConfig() if config is None else config
        if categories is None:
            from .models import available

            categories = available() if self.name in _CATEGORIES else ()
        self.categories = tuple(categories)
        self._model_loader = model_loader
        self._session_factory = session_factory
        self.max_rate = float(max_rate)
        self.record_timeline = timeline

        self._scene_lock = threading.RLock()  # scene nodes (_sync_scene runs on several threads)
        self._lock = threading.RLock()  # handles, selection, busy flag, view, messages, history
        self._timeline_lock = threading.Lock()
        self._handles: list[_Handle] = []
        self._next_hid = 0
        self._selected: int | None = None
        self._drag_dirty = True  # handles/targets changed since the session's drag was set
        self._undo_handles: list[list[_Handle]] = []  # the handle list before each drag (parallel to the session)
        self._busy: str | None = None
        self._jobs: queue.Queue = queue.Queue()
        self._stopping = threading.Event()
        self.messages: collections.deque = collections.deque(maxlen=100)  # (level, text)
        self.history: list[dict] = []  # per iteration of the current drag (panel and plot)
        self.push_count = 0  # snapshots sent to the page (or that would have been, before start())
        self.last_pushed: _View | None = None
        self.last_click = None  # (origin, direction, RayHit | None) of the last click on the scene
        self.last_error: str | None = None
        self._run_index = 0
        self._stop_requested = False
        self._config_values: dict = {}
        self._keep = self.base_config.keep  # KeepRegion or None
        self._frame = 0
        self._writer = None
        self._timeline_path: Path | None = None

        self._viser = None
        self._gui: dict = {}
        self._scene_handles: dict = {}  # hid -> (handle sphere, target gizmo, target dot)
        self._pending: _View | None = None
        self._push_event = threading.Event()
        self._throttle = Throttle(self.max_rate)
        self._gizmo_active_until = 0.0
        self._gizmo_drag_start: dict = {}  # hid -> [first client position of the drag, server target at its start]

        self._session = self._new_session(model, seed)
        self._view = self._view_of(self._session.mesh)
        self.initial_vertices = self._view.verts.copy()
        self._workdir = Path(tempfile.mkdtemp(prefix="tow3d_serve_"))  # the session timeline's working file
        self._start_timeline()

        self._worker = threading.Thread(target=self._work, name="tow3d-serve-worker", daemon=True)
        self._worker.start()
        self._pusher = threading.Thread(target=self._push_loop, name="tow3d-serve-pusher", daemon=True)
        self._pusher.start()

    # ---------------------------------------------------------------------------------------------- lifecycle

    def start(self) -> str:
        """Start serving the page; returns its URL."""
        import viser

        if self._viser is not None:
            return self.url
        srv = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        self._viser = srv
        # viser's share button opens a public tunnel through an outside relay: never from this editor
        srv.gui.configure_theme(show_share_button=False)
        srv.request_share_url = self._refuse_share_url
        srv.scene.set_up_direction("+y")
        # no shadows and no environment map: shadows double the cost of every redraw, and the HDRI's
        # pre-filtering took ~20 s in a software-rendered (SwiftShader) browser before the first frame; the
        # default lights alone also show the vertex colours truer
        srv.scene.configure_default_lights(True, cast_shadow=False)
        srv.scene.configure_environment_map(None)
        self._set_initial_camera()
        self._build_gui()
        self._sync_scene(full=True)
        self._queue_push(self._view)
        # nothing is kept per client: the scene and the GUI are broadcast, so a client may leave at any time
        return self.url

    def _refuse_share_url(self, *args, **kwargs) -> None:
        self._message("share links are disabled: the editor is served only where --host binds it", "warning")
        return None

    @property
    def port(self) -> int:
        return self._viser.get_port() if self._viser is not None else self.requested_port

    @property
    def url(self) -> str:
        host = self.host
        if host in ("0.0.0.0", "", "::"):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    def stop(self, timeout: float = 30.0) -> None:
        """Stop a running edit, the worker, the pusher and the web server; close the timeline. Idempotent."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        try:
            self._session.stop()
        except Exception:
            pass
        self._jobs.put(None)
        self._push_event.set()
        self._worker.join(timeout)
        self._pusher.join(5.0)
        if self._viser is not None:
            try:
                self._viser.stop()
            except Exception:
                pass
        with self._timeline_lock:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
        shutil.rmtree(self._workdir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        return False

    # ---------------------------------------------------------------------------------------------- state (read)

    @property
    def handles(self) -> np.ndarray:
        """(n, 3) float64: the handles (surface points; the tracked positions after a run)."""
        with self._lock:
            return np.array([h.point for h in self._handles], dtype=np.float64).reshape(-1, 3)

    @property
    def targets(self) -> np.ndarray:
        with self._lock:
            return np.array([h.target for h in self._handles], dtype=np.float64).reshape(-1, 3)

    @property
    def selected(self) -> int | None:
        with self._lock:
            return self._selected

    @property
    def busy(self) -> str | None:
        """The job running now ('run', 'undo', ...) or None."""
        with self._lock:
            return self._busy

    @property
    def running(self) -> bool:
        return self.busy == "run"

    def mesh_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(verts (V, 3) float32, faces (F, 3) int64, colours (V, 3) in [0, 1]) as the page shows them."""
        v = self._view
        return v.verts.copy(), v.faces.copy(), v.colors.copy()

    def mesh_vertices(self) -> np.ndarray:
        return self._view.verts.copy()

    @property
    def last_message(self) -> str | None:
        with self._lock:
            return self.messages[-1][1] if self.messages else None

    @property
    def can_undo(self) -> bool:
        return bool(self._session.can_undo)

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Wait until no job is queued or running; False on timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if self._busy is None and self._jobs.empty():
                    return True
            time.sleep(0.02)
        return False

    # ---------------------------------------------------------------------------------------------- messages

    def _message(self, text: str, level: str = "info", client=None) -> None:
        with self._lock:
            self.messages.append((level, text))
            if level == "error":
                self.last_error = text
        stream = sys.stderr if level in ("error", "warning") else sys.stdout
        print(f"tow3d serve: {level}: {text}" if level != "info" else f"tow3d serve: {text}", file=stream,
              flush=True)
        g = self._gui.get("status")
        if g is not None:
            icon = {"error": "**Error:** ", "warning": "**Note:** "}.get(level, "")
            try:
                g.content = f"{icon}{text}"
            except Exception:
                pass
        if client is not None and level in ("error", "warning"):
            try:
                client.add_notification("Error" if level == "error" else "Note", text, auto_close_seconds=8.0,
                                        color="red" if level == "error" else "yellow")
            except Exception:
                pass  # the client went away

    # ---------------------------------------------------------------------------------------------- handles

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._session.bounds()
        return _np(lo, np.float64), _np(hi, np.float64)

    def _clamp_target(self, p) -> np.ndarray:
        lo, hi = self._bounds()
        pad = 1e-4 * (hi - lo)
        return np.clip(np.asarray(p, dtype=np.float64), lo + pad, hi - pad)

    def _refuse_while_busy(self, what: str, client=None) -> bool:
        busy = self.busy
        if busy is not None:
            self._message(f"{what} is not possible while the {busy} job runs" +
                          ("; press Stop first" if busy == "run" else ""), "warning", client)
            return True
        return False

    def click(self, origin, direction, client=None) -> str:
        """A click on the scene: select the handle sphere it hits first, else add a handle where it meets the mesh.
        Returns 'selected', 'added', 'missed' or 'refused'."""
        view = self._view
        hit = ray_mesh_intersect(origin, direction, view.verts, view.faces)
        self.last_click = (np.asarray(origin, dtype=np.float64), np.asarray(direction, dtype=np.float64), hit)
        with self._lock:
            centers = np.array([h.point for h in self._handles]).reshape(-1, 3)
        sphere = ray_sphere_intersect(origin, direction, centers, HANDLE_RADIUS * 1.5) if len(centers) else None
        if sphere is not None and (hit is None or sphere[1] <= hit.t + HANDLE_RADIUS):
            self.select(sphere[0])
            return "selected"
        if hit is None:
            self._message("no surface under the click (click on the mesh to add a handle)", "warning", client)
            return "missed"
        if self._refuse_while_busy("adding a handle", client):
            return "refused"
        target = self._clamp_target(hit.point + TARGET_OFFSET * hit.normal)
        try:
            self.add_handle(hit.point, target)
        except RuntimeError as exc:  # a run started meanwhile
            self._message(str(exc), "warning", client)
            return "refused"
        return "added"

    def add_handle(self, point, target=None) -> int:
        """Add a handle at ``point`` (3,) (meant to lie on the surface; the engine snaps it) with ``target``
        (default: 0.05 above the point); selects it; returns its index."""
        p = np.asarray(point, dtype=np.float64).reshape(3)
        t = self._clamp_target(p + np.array([0.0, TARGET_OFFSET, 0.0]) if target is None else target)
        if not (np.isfinite(p).all() and np.isfinite(t).all()):
            raise ValueError("handle and target must be finite")
        with self._lock:
            if self._busy == "run":
                raise RuntimeError("handles cannot be added while an edit runs")
            self._handles.append(_Handle(self._next_hid, p, t))
            self._next_hid += 1
            self._selected = len(self._handles) - 1
            self._drag_dirty = True
            i = self._selected
        self._message(f"handle {i + 1} added at ({', '.join(f'{x:.3f}' for x in p)}); drag its blue gizmo to "
                      f"place the target")
        self._sync_scene(full=True)
        return i

    def select(self, index: int | None) -> None:
        with self._lock:
            if index is not None and not (0 <= index < len(self._handles)):
                raise IndexError(f"no handle {index}")
            self._selected = index
        self._sync_scene(full=False)

    def set_target(self, index: int, target) -> None:
        """Move the target of handle ``index`` (clamped into the generator's volume)."""
        t = self._clamp_target(np.asarray(target, dtype=np.float64).reshape(3))
        if not np.isfinite(t).all():
            raise ValueError("a target must be finite")
        with self._lock:
            if not 0 <= index < len(self._handles):
                raise IndexError(f"no handle {index}")
            if self._busy == "run":
                raise RuntimeError("targets cannot move while an edit runs")
            self._handles[index].target = t
            self._selected = index
            self._drag_dirty = True
        self._sync_scene(full=False, gizmos=False)

    def remove_handle(self, index: int | None = None) -> bool:
        """Remove handle ``index`` (default: the selected one). False if there is none (or an edit runs)."""
        if self._refuse_while_busy("removing a handle"):
            return False
        with self._lock:
            index = self._selected if index is None else index
            if self._busy == "run" or index is None or not 0 <= index < len(self._handles):
                return False
            del self._handles[index]
            self._selected = (min(index, len(self._handles) - 1) if self._handles else None)
            self._drag_dirty = True
        self._sync_scene(full=True)
        return True

    def clear_handles(self) -> None:
        if self._refuse_while_busy("clearing the handles"):
            return
        with self._lock:
            if self._busy == "run":
                return
            self._handles = []
            self._selected = None
            self._drag_dirty = True
        self._sync_scene(full=True)

    # ---------------------------------------------------------------------------------------------- config

    def set_config(self, **values) -> None:
        """Set page settings (any EditConfig field, and ``method``); they apply to the next Run."""
        with self._lock:
            self._config_values.update(values)

    def set_keep_region(self, keep) -> None:
        """A KeepRegion (or None) for the next Run."""
        with self._lock:
            self._keep = keep

    def current_config(self):
        """The EditConfig the next Run uses: the base config with the page's settings (raises EditError)."""
        from .edit import config_for_method

        with self._lock:
            values = dict(self._config_values)
            keep = self._keep
        method = values.pop("method", self.base_config.method)
        kw = {f.name: getattr(self.base_config, f.name) for f in dataclasses.fields(self.base_config)}
        kw.pop("structure")
        kw.pop("semantic")
        kw.update(values)
        kw["keep"] = keep
        for k in ("max_iters", "n_views", "view_resolution", "n_structure"):
            if isinstance(kw.get(k), float) and float(kw[k]).is_integer():
                kw[k] = int(kw[k])
        return config_for_method(method, **kw)

    # ---------------------------------------------------------------------------------------------- jobs

    def _submit(self, name: str, fn, client=None) -> bool:
        with self._lock:
            if self._stopping.is_set():
                return False
            if self._busy is not None:
                if name == "run" and self._busy == "run":
                    msg = "an edit is already running: this Run was ignored (press Stop to end it)"
                else:
                    msg = f"the {self._busy} job is still running: {name} was ignored"
                busy_msg = msg
            else:
                busy_msg = None
                self._busy = name
                if name == "run":
                    self._stop_requested = False  # a Stop from now on, even before the run loop starts, counts
        if busy_msg is not None:
            self._message(busy_msg, "warning", client)
            return False
        self._update_buttons()
        self._jobs.put((name, fn, client))
        return True

    def _work(self) -> None:
        while True:
            item = self._jobs.get()
            if item is None:
                return
            name, fn, client = item
            try:
                fn(client)
            except Exception as exc:  # never let a job kill the worker: show it and go on
                traceback.print_exc()
                self._message(f"{name} failed: {type(exc).__name__}: {exc}", "error", client)
            finally:
                with self._lock:
                    self._busy = None
                self._update_buttons()
                self._sync_scene(full=True)

    def request_run(self, config=None, client=None) -> bool:
        """Queue a Run with ``config`` (default: :meth:`current_config`). False (and a message) when another job
        runs or the settings are invalid."""
        from .edit import EditError

        if config is None:
            try:
                config = self.current_config()
            except (EditError, TypeError, ValueError) as exc:
                self._message(f"invalid settings: {exc}", "error", client)
                return False
        return self._submit("run", lambda c: self._job_run(config, c), client)

    def request_stop(self) -> None:
        """Ask a running edit to stop after its current iteration (pressed while the drag is still being set
        up, it stops after the first iteration)."""
        if self.busy == "run":
            self._stop_requested = True
            self._session.stop()
            self._message("stopping after the current iteration ...")

    def request_undo(self, client=None) -> bool:
        return self._submit("undo", self._job_undo, client)

    def request_reset(self, client=None) -> bool:
        return self._submit("reset", self._job_reset, client)

    def request_new_shape(self, seed: int | None = None, category: str | None = None, client=None) -> bool:
        seed = self.seed if seed is None else seed
        if isinstance(seed, float) and seed.is_integer():
            seed = int(seed)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            self._message(f"the seed must be a non-negative integer, got {seed!r}", "error", client)
            return False
        if category is not None and category != self.name and category not in self.categories:
            self._message(f"unknown category {category!r}", "error", client)
            return False
        return self._submit("new shape", lambda c: self._job_new_shape(seed, category, c), client)

    # ---- run

    def _job_run(self, config, client) -> None:
        from .edit import EditError, continue_message, retry_message, retry_plan

        session = self._session
        with self._lock:
            handles = [dataclasses.replace(h, point=h.point.copy(), target=h.target.copy()) for h in self._handles]
            dirty = self._drag_dirty or session.handles is None
        if not handles:
            self._message("add a handle first: click on the mesh", "warning", client)
            return
        last = None
        try:
            if dirty:
                snap = session.set_drag(np.array([h.point for h in handles]), np.array([h.target for h in handles]),
                                        snap_tolerance=config.snap_tolerance)
                snapped = _np(snap.snapped, np.float64)
                with self._lock:
                    self._undo_handles.append(handles)
                    for h, p in zip(self._handles, snapped):
                        h.point = p.copy()
                    self._drag_dirty = False
                    self.history = []
            self._run_index += 1
            told = session.run_config(config)  # what the messages say of the retries: the ladder the run takes
            self._message(f"running {METHOD_LABELS[config.method]} (up to {config.max_iters} iterations"
                          + (f", and as many more {retry_plan(told)} if the {told.far_field_terms} keeps the "
                             "drag from its targets" if told.hold_retries else "") + ") ...")
            jacobian = session.metric_takes_jacobian(config)
            if jacobian:
                self._message("the far-field metric: this run takes its Jacobian after the first state (one "
                              "generator pass per optimised latent coordinate)")
            first_it = t_first = None
            n_retry = 0
            for state in session.run(config):
                # run() clears the session's stop flag when it starts: repeat a Stop that came before that
                if self._stopping.is_set() or self._stop_requested:
                    session.stop()
                # it/s counts from the state before the first step (set-up excluded), or, where the metric's
                # Jacobian comes between that state and the first step, from the state after it
                if first_it is None or jacobian:
                    jacobian = jacobian and first_it is None  # restart the count once, at the state after it
                    first_it, t_first = state.iteration, time.perf_counter()
                last = state
                if state.restarted:
                    n_retry += 1
                    self._message(retry_message(told, n_retry, where="where this run started"))
                if state.continued:
                    self._message(continue_message(told))
                self._record(state, first_it, time.perf_counter() - t_first)
        except EditError as exc:
            self._message(str(exc), "error", client)
            return
        except Exception as exc:  # NaN (FloatingPointError) or any error inside the engine
            traceback.print_exc()
            kept = f"iteration {last.iteration}" if last is not None else "the shape before this run"
            self._message(f"the edit step failed ({type(exc).__name__}: {exc}); kept the last good state ({kept})",
                          "error", client)
            self._after_failure(last)
            return
        if last is not None:
            reason = {"reached": "reached the targets", "max_iters": f"iteration limit ({config.max_iters}) hit",
                      "stopped": "stopped"}.get(last.stop_reason, str(last.stop_reason))
            d = ", ".join(f"{x:.4f}" for x in _np(last.distances).tolist())
            self._message(f"{reason} at iteration {last.iteration} (distances {d})")

    def _after_failure(self, last) -> None:
        """Show the session's shape (the last good latent) and the last good tracked handles."""
        mesh = self._session.mesh
        with self._lock:
            if last is not None:
                for h, p in zip(self._handles, _np(last.handles, np.float64)):
                    h.point = p.copy()
            self._view = self._view_of(mesh, structure=None if last is None else last.structure)
        self._queue_push(self._view)

    def _record(self, state, first_it: int, wall: float) -> None:
        m = state.mesh
        tracked = _np(state.handles, np.float64)
        view = self._view_of(m, structure=state.structure, tracked=tracked)
        n_done = state.iteration - first_it
        entry = {"iteration": int(state.iteration), "distances": _np(state.distances, np.float64).tolist(),
                 "losses": {k: float(v) for k, v in state.losses.items()},
                 "it_s": (n_done / wall) if n_done > 0 and wall > 0 else 0.0, "time_s": float(state.time_s)}
        with self._lock:
            for h, p in zip(self._handles, tracked):
                h.point = p.copy()
            self._view = view
            if not self.history or self.history[-1]["iteration"] != entry["iteration"]:
                self.history.append(entry)
            else:
                self.history[-1] = entry
        self._write_frame(view, state=state)
        self._queue_push(view)

    # ---- undo / reset / new shape

    def _job_undo(self, client) -> None:
        session = self._session
        if not session.can_undo:
            self._message("nothing to undo", "warning", client)
            return
        session.undo()
        with self._lock:
            if self._undo_handles:
                self._handles = self._undo_handles.pop()
                self._selected = (len(self._handles) - 1) if self._handles else None
            self._drag_dirty = True
            self.history = []
        self._show_session_mesh()
        self._message("undone: back to before the last drag")

    def _job_reset(self, client) -> None:
        session = self._session
        while session.can_undo:
            session.undo()
        with self._lock:
            self._handles = []
            self._undo_handles = []
            self._selected = None
            self._drag_dirty = True
            self.history = []
        self._show_session_mesh()
        self._message(f"reset to the generated shape ({self.name} seed {self.seed})")

    def _job_new_shape(self, seed: int, category: str | None, client) -> None:
        model, name = self.model, self.name
        if category is not None and category != self.name:
            self._message(f"loading the default {category} model ...")
            loader = self._model_loader
            if loader is None:
                from .models import load_default as loader
            model, name = loader(category, self.device), category
        self._message(f"generating {name} seed {seed} ...")
        session = self._new_session(model, seed)
        view = self._view_of(session.mesh)
        with self._lock:
            self.model, self.name, self.seed, self._session = model, name, seed, session
            self._handles = []
            self._undo_handles = []
            self._selected = None
            self._drag_dirty = True
            self.history = []
            self._view = view
            self.initial_vertices = view.verts.copy()
        self._start_timeline()
        self._set_initial_camera()
        self._queue_push(view)
        self._update_title()
        self._message(f"new shape: {name} seed {seed}")

    def _show_session_mesh(self) -> None:
        view = self._view_of(self._session.mesh)
        with self._lock:
            self._view = view
        self._write_frame(view)
        self._queue_push(view)

    def _new_session(self, model, seed: int):
        if self._session_factory is not None:
            return self._session_factory(model, seed)
        from .edit import EditSession

        return EditSession(model, seed=seed)

    @staticmethod
    def _view_of(mesh, structure=None, tracked=None) -> _View:
        v = _np(mesh.verts)
        f = _np(mesh.faces, np.int64)
        c = np.clip((_np(mesh.rgb) + 1.0) / 2.0, 0.0, 1.0).astype(np.float32)
        s = None if structure is None else _np(structure)
        return _View(v, f, c, s, tracked)

    # ---------------------------------------------------------------------------------------------- exports

    def _stamp_path(self, suffix: str) -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        stem = f"{self.name}{self.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
        path = self.out_dir / f"{stem}{suffix}"
        k = 2
        while path.exists():
            path = self.out_dir / f"{stem}-{k}{suffix}"
            k += 1
        return path

    def export_mesh(self, fmt: str = "obj") -> Path:
        """Write the mesh as the page shows it (the edited mesh) to ``out_dir/<name><seed>_<timestamp>.<fmt>``."""
        from .export import write_mesh

        fmt = str(fmt).lower()
        if fmt not in MESH_FORMATS:
            raise ValueError(f"unknown mesh format {fmt!r} (choose from {', '.join(MESH_FORMATS)})")
        view = self._view
        with self._timeline_lock:  # one export at a time: the timestamped names stay unique
            path = self._stamp_path(f".{fmt}")
            write_mesh(path, view.verts, view.faces, view.colors)
        return path

    def export_timeline(self) -> Path:
        """Copy the session's USD timeline (every frame so far) to ``out_dir/<name><seed>_<timestamp>.usdc``."""
        if self._timeline_path is None or not self._timeline_path.is_file():
            raise RuntimeError("this session records no timeline")
        with self._timeline_lock:
            path = self._stamp_path(".usdc")
            tmp = path.with_name(f".{path.name}.tmp")
            shutil.copyfile(self._timeline_path, tmp)
            tmp.replace(path)
        return path

    def _export_to_client(self, kind: str, client) -> None:
        try:
            path = self.export_mesh(self._gui_value("format", "obj")) if kind == "mesh" else self.export_timeline()
        except Exception as exc:
            self._message(f"export failed: {exc}", "error", client)
            return
        self._message(f"exported {path}")
        if client is not None:
            try:
                client.send_file_download(path.name, path.read_bytes(), save_immediately=True)
            except Exception as exc:  # the client went away
                self._message(f"download not sent ({exc}); the file is {path}", "warning")

    # ---- the session timeline (a working file; Export copies it)

    def _start_timeline(self) -> None:
        if not self.record_timeline:
            return
        from .timeline import TimelineWriter

        with self._timeline_lock:
            if self._writer is not None:
                self._writer.close()
            self._timeline_path = self._workdir / f"session_{int(time.time() * 1000)}.usdc"
            meta = {"model": self.name, "seed": self.seed, "command": "tow3d serve",
                    "device": str(self.device or "cpu")}
            self._writer = TimelineWriter(self._timeline_path, fps=24.0, config=self.base_config.to_dict(),
                                          metadata=meta)
            self._frame = 0
        self._write_frame(self._view)

    def _write_frame(self, view: _View, state=None) -> None:
        if self._writer is None:
            return
        scalars = {"run": float(self._run_index)}
        arrays = None
        handles = targets = None
        if state is not None:
            scalars.update(state.scalars())
            arrays = {"distances": _np(state.distances, np.float64)}
            handles, targets = state.handles, state.targets
        else:
            with self._lock:
                if self._handles:
                    handles = np.array([h.point for h in self._handles])
                    targets = np.array([h.target for h in self._handles])
        try:
            with self._timeline_lock:
                if self._writer is None:
                    return
                self._writer.write_frame(self._frame, view.verts, view.faces, view.colors, handles=handles,
                                         targets=targets, structure=view.structure, scalars=scalars, arrays=arrays)
                self._frame += 1
        except Exception as exc:
            self._message(f"the timeline could not record frame {self._frame}: {exc}", "warning")

    # ---------------------------------------------------------------------------------------------- the page

    def _queue_push(self, view: _View) -> None:
        with self._lock:
            self._pending = view
        self._push_event.set()

    def _push_loop(self) -> None:
        while not self._stopping.is_set():
            self._push_event.wait()
            self._push_event.clear()
            if self._stopping.is_set():
                return
            delay = self._throttle.wait_time()
            if delay > 0 and self._stopping.wait(delay):
                return
            with self._lock:
                view, self._pending = self._pending, None
            if view is None:
                continue
            self._throttle.mark()
            try:
                self._push(view)
            except Exception:
                traceback.print_exc()

    def _push(self, view: _View) -> None:
        """Send a snapshot to the browser: mesh, structure points, tracked handles, panel and plot."""
        self.push_count += 1
        self.last_pushed = view
        srv = self._viser
        if srv is None:
            return
        import trimesh

        rgba = np.concatenate([np.round(view.colors * 255), np.full((len(view.colors), 1), 255)], 1).astype(np.uint8)
        tm = trimesh.Trimesh(vertices=view.verts, faces=view.faces, vertex_colors=rgba, process=False)
        glb = tm.export(file_type="glb", include_normals=True)
        with srv.atomic():
            srv.scene.add_glb("/mesh", glb, cast_shadow=False, receive_shadow=False)
            if view.structure is not None and len(view.structure):
                srv.scene.add_point_cloud("/structure", view.structure.astype(np.float32), colors=(40, 190, 110),
                                          point_size=0.008, point_shape="circle")
            else:
                try:
                    srv.scene.remove_by_name("/structure")
                except Exception:
                    pass
        self._sync_scene(full=False, gizmos=False)
        self._update_panel()

    def _set_initial_camera(self) -> None:
        srv = self._viser
        if srv is None:
            return
        v = self._view.verts
        lo, hi = v.min(0), v.max(0)
        c = (lo + hi) / 2
        r = float(np.linalg.norm(hi - lo)) / 2
        direction = np.array([0.55, 0.45, 1.0])
        direction /= np.linalg.norm(direction)
        right = np.cross(-direction, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        c = c + right * 0.35 * r  # the panel covers the right of the page: show the mesh left of the centre
        srv.initial_camera.look_at = tuple(map(float, c))
        srv.initial_camera.position = tuple(map(float, c + direction * r * 2.4))
        srv.initial_camera.up = (0.0, 1.0, 0.0)
        srv.initial_camera.fov = math.radians(50.0)

    def _sync_scene(self, full: bool, gizmos: bool = True) -> None:
        """Handle spheres, target gizmos, handle-target lines and the handle panel. ``full``: rebuild the nodes
        (after handles were added or removed); otherwise move them."""
        if self._viser is None:
            return
        with self._scene_lock:
            self._sync_scene_locked(full, gizmos)

    def _sync_scene_locked(self, full: bool, gizmos: bool) -> None:
        srv = self._viser
        with self._lock:  # during a run the handle points are the tracked handles of the newest state
            handles = [(h.hid, h.point.copy(), h.target.copy()) for h in self._handles]
            selected = self._selected
        scene = srv.scene
        ids = {hid for hid, _, _ in handles}
        if full:
            for hid in list(self._scene_handles):
                if hid not in ids:
                    for node in self._scene_handles.pop(hid):
                        try:
                            node.remove()
                        except Exception:
                            pass
        for i, (hid, pos, t) in enumerate(handles):
            color = (250, 200, 30) if i == selected else (220, 40, 40)
            nodes = self._scene_handles.get(hid)
            if nodes is None:
                sphere = scene.add_icosphere(f"/handles/h{hid}", radius=HANDLE_RADIUS, color=color, subdivisions=2,
                                             position=tuple(map(float, pos)), cast_shadow=False,
                                             receive_shadow=False)
                gizmo = scene.add_transform_controls(f"/targets/t{hid}", scale=0.12, disable_rotations=True,
                                                     depth_test=False, position=tuple(map(float, t)))
                tsphere = scene.add_icosphere(f"/targets/t{hid}/dot", radius=HANDLE_RADIUS * 0.8,
                                              color=(40, 90, 230), subdivisions=2,
                                              cast_shadow=False, receive_shadow=False)
                gizmo.on_update(self._gizmo_callback(hid))
                self._scene_handles[hid] = (sphere, gizmo, tsphere)
            else:
                sphere, gizmo, _ = nodes
                sphere.position = tuple(map(float, pos))
                sphere.color = color
                if gizmos:
                    gizmo.position = tuple(map(float, t))
        if handles:
            seg = np.array([[p, t] for _, p, t in handles], dtype=np.float32)
            scene.add_line_segments("/links", seg, colors=(80, 80, 200), thickness=2.0,
                                    thickness_units="screen")
        else:
            try:
                scene.remove_by_name("/links")
            except Exception:
                pass
        self._update_handle_panel(handles, selected)
        self._update_keep_visual()

    def _gizmo_callback(self, hid: int):
        def on_update(ev) -> None:
            if ev.client is None:  # moved by the server
                return
            self._gizmo_active_until = time.monotonic() + 0.5
            with self._lock:
                idx = next((i for i, h in enumerate(self._handles) if h.hid == hid), None)
            if idx is None:
                return
            # Apply the gizmo's motion since the drag began to the server's target. Only client-reported positions
            # are subtracted from each other: the "start" event carries the server's copy of the gizmo position,
            # and a client whose copy differs from it (seen in headless Chromium under load: x = z = 0) would
            # otherwise teleport the target by the difference.
            pos = np.asarray(ev.target.position, dtype=np.float64)
            phase = getattr(ev, "phase", None)
            start = self._gizmo_drag_start.get(hid)
            if phase == "start" or start is None:
                with self._lock:
                    server_t = np.asarray(self._handles[idx].target, dtype=np.float64).copy()
                start = [None, server_t]
                self._gizmo_drag_start[hid] = start
                if phase == "start":
                    return  # no client position yet: the first update's is the reference
            if start[0] is None:
                start[0] = pos.copy()
            if phase == "end":
                self._gizmo_drag_start.pop(hid, None)
            new_target = start[1] + (pos - start[0])
            try:
                self.set_target(idx, new_target)
            except RuntimeError as exc:
                self._message(str(exc), "warning", ev.client)
                self._sync_scene(full=False)  # put the gizmo back
                return
            if getattr(ev, "phase", "end") == "end":
                self._sync_scene(full=False)  # show the target as clamped into the generator's volume
        return on_update

    # ---- GUI

    def _gui_value(self, key: str, default=None):
        g = self._gui.get(key)
        return default if g is None else g.value

    def _build_gui(self) -> None:
        from .edit import METHODS

        srv = self._viser
        gui = srv.gui
        base = self.base_config
        g = self._gui
        g["title"] = gui.add_markdown(self._title())
        g["run"] = gui.add_button("Run", color="green")
        g["stop"] = gui.add_button("Stop", color="red")
        g["undo"] = gui.add_button("Undo")
        g["reset"] = gui.add_button("Reset")
        g["status"] = gui.add_markdown("Click on the mesh to add a handle.")  # below the buttons: they stay put

        with gui.add_folder("Progress"):
            g["progress"] = gui.add_markdown("No run yet.")
            x = np.zeros(1)
            g["plot"] = gui.add_uplot(
                data=(x, x.copy(), x.copy()),
                series=({"label": "iteration"}, {"label": "total loss", "stroke": "#d33", "scale": "loss"},
                        {"label": "max distance", "stroke": "#33d", "scale": "d"}),
                scales={"x": {"time": False}, "loss": {"auto": True}, "d": {"auto": True}},
                axes=({}, {"scale": "loss"}, {"scale": "d", "side": 1}),
                title="loss (red) and handle distance (blue)", aspect=1.5)


        with gui.add_folder("Handles"):
            g["handles_md"] = gui.add_markdown("No handles yet: click on the mesh.")
            g["handle_sel"] = gui.add_dropdown("Selected", options=("none",), initial_value="none")
            g["target"] = gui.add_vector3("Target", initial_value=(0.0, 0.0, 0.0), step=0.005)
            g["remove"] = gui.add_button("Remove handle")
            g["clear"] = gui.add_button("Clear handles")

        with gui.add_folder("Edit"):
            labels = [METHOD_LABELS[m] for m in METHODS]
            g["method"] = gui.add_dropdown("Method", options=labels, initial_value=METHOD_LABELS[base.method])
            g["max_iters"] = gui.add_number("Max iterations", initial_value=int(base.max_iters), min=1, max=5000,
                                            step=1)
            g["lr"] = gui.add_number("Learning rate", initial_value=float(base.lr), min=1e-5, max=0.1, step=1e-4)
            g["step_size"] = gui.add_number("Step size", initial_value=float(base.step_size), min=1e-4, max=0.1,
                                            step=1e-4)
            g["stop_distance"] = gui.add_number("Stop distance", initial_value=float(base.stop_distance), min=0.0,
                                                max=0.1, step=1e-4)
            g["w_geo"] = gui.add_number("Structure weight", initial_value=float(base.w_geo), min=0.0, max=100.0,
                                        step=0.1)
            g["w_sem"] = gui.add_number("Semantic weight", initial_value=float(base.w_sem), min=0.0, max=100.0,
                                        step=0.1)
            # 0: off (ToW3D as the paper has it); held edits that do not reach their targets start again without it
            g["hold_weight"] = gui.add_number("Far-field hold", initial_value=float(base.hold_weight), min=0.0,
                                              max=1000.0, step=1.0)
            # 0.3 by default, 0: off (the hold alone); on, the first run of a drag with it first takes the far
            # field's Jacobian (about 10 s on a 2-core CPU, 0.5 s on an H200)
            g["far_metric"] = gui.add_number("Far-field metric", initial_value=float(base.far_metric), min=0.0,
                                             max=100.0, step=0.01)
            # 0.1 by default, 0: off; with the metric, its Jacobian also in the empty space just outside the surface
            # level (the SDF band's width)
            g["far_metric_empty"] = gui.add_number("Metric: empty space", initial_value=float(base.far_metric_empty),
                                                   min=0.0, max=1.0, step=0.01)
            g["n_views"] = gui.add_number("Semantic views", initial_value=int(base.n_views), min=1, max=24, step=1)
            g["n_structure"] = gui.add_number("Structure points", initial_value=int(base.n_structure), min=8,
                                              max=4096, step=1)
            with gui.add_folder("Keep region", expand_by_default=False):
                keep = base.keep
                g["keep_on"] = gui.add_checkbox("Hold a region fixed", initial_value=keep is not None)
                g["keep_kind"] = gui.add_dropdown("Shape", options=("sphere", "box"),
                                                  initial_value=keep.kind if keep is not None else "sphere")
                c = keep.center if keep is not None else (0.0, float(self._view.verts[:, 1].min()) + 0.1, 0.0)
                g["keep_center"] = gui.add_vector3("Centre", initial_value=tuple(map(float, c)), step=0.01)
                g["keep_size"] = gui.add_number("Radius / half size",
                                                initial_value=float(keep.size[0]) if keep is not None else 0.1,
                                                min=0.005, max=1.0, step=0.005)

        with gui.add_folder("Shape"):
            opts = self.categories if self.categories else (self.name,)
            g["category"] = gui.add_dropdown("Category", options=tuple(opts),
                                             initial_value=self.name if self.name in opts else opts[0])
            g["category"].disabled = not self.categories
            g["seed"] = gui.add_number("Seed", initial_value=int(self.seed), min=0, max=2 ** 31 - 1, step=1)
            g["new_shape"] = gui.add_button("New shape")

        with gui.add_folder("Export"):
            g["format"] = gui.add_dropdown("Mesh format", options=MESH_FORMATS, initial_value="obj")
            g["export_mesh"] = gui.add_button("Export mesh")
            g["export_timeline"] = gui.add_button("Export timeline")
            gui.add_markdown(f"Files are also written to `{self.out_dir}/`.")

        # ---- callbacks: cheap, they only change state or queue a job
        label_to_method = {v: k for k, v in METHOD_LABELS.items()}

        def sync_config(_=None):
            vals = {"method": label_to_method.get(g["method"].value, "tow3d")}
            for k in ("max_iters", "n_views", "n_structure"):
                vals[k] = int(round(g[k].value))
            for k in ("lr", "step_size", "stop_distance", "w_geo", "w_sem", "hold_weight", "far_metric",
                      "far_metric_empty"):
                vals[k] = float(g[k].value)
            self.set_config(**vals)

        for k in ("method", "max_iters", "lr", "step_size", "stop_distance", "w_geo", "w_sem", "hold_weight",
                  "far_metric", "far_metric_empty", "n_views", "n_structure"):
            g[k].on_update(sync_config)
        sync_config()

        def sync_keep(_=None):
            from .edit import EditError, KeepRegion

            if not g["keep_on"].value:
                self.set_keep_region(None)
            else:
                try:
                    c, s = g["keep_center"].value, float(g["keep_size"].value)
                    self.set_keep_region(KeepRegion.sphere(c, s) if g["keep_kind"].value == "sphere"
                                         else KeepRegion.box(c, s))
                except EditError as exc:
                    self._message(f"keep region: {exc}", "error")
                    self.set_keep_region(None)
            self._update_keep_visual()

        for k in ("keep_on", "keep_kind", "keep_center", "keep_size"):
            g[k].on_update(sync_keep)
        sync_keep()

        @srv.scene.on_click()
        def _(ev) -> None:
            if time.monotonic() < self._gizmo_active_until:
                return  # the end of a gizmo drag, not a click on the mesh
            self.click(ev.ray_origin, ev.ray_direction, ev.client)

        @g["handle_sel"].on_update
        def _(ev) -> None:
            if ev.client is None:
                return
            v = g["handle_sel"].value
            self.select(None if v == "none" else int(v) - 1)

        @g["target"].on_update
        def _(ev) -> None:
            if ev.client is None:
                return
            i = self.selected
            if i is None:
                self._message("select a handle first", "warning", ev.client)
                return
            try:
                self.set_target(i, g["target"].value)
            except RuntimeError as exc:
                self._message(str(exc), "warning", ev.client)
            self._sync_scene(full=False)

        g["remove"].on_click(lambda ev: self.remove_handle())
        g["clear"].on_click(lambda ev: self.clear_handles())
        g["run"].on_click(lambda ev: self.request_run(client=ev.client))
        g["stop"].on_click(lambda ev: self.request_stop())
        g["undo"].on_click(lambda ev: self.request_undo(ev.client))
        g["reset"].on_click(lambda ev: self.request_reset(ev.client))
        g["new_shape"].on_click(lambda ev: self.request_new_shape(int(round(g["seed"].value)),
                                                                  g["category"].value if self.categories else None,
                                                                  ev.client))
        g["export_mesh"].on_click(lambda ev: self._export_to_client("mesh", ev.client))
        g["export_timeline"].on_click(lambda ev: self._export_to_client("timeline", ev.client))
        self._update_buttons()
        self._update_panel()

    def _title(self) -> str:
        return f"**ToW3D editor**: {self.name}, seed {self.seed}"

    def _update_title(self) -> None:
        g = self._gui
        if "title" in g:
            g["title"].content = self._title()
            g["seed"].value = int(self.seed)

    def _update_buttons(self) -> None:
        g = self._gui
        if "run" not in g:
            return
        busy = self.busy
        try:
            g["stop"].disabled = busy != "run"
            for k in ("undo", "reset", "new_shape", "remove", "clear"):
                g[k].disabled = busy is not None
        except Exception:
            pass

    def _update_handle_panel(self, handles, selected) -> None:
        g = self._gui
        if "handles_md" not in g:
            return
        with self._lock:
            dist = self.history[-1]["distances"] if self.history else None
        if not handles:
            g["handles_md"].content = "No handles yet: click on the mesh."
        else:
            rows = ["| # | handle | target | distance |", "|---|---|---|---|"]
            for i, (_, p, t) in enumerate(handles):
                d = dist[i] if dist is not None and i < len(dist) else float(np.linalg.norm(t - p))
                mark = "**" if i == selected else ""
                rows.append(f"| {mark}{i + 1}{mark} | {_fmt3(p)} | {_fmt3(t)} | {d:.4f} |")
            g["handles_md"].content = "\n".join(rows)
        opts = ("none",) + tuple(str(i + 1) for i in range(len(handles)))
        if tuple(g["handle_sel"].options) != opts:
            g["handle_sel"].options = opts
        g["handle_sel"].value = "none" if selected is None else str(selected + 1)
        if selected is not None and selected < len(handles):
            g["target"].value = tuple(round(float(x), 4) for x in handles[selected][2])

    def _update_panel(self) -> None:
        g = self._gui
        if "progress" not in g:
            return
        with self._lock:
            hist = list(self.history)
        if not hist:
            g["progress"].content = "No run yet." if not self._run_index else "Drag changed: press Run."
            x = np.zeros(1)
            g["plot"].data = (x, x.copy(), x.copy())
            return
        last = hist[-1]
        losses = last["losses"]
        lines = [f"**iteration {last['iteration']}**, {last['it_s']:.2f} it/s",
                 "distances: " + ", ".join(f"{d:.4f}" for d in last["distances"]),
                 "losses: " + ", ".join(f"{k} {v:.4g}" for k, v in losses.items())]
        g["progress"].content = "\n\n".join(lines)
        its = np.array([h["iteration"] for h in hist], dtype=np.float64)
        tot = np.array([h["losses"].get("total", 0.0) for h in hist], dtype=np.float64)
        dmax = np.array([max(h["distances"]) if h["distances"] else 0.0 for h in hist], dtype=np.float64)
        g["plot"].data = (its, tot, dmax)

    def _update_keep_visual(self) -> None:
        srv = self._viser
        if srv is None:
            return
        with self._lock:
            keep = self._keep
        try:
            srv.scene.remove_by_name("/keep")
        except Exception:
            pass
        if keep is None:
            return
        if keep.kind == "sphere":
            srv.scene.add_icosphere("/keep", radius=float(keep.size[0]), color=(120, 200, 120), wireframe=True,
                                    subdivisions=2, position=tuple(map(float, keep.center)))
        else:
            srv.scene.add_box("/keep", color=(120, 200, 120), dimensions=tuple(2 * float(s) for s in keep.size),
                              wireframe=True, position=tuple(map(float, keep.center)))


def _fmt3(p) -> str:
    return "(" + ", ".join(f"{float(x):.3f}" for x in p) + ")"


# --------------------------------------------------------------------------------------------------------------
# tow3d serve


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tow3d serve",
        description="A browser editor over the edit engine: click on the mesh to add handles, drag their target "
                    "gizmos, Run / Stop / Undo, export the mesh and the USD timeline. Serves a local web page "
                    "(viser; works offline).",
        epilog="Exit status: 0 after Ctrl-C, 2 for bad input (nothing is served).")
    p.add_argument("--category", default=None, help="chair (default), table or car: a shipped default model")
    p.add_argument("--checkpoint", default=None, help="a model file of your own (tow3d train's model.pt)")
    p.add_argument("--seed", default="0", help="non-negative integer seed of the shape (default 0)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only). Anything else lets everyone who "
                        "can reach the port use the editor.")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; a busy port moves to the next free one)")
    p.add_argument("--device", default=None, help="cpu (default) or cuda:N")
    p.add_argument("--method", default=None, choices=tuple(METHOD_LABELS), help="the method the page starts with")
    p.add_argument("--max-iters", type=int, default=None, help="iteration limit of a Run the page starts with")
    p.add_argument("--out-dir", default="usd_out", help="where exports are written (default usd_out/)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    return p


def serve_main(argv) -> int:
    p = _parser()
    args = p.parse_args(argv)
    prog = "tow3d serve"
    if args.category is not None and args.checkpoint is not None:
        p.error("give --category or --checkpoint, not both")
    category = args.category or (None if args.checkpoint else "chair")
    if category is not None and category not in _CATEGORIES:
        p.error(f"unknown category {category!r} (choose from {', '.join(_CATEGORIES)})")
    if not str(args.seed).strip().isdigit():
        p.error(f"--seed must be a non-negative integer, got {args.seed!r}")
    seed = int(args.seed)
    if not 0 <= args.port <= 65535:
        p.error(f"--port must be 0..65535, got {args.port}")
    if args.threads is not None and args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")
    if args.max_iters is not None and args.max_iters < 1:
        p.error(f"--max-iters must be >= 1, got {args.max_iters}")
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        p.error(f"--out-dir {out_dir}: is not a folder")
    try:
        import viser  # noqa: F401
    except ImportError:
        print(f"{prog}: error: the viser package is missing: pip install viser", file=sys.stderr)
        return 2

    from .cli import _device
    from .edit import EditError, config_for_method

    device = _device(p, args.device)
    kw = {}
    if args.max_iters is not None:
        kw["max_iters"] = args.max_iters
    try:
        config = config_for_method(args.method or "tow3d", **kw)
    except EditError as exc:
        p.error(str(exc))
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    from . import _warp
    from .models import ModelFileError, load_default, load_model

    _warp.init()
    try:
        model = load_model(args.checkpoint, device) if args.checkpoint else load_default(category, device)
    except ModelFileError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    name = category or Path(args.checkpoint).stem
    print(f"{prog}: generating {name} seed {seed} on {device} ...", flush=True)
    try:
        server = EditorServer(model, seed, name=name, host=args.host, port=args.port, device=device,
                              out_dir=out_dir, config=config, categories=None if category else ())
    except (EditError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    try:
        url = server.start()
    except OSError as exc:
        server.stop()
        print(f"{prog}: error: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    if server.port != args.port and args.port != 0:
        print(f"{prog}: port {args.port} is busy; using {server.port}")
    if not is_loopback(args.host):
        print(f"{prog}: warning: serving on {args.host}:{server.port}: anyone who can reach this port can use the "
              f"editor (run edits, write exports under {out_dir}/); there is no login. Use --host 127.0.0.1 to "
              f"keep it on this machine.", file=sys.stderr)
    print(f"{prog}: open {url}  (Ctrl-C to quit)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print(f"\n{prog}: stopping ...", flush=True)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(serve_main(sys.argv[1:]))
