"""The USD timeline of an edit: one USD time sample per optimisation iteration, in a single ``.usdc`` file.

Stage layout (defaultPrim ``/World``, an Xform)::

    /World                 tow3d:<scalar> (double, time-sampled), tow3d:<array> (double[], time-sampled)
    /World/Mesh            UsdGeom.Mesh: points, faceVertexCounts, faceVertexIndices, extent and
                           primvars:displayColor (vertex) -- all time-sampled, the topology may change every frame
    /World/Handles         UsdGeom.Points, blue displayColor (constant), widths (constant), time-sampled points
    /World/Targets         the same, red
    /World/Structure       the same, grey-green

Stage metadata: startTimeCode 0, endTimeCode = the last frame, timeCodesPerSecond = framesPerSecond = fps, upAxis,
metersPerUnit, and ``customLayerData`` = {"tow3d:version": 1, "tow3d:frames": count, "tow3d:config": config,
"tow3d:metadata": metadata, "tow3d:scalars": {name: attribute}, "tow3d:arrays": {name: attribute}}. Config and
metadata values USD cannot hold natively (None, empty or mixed lists, lists of lists or dicts) are stored as
``{"tow3d:json": "<json text>"}`` and decoded by :func:`read_timeline`.

Crash safety. After every :meth:`TimelineWriter.write_frame` returns, ``path`` is a valid stage holding every
finished frame, also after a SIGKILL. Frame 0 is written to a temporary file and renamed over ``path``. Later frames
use USD's incremental crate save (``SdfLayer::Save`` on a .usdc reopens the file in place, appends the new values and
rewrites only the small structural sections, the table of contents and the 88-byte header: a constant cost per
frame, not a rewrite of the whole file). That in-place save overwrites the previous table of contents before it
rewrites the header, so a process killed inside ``Save`` would leave an unreadable file. Before each save the writer
therefore copies the bytes the save may overwrite (the header and everything from the first structural section to
the end of the file, a few kB) into a rollback journal, ``.<name>.journal`` next to the stage, and marks it idle
again after the save. The journal is locked (``flock``) while a save is in progress; :func:`read_timeline` (and so
``tow3d usd-info``) finds a complete, unlocked journal only after a writer died inside a save, restores the previous
bytes (the file is then exactly the last finished frame's file) and removes the journal. The journal is deleted by
:meth:`TimelineWriter.close`; while an edit runs, and after a crash between frames, it is a small idle file that can
be ignored (or deleted). Only a stage left by a writer killed inside a save needs that repair before usdview opens
it. This protects against a killed or crashed process, not against power loss (nothing is fsync'ed).

A ``.usda`` path is accepted for small, human-readable timelines: USD writes text layers to a temporary file and
renames it, so they are crash-safe too, but every frame rewrites the whole text (cost grows with the frame count).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import operator
import os
import struct
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["TIMELINE_EXTENSIONS", "TimelineError", "TimelineWriter", "FrameData", "Timeline", "read_timeline",
           "timeline_info", "render_filmstrip", "usd_info_main", "journal_path"]

#: stage formats :class:`TimelineWriter` writes, by extension (.usd is written as binary crate)
TIMELINE_EXTENSIONS = (".usdc", ".usd", ".usda")

FORMAT_VERSION = 1
_JSON_KEY = "tow3d:json"
_PREFIX = "tow3d:"
_POINT_PRIMS = {  # name -> displayColor
    "handles": ("Handles", (0.10, 0.35, 1.00)),
    "targets": ("Targets", (1.00, 0.15, 0.10)),
    "structure": ("Structure", (0.55, 0.68, 0.52)),
}


class TimelineError(ValueError):
    """A file is missing, unreadable as a USD stage, or not a tow3d timeline; or a frame is not in the timeline."""


# --------------------------------------------------------------------------------------------------------------
# value conversion


def _numpy(x, name: str, dtype=None) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor, without importing torch
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    return a.astype(dtype, copy=False) if dtype is not None else a


def _points(x, name: str) -> np.ndarray:
    a = _numpy(x, name)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {tuple(a.shape)}")
    if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
        raise ValueError(f"{name} must be real numbers, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains non-finite values")
    return a


def _json_default(o):
    if hasattr(o, "detach"):
        o = o.detach().cpu().numpy()
    if hasattr(o, "tolist"):  # numpy arrays and scalars
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _jsonable(value, name: str) -> dict:
    """A JSON-normalised copy of a config/metadata dict: tuples become lists, keys strings."""
    if value is None:
        return {}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if not isinstance(value, dict):
        raise TypeError(f"{name} must be a dict, got {type(value).__name__}")
    try:
        return json.loads(json.dumps(value, default=_json_default))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} is not JSON-serialisable: {exc}") from None


def _to_usd(value):
    """A JSON value as a VtDictionary-storable value (see the module docstring)."""
    from pxr import Vt

    if isinstance(value, dict):
        return {str(k): _to_usd(v) for k, v in value.items()}
    if isinstance(value, (bool, str, float)):
        return value
    if isinstance(value, int):
        if -2 ** 63 <= value < 2 ** 63:
            return value
    elif isinstance(value, list) and value:
        if all(isinstance(x, str) for x in value):
            return Vt.StringArray(value)
        if all(isinstance(x, bool) for x in value):
            return Vt.BoolArray(value)
        if all(isinstance(x, int) and not isinstance(x, bool) and -2 ** 63 <= x < 2 ** 63 for x in value):
            return Vt.Int64Array(value)
        if all(isinstance(x, float) for x in value):
            return Vt.DoubleArray(value)
    return {_JSON_KEY: json.dumps(value)}


def _from_usd(value):
    if isinstance(value, dict):
        if set(value) == {_JSON_KEY}:
            return json.loads(value[_JSON_KEY])
        return {k: _from_usd(v) for k, v in value.items()}
    if isinstance(value, (str, bytes, bool, int, float)) or value is None:
        return value
    if hasattr(value, "__len__"):  # Vt arrays
        return [_from_usd(x) for x in value]
    return value


# --------------------------------------------------------------------------------------------------------------
# rollback journal (see the module docstring)

_MAGIC = b"T3DJRNL1"
_IDLE = b"\0" * 8
_HEAD = struct.Struct("<8sqqqqI4x")  # magic, pid, old size, tail start, tail length, crc32
_BOOT = 88  # crate bootstrap: ident[8], version[8], tocOffset int64, reserved int64[8]


def journal_path(path) -> Path:
    """The rollback journal of the timeline at ``path``: ``.<name>.journal`` in the same folder."""
    path = Path(os.fspath(path))
    return path.with_name(f".{path.name}.journal")


def _lock(fd: int, timeout: float | None = None) -> bool:
    """An exclusive flock on ``fd`` (blocking, or polling up to ``timeout`` seconds); False on timeout."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no locking
        return True
    if timeout is None:
        fcntl.flock(fd, fcntl.LOCK_EX)
        return True
    deadline = time.monotonic() + timeout
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.005)


def _unlock(fd: int) -> None:
    try:
        import fcntl
    except ImportError:
        return
    fcntl.flock(fd, fcntl.LOCK_UN)


def _crate_tail_start(fh) -> tuple[bytes, int, int] | None:
    """(bootstrap bytes, first structural section offset, file size) of an open crate file, None if not crate."""
    fh.seek(0)
    boot = fh.read(_BOOT)
    size = fh.seek(0, os.SEEK_END)
    if len(boot) < _BOOT or boot[:8] != b"PXR-USDC":
        return None
    (toc,) = struct.unpack_from("<q", boot, 16)
    fh.seek(toc)
    raw = fh.read(8)
    if len(raw) < 8 or not 0 < toc < size:
        return None
    (n,) = struct.unpack("<Q", raw)
    sections = fh.read(32 * n)
    starts = [struct.unpack_from("<16sqq", sections, 32 * i)[1] for i in range(len(sections) // 32)]
    start = min([toc] + [s for s in starts if _BOOT <= s <= size])
    return boot, start, size


class _Journal:
    """The writer's side of the rollback journal: one small file, rewritten before and marked idle after each
    in-place save, exclusively locked in between."""

    def __init__(self, target: Path):
        self.target = target
        self.path = journal_path(target)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        _lock(self.fd)
        os.pwrite(self.fd, _HEAD.pack(_IDLE, os.getpid(), 0, 0, 0, 0), 0)
        os.ftruncate(self.fd, _HEAD.size)
        _unlock(self.fd)

    def begin(self) -> bool:
        """Lock, and record what the next save may overwrite; False (unlocked, nothing recorded) when the file is
        not a crate file (a text layer is saved through a temporary file by USD itself)."""
        _lock(self.fd)
        with open(self.target, "rb") as fh:
            info = _crate_tail_start(fh)
            if info is None:
                _unlock(self.fd)
                return False
            boot, start, size = info
            fh.seek(start)
            tail = fh.read(size - start)
        body = boot + tail
        fields = (os.getpid(), size, start, len(tail))
        crc = zlib.crc32(struct.pack("<qqqq", *fields) + body) & 0xFFFFFFFF
        os.pwrite(self.fd, _HEAD.pack(_MAGIC, *fields, crc) + body, 0)
        os.ftruncate(self.fd, _HEAD.size + len(body))
        return True

    def end(self) -> None:
        """The save finished: mark the journal idle and unlock it."""
        os.pwrite(self.fd, _IDLE, 0)
        _unlock(self.fd)

    def rollback(self) -> None:
        """The save failed in this process: put the previous bytes back."""
        _rollback_from(self.fd, self.target)
        self.end()

    def close(self, remove: bool = True) -> None:
        if self.fd < 0:
            return
        try:
            if remove:
                _lock(self.fd)
                self.path.unlink(missing_ok=True)
        finally:
            os.close(self.fd)
            self.fd = -1


def _read_record(fd: int):
    data = os.pread(fd, os.fstat(fd).st_size, 0)
    if len(data) < _HEAD.size:
        return None
    magic, pid, size, start, n, crc = _HEAD.unpack_from(data)
    body = data[_HEAD.size:]
    if magic != _MAGIC:
        return ("idle", pid)
    if len(body) != _BOOT + n or zlib.crc32(struct.pack("<qqqq", pid, size, start, n) + body) & 0xFFFFFFFF != crc:
        return ("idle", pid)  # never completed: the save had not started
    return ("valid", pid, size, start, body[:_BOOT], body[_BOOT:])


def _rollback_from(fd: int, target: Path) -> bool:
    rec = _read_record(fd)
    if rec is None or rec[0] != "valid":
        return False
    _, _, size, start, boot, tail = rec
    with open(target, "r+b") as fh:
        fh.seek(start)
        fh.write(tail)
        fh.truncate(size)
        fh.seek(0)
        fh.write(boot)
    return True


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


class _ReaderLock:
    """Held while a reader repairs and opens a stage: waits out a save in progress, rolls back a save that a dead
    writer left unfinished, removes stale idle journals of dead writers."""

    def __init__(self, path: Path, timeout: float = 5.0):
        self.path, self.timeout, self.fd, self.repaired = path, timeout, -1, False

    def __enter__(self):
        jp = journal_path(self.path)
        try:
            self.fd = os.open(jp, os.O_RDWR)
        except OSError:
            return self
        if not _lock(self.fd, timeout=self.timeout):
            return self  # a live writer is stuck inside a save: read what is there
        rec = _read_record(self.fd)
        if rec is not None and rec[0] == "valid" and self.path.exists():
            # valid and unlocked: its writer died inside a save (a live writer holds the lock until it is idle)
            try:
                _rollback_from(self.fd, self.path)
            except OSError as exc:
                self.__exit__()
                raise TimelineError(f"{self.path}: a crashed writer left a save unfinished and the rollback "
                                    f"journal {jp.name} cannot be applied: {exc}") from None
            self.repaired = True
            jp.unlink(missing_ok=True)
        elif rec is not None and not _pid_alive(rec[1]):  # idle, and its writer is gone
            jp.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc):
        if self.fd >= 0:
            os.close(self.fd)  # releases the lock
            self.fd = -1
        return False


# --------------------------------------------------------------------------------------------------------------
# writer


def _identifier(name: str, taken: set) -> str:
    """A valid USD identifier for ``name`` that is not in ``taken`` (a _2, _3 ... suffix on a clash)."""
    from pxr import Tf

    base = Tf.MakeValidIdentifier(str(name)) or "_"
    ident, k = base, 2
    while ident in taken:
        ident, k = f"{base}_{k}", k + 1
    return ident


def _extent(points: np.ndarray, pad: float = 0.0):
    from pxr import Gf, Vt

    lo, hi = points.min(0) - pad, points.max(0) + pad
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


class TimelineWriter:
    """Writes an edit as a USD timeline, one time sample per :meth:`write_frame` (see the module docstring for the
    layout and the crash-safety scheme). A context manager; :meth:`close` removes the rollback journal.

    ``path`` is checked at once with :func:`tow3d_warp.export.check_output_path` (extension in
    :data:`TIMELINE_EXTENSIONS`, an existing writable folder: :class:`~tow3d_warp.export.ExportError` otherwise);
    nothing is written before the first frame. ``config`` and ``metadata`` are JSON-able dicts (nested dicts and
    lists ok; tuples are stored as lists)."""

    def __init__(self, path, *, fps: float = 24.0, config: dict | None = None, metadata: dict | None = None,
                 up_axis: str = "Y", meters_per_unit: float = 1.0):
        from .export import check_output_path

        self.path = Path(os.path.abspath(check_output_path(path, TIMELINE_EXTENSIONS)))
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps}")
        axis = str(up_axis).upper()
        if axis not in ("Y", "Z"):
            raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
        meters_per_unit = float(meters_per_unit)
        if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
            raise ValueError(f"meters_per_unit must be a positive number, got {meters_per_unit}")
        self.fps, self.up_axis, self.meters_per_unit = fps, axis, meters_per_unit
        self.config = _jsonable(config, "config")
        self.metadata = _jsonable(metadata, "metadata")
        self.frames: list[int] = []
        self.save_seconds: list[float] = []  # wall time of each frame's save (journal + USD save)
        self._names: dict[str, dict[str, str]] = {"scalars": {}, "arrays": {}}
        self._stage = None
        self._layer = None
        self._journal: _Journal | None = None
        self._closed = False
        self._point_width = 0.01

    # -- context manager ---------------------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish: the file already holds every frame; drop the stage and remove the journal. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stage = self._layer = None
        if self._journal is not None:
            self._journal.close(remove=True)
            self._journal = None

    # -- frames ------------------------------------------------------------------------------------------------
    def write_frame(self, frame: int, verts, faces, colors=None, *, handles=None, targets=None, structure=None,
                    scalars: dict | None = None, arrays: dict | None = None) -> None:
        """Add one frame (USD time code ``frame``) and save. Frames start at 0 and increase (gaps allowed).

        ``verts`` (V, 3), ``faces`` (F, 3) int indices into verts, ``colors`` (V, 3) in [0, 1] (clamped) or None;
        ``handles``/``targets``/``structure`` (n, 3) or None (None and an empty array are the same); ``scalars``
        {name: float}; ``arrays`` {name: 1-D float array}. numpy arrays or torch tensors (any device). Inputs are
        checked before anything is written: a ValueError leaves the file as it was."""
        if self._closed:
            raise ValueError(f"TimelineWriter for {self.path} is closed")
        if isinstance(frame, bool):
            raise TypeError("frame must be an integer, got bool")
        try:
            frame = operator.index(frame)
        except TypeError:
            raise TypeError(f"frame must be an integer, got {type(frame).__name__}") from None
        if not self.frames and frame != 0:
            raise ValueError(f"the first frame must be 0, got {frame}")
        if self.frames and frame <= self.frames[-1]:
            raise ValueError(f"frames must be written in increasing order: frame {frame} after frame "
                             f"{self.frames[-1]}")
        v = _points(verts, "verts")
        f = _numpy(faces, "faces")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {tuple(f.shape)}")
        if f.size and not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces must be integer indices, got dtype {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"faces index outside verts (indices {f.min()}..{f.max()}, {len(v)} vertices)")
        f = np.ascontiguousarray(f, dtype=np.int32)
        c = None
        if colors is not None:
            c = _numpy(colors, "colors", np.float32)
            if c.shape != v.shape:
                raise ValueError(f"colors must have shape {v.shape} (one RGB per vertex), got {tuple(c.shape)}")
            if np.isnan(c).any():
                raise ValueError("colors contains NaN")
            c = np.ascontiguousarray(np.clip(c, 0.0, 1.0))
        pts = {}
        for key, value in (("handles", handles), ("targets", targets), ("structure", structure)):
            pts[key] = None if value is None else _points(value, key)
        sc = {}
        for name, value in (scalars or {}).items():
            try:
                sc[str(name)] = float(value.item() if hasattr(value, "item") else value)
            except (TypeError, ValueError):
                raise ValueError(f"scalar {name!r} must be a number, got {value!r}") from None
        ar = {}
        for name, value in (arrays or {}).items():
            a = _numpy(value, f"array {name!r}")
            if a.ndim != 1 or not np.issubdtype(a.dtype, np.number):
                raise ValueError(f"array {name!r} must be a 1-D array of numbers, got shape {tuple(a.shape)} "
                                 f"dtype {a.dtype}")
            ar[str(name)] = np.ascontiguousarray(a, dtype=np.float64)

        if self._stage is None:  # the first frame: a temporary file, renamed over the target once saved
            from .export import atomic_path

            try:
                with atomic_path(self.path) as tmp:
                    tmp.unlink()  # Usd.Stage.CreateNew wants a fresh path
                    self._create(tmp, v)
                    self._author(frame, v, f, c, pts, sc, ar)
                    t0 = time.perf_counter()
                    if not self._layer.Save():
                        raise OSError(f"{self.path}: could not write the first frame")
                    self._stage = self._layer = None
                    if self._journal is None:  # takes over (and idles) a journal that a crashed writer left
                        self._journal = _Journal(self.path)
                # atomic_path renamed the file to self.path: reopen it from there, so that later saves are
                # incremental in-place saves of that file
                self._reopen()
                self.save_seconds.append(time.perf_counter() - t0)
            except BaseException:
                self._stage = self._layer = None
                self._names = {"scalars": {}, "arrays": {}}
                raise
        else:
            self._author(frame, v, f, c, pts, sc, ar)
            self._save()
        self.frames.append(frame)

    # -- internals ---------------------------------------------------------------------------------------------
    def _create(self, tmp: Path, v: np.ndarray) -> None:
        from pxr import Usd, UsdGeom

        stage = Usd.Stage.CreateNew(str(tmp))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if self.up_axis == "Y" else UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, self.meters_per_unit)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(0)
        stage.SetTimeCodesPerSecond(self.fps)
        stage.SetFramesPerSecond(self.fps)
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        mesh = UsdGeom.Mesh.Define(stage, "/World/Mesh")
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateDoubleSidedAttr(False)
        if len(v):
            self._point_width = float(max(1e-4, 0.012 * np.linalg.norm(v.max(0) - v.min(0))))
        self._stage, self._layer = stage, stage.GetRootLayer()

    def _points_prim(self, key: str, frame: int):
        from pxr import Gf, Sdf, UsdGeom, Vt

        name, rgb = _POINT_PRIMS[key]
        path = f"/World/{name}"
        prim = self._stage.GetPrimAtPath(path)
        if prim:
            return UsdGeom.Points(prim)
        pts = UsdGeom.Points.Define(self._stage, path)
        pv = UsdGeom.PrimvarsAPI(pts).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                    UsdGeom.Tokens.constant)
        pv.Set(Vt.Vec3fArray([Gf.Vec3f(*rgb)]))
        pts.CreateWidthsAttr(Vt.FloatArray([self._point_width]))
        pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        if frame > 0:  # earlier frames had none
            pts.CreatePointsAttr().Set(Vt.Vec3fArray(), 0)
            pts.CreateExtentAttr().Set(self._empty_extent, 0)
        return pts

    def _author(self, frame, v, f, c, pts, sc, ar) -> None:
        from pxr import Sdf, UsdGeom, Vt

        t = float(frame)
        stage = self._stage
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Mesh"))
        mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(v), t)
        mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(f), 3, np.int32)), t)
        mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(f.reshape(-1)), t)
        ext = _extent(v) if len(v) else _extent(np.zeros((1, 3), np.float32))
        self._empty_extent = ext
        mesh.GetExtentAttr().Set(ext, t)
        api = UsdGeom.PrimvarsAPI(mesh)
        pv = api.GetPrimvar("displayColor")
        if c is not None and not pv:
            pv = api.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
            if frame > 0:
                pv.Set(Vt.Vec3fArray(), 0)
        if pv:
            pv.Set(Vt.Vec3fArray.FromNumpy(c) if c is not None else Vt.Vec3fArray(), t)
        for key, p in pts.items():
            if p is None and not stage.GetPrimAtPath(f"/World/{_POINT_PRIMS[key][0]}"):
                continue
            prim = self._points_prim(key, frame)
            if p is None or not len(p):
                prim.GetPointsAttr().Set(Vt.Vec3fArray(), t)
                prim.GetExtentAttr().Set(ext, t)
            else:
                prim.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p), t)
                prim.GetExtentAttr().Set(_extent(p, self._point_width / 2), t)
        world = stage.GetPrimAtPath("/World")
        for kind, values, tname in (("scalars", sc, Sdf.ValueTypeNames.Double),
                                    ("arrays", ar, Sdf.ValueTypeNames.DoubleArray)):
            names = self._names[kind]
            for name, value in values.items():
                if name not in names:
                    names[name] = _identifier(name, {*self._names["scalars"].values(),
                                                     *self._names["arrays"].values()})
                    attr = world.CreateAttribute(_PREFIX + names[name], tname, custom=True)
                    attr.SetCustomDataByKey("tow3d:name", name)
                attr = world.GetAttribute(_PREFIX + names[name])
                attr.Set(Vt.DoubleArray.FromNumpy(value) if kind == "arrays" else value, t)
        stage.SetEndTimeCode(t)
        self._layer.customLayerData = {
            "tow3d:version": FORMAT_VERSION,
            "tow3d:frames": len(self.frames) + 1,
            "tow3d:config": _to_usd(self.config),
            "tow3d:metadata": _to_usd(self.metadata),
            "tow3d:scalars": dict(self._names["scalars"]),
            "tow3d:arrays": dict(self._names["arrays"]),
        }

    def _save(self) -> None:
        t0 = time.perf_counter()
        journaled = self._journal.begin()
        why = ""
        try:
            ok = self._layer.Save()
        except Exception as exc:  # Tf.ErrorException (disk full, file removed, ...)
            ok, why = False, f": {_one_line(exc)}"
        if not ok:
            if journaled:
                self._journal.rollback()
            self.close()
            raise OSError(f"{self.path}: saving a frame failed{why}; the file keeps the frames before it")
        if journaled:
            self._journal_end()
        self.save_seconds.append(time.perf_counter() - t0)

    def _journal_end(self) -> None:  # a separate method so that tests can stop a writer right here
        self._journal.end()

    def _reopen(self) -> None:
        from pxr import Sdf, Usd

        layer = Sdf.Layer.Find(str(self.path))
        if layer:  # a stale copy of an older file at this path is open in this process
            layer.Reload(True)
        else:
            layer = Sdf.Layer.FindOrOpen(str(self.path))
        self._layer = layer
        self._stage = Usd.Stage.Open(layer)


# --------------------------------------------------------------------------------------------------------------
# reader


@dataclass
class FrameData:
    """One frame of a timeline. ``verts`` (V, 3) float32, ``faces`` (F, 3) int64, ``colors`` (V, 3) float32 or
    None; ``handles``/``targets``/``structure`` (n, 3) float32 or None; ``scalars`` {name: float} and ``arrays``
    {name: (k,) float64} hold only what was written at this frame."""

    frame: int
    verts: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None
    handles: np.ndarray | None
    targets: np.ndarray | None
    structure: np.ndarray | None
    scalars: dict
    arrays: dict


@dataclass
class Timeline:
    """A tow3d timeline read back (:func:`read_timeline`). ``frames`` are the written frame numbers (time codes)."""

    path: Path
    frames: list
    fps: float
    config: dict
    metadata: dict
    up_axis: str = "Y"
    meters_per_unit: float = 1.0
    scalar_names: list = field(default_factory=list)
    array_names: list = field(default_factory=list)
    repaired: bool = False  # a save interrupted by a crash was rolled back when this was read
    _stage: object = field(default=None, repr=False, compare=False)
    _attrs: dict = field(default_factory=dict, repr=False, compare=False)

    def __len__(self) -> int:
        return len(self.frames)

    def __post_init__(self):
        self._frame_set = set(self.frames)

    def _check(self, i) -> int:
        try:
            i = operator.index(i)
        except TypeError:
            raise TypeError(f"frame must be an integer, got {type(i).__name__}") from None
        if i not in self._frame_set:
            raise TimelineError(f"frame {i} is not in {self.path} ({_frames_text(self.frames)})")
        return i

    def _get(self, key: str, t: int):
        entry = self._attrs.get(key)
        if entry is None or t not in entry[1]:
            return None
        return entry[0].Get(float(t))

    def _array(self, key, t, dtype, shape=None):
        val = self._get(key, t)
        if val is None or len(val) == 0:
            return None
        a = np.array(val, dtype=dtype)
        return a.reshape(shape) if shape else a

    def frame(self, i: int) -> FrameData:
        """The data written at frame ``i`` (a frame number from :attr:`frames`)."""
        i = self._check(i)
        verts = self._array("points", i, np.float32)
        faces = self._array("faceVertexIndices", i, np.int64, (-1, 3))
        return FrameData(
            frame=i,
            verts=verts if verts is not None else np.zeros((0, 3), np.float32),
            faces=faces if faces is not None else np.zeros((0, 3), np.int64),
            colors=self._array("displayColor", i, np.float32),
            handles=self._array("handles", i, np.float32),
            targets=self._array("targets", i, np.float32),
            structure=self._array("structure", i, np.float32),
            scalars={n: float(x) for n in self.scalar_names if (x := self._get("s:" + n, i)) is not None},
            arrays={n: np.array(x, np.float64) for n in self.array_names if (x := self._get("a:" + n, i)) is not None},
        )

    def counts(self, i: int) -> tuple[int, int]:
        """(vertices, faces) at frame ``i``, without copying the arrays."""
        i = self._check(i)
        p, f = self._get("points", i), self._get("faceVertexCounts", i)
        return (len(p) if p is not None else 0), (len(f) if f is not None else 0)

    def scalars_series(self, name: str) -> np.ndarray:
        """The scalar ``name`` over :attr:`frames` (float64, NaN where a frame did not write it)."""
        if name not in self.scalar_names:
            raise KeyError(f"no scalar {name!r} in {self.path}; scalars: {', '.join(self.scalar_names) or 'none'}")
        out = np.full(len(self.frames), np.nan)
        for k, t in enumerate(self.frames):
            v = self._get("s:" + name, t)
            if v is not None:
                out[k] = v
        return out


def _frames_text(frames) -> str:
    if not frames:
        return "no frames"
    return f"{len(frames)} frame{'s' if len(frames) != 1 else ''}, {frames[0]}..{frames[-1]}"


def _one_line(exc: Exception) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[-1] if lines else type(exc).__name__
    return text[:200]


def read_timeline(path) -> Timeline:
    """Read a timeline written by :class:`TimelineWriter`. A save that a crashed writer left unfinished is rolled
    back first (``Timeline.repaired``). Raises :class:`TimelineError` naming the file when it is missing, not a
    USD stage, or not a tow3d timeline."""
    from pxr import Sdf, Usd, UsdGeom

    path = Path(os.fspath(path))
    if path.is_dir():
        raise TimelineError(f"{path}: is a folder, not a timeline")
    if not path.exists():
        raise TimelineError(f"{path}: no such file")
    with _ReaderLock(path) as lock:
        try:
            layer = Sdf.Layer.OpenAsAnonymous(str(path))
        except Exception as exc:  # Tf.ErrorException
            raise TimelineError(f"{path}: not a readable USD stage ({_one_line(exc)})") from None
        if layer is None:
            raise TimelineError(f"{path}: not a readable USD stage")
        data = dict(layer.customLayerData)
        stage = Usd.Stage.Open(layer)
    mesh_prim = stage.GetPrimAtPath("/World/Mesh")
    if "tow3d:frames" not in data or not mesh_prim or not mesh_prim.IsA(UsdGeom.Mesh):
        raise TimelineError(f"{path}: not a tow3d timeline (no tow3d:frames in its customLayerData or no "
                            f"/World/Mesh)")
    mesh = UsdGeom.Mesh(mesh_prim)
    attrs = {}

    def add(key, attr):
        if attr and attr.HasAuthoredValue():
            attrs[key] = (attr, {round(t) for t in attr.GetTimeSamples()})

    add("points", mesh.GetPointsAttr())
    add("faceVertexCounts", mesh.GetFaceVertexCountsAttr())
    add("faceVertexIndices", mesh.GetFaceVertexIndicesAttr())
    pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("displayColor")
    if pv:
        add("displayColor", pv.GetAttr())
    for key, (name, _) in _POINT_PRIMS.items():
        prim = stage.GetPrimAtPath(f"/World/{name}")
        if prim:
            add(key, UsdGeom.Points(prim).GetPointsAttr())
    world = stage.GetPrimAtPath("/World")
    names = {}
    for kind, tag in (("scalars", "s:"), ("arrays", "a:")):
        mapping = dict(data.get(f"tow3d:{kind}", {}))
        names[kind] = list(mapping)
        for name, ident in mapping.items():
            add(tag + name, world.GetAttribute(_PREFIX + ident))
    frames = sorted(attrs["points"][1]) if "points" in attrs else []
    fps = stage.GetTimeCodesPerSecond()
    return Timeline(path=path, frames=frames, fps=float(fps), config=_from_usd(data.get("tow3d:config", {})),
                    metadata=_from_usd(data.get("tow3d:metadata", {})), up_axis=str(UsdGeom.GetStageUpAxis(stage)),
                    meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)), scalar_names=names["scalars"],
                    array_names=names["arrays"], repaired=lock.repaired, _stage=stage, _attrs=attrs)


# --------------------------------------------------------------------------------------------------------------
# summary


def _fmt(x: float) -> str:
    if x is None or not math.isfinite(x):
        return str(x)
    return f"{x:.6g}"


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k in sorted(d):
        v = d[k]
        if isinstance(v, dict) and v:
            out += _flatten(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _dict_summary(d: dict, width: int = 100, max_items: int = 40) -> list[str]:
    items = _flatten(d)
    parts = []
    for k, v in items[:max_items]:
        text = json.dumps(v) if not isinstance(v, str) else v
        if len(text) > 40:
            text = text[:37] + "..."
        parts.append(f"{k}={text}")
    if len(items) > max_items:
        parts.append(f"... ({len(items) - max_items} more)")
    lines, cur = [], ""
    for p in parts:
        if cur and len(cur) + 2 + len(p) > width:
            lines.append(cur)
            cur = p
        else:
            cur = f"{cur}, {p}" if cur else p
    if cur:
        lines.append(cur)
    return lines


def _range_text(values) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:,}" if lo == hi else f"{lo:,}..{hi:,}"


def timeline_info(path, timeline: Timeline | None = None) -> str:
    """A human summary of a timeline: frames, fps, duration, vertex/face counts, point sets, first/last value of each
    scalar, the final max handle distance, config and metadata."""
    tl = timeline if timeline is not None else read_timeline(path)
    lines = [f"tow3d timeline {tl.path}"]
    if tl.repaired:
        lines.append("  (an unfinished save left by a crashed writer was rolled back)")
    fr = tl.frames
    if not fr:
        lines.append("frames:     none")
        return "\n".join(lines)
    gaps = "" if fr == list(range(fr[0], fr[-1] + 1)) else " (not consecutive)"
    lines.append(f"frames:     {len(fr)} (time codes {fr[0]}..{fr[-1]}{gaps}), {_fmt(tl.fps)} fps, "
                 f"duration {(fr[-1] + 1) / tl.fps:.2f} s")
    counts = [tl.counts(t) for t in fr]
    lines.append(f"mesh:       {_range_text([c[0] for c in counts])} vertices, "
                 f"{_range_text([c[1] for c in counts])} faces")
    last = tl.frame(fr[-1])
    for key, label in (("handles", "handles"), ("targets", "targets"), ("structure", "structure points")):
        if key in tl._attrs:
            n = [len(v) if (v := tl._get(key, t)) is not None else 0 for t in fr]
            lines.append(f"{label + ':':<12}{_range_text(n)} (frames with any: {sum(1 for x in n if x)})")
    lines.append(f"stage:      up axis {tl.up_axis}, {_fmt(tl.meters_per_unit)} m per unit")
    if tl.scalar_names:
        lines.append("scalars (first -> last frame written):")
        width = max(len(n) for n in tl.scalar_names)
        for name in tl.scalar_names:
            s = tl.scalars_series(name)
            ok = np.flatnonzero(~np.isnan(s))
            if len(ok):
                lines.append(f"  {name:<{width}}  {_fmt(s[ok[0]])} -> {_fmt(s[ok[-1]])}  ({len(ok)} frames)")
            else:
                lines.append(f"  {name:<{width}}  (no finite values)")
    if tl.array_names:
        lines.append("arrays (last frame): " + ", ".join(
            f"{n} [{len(last.arrays[n])}]" if n in last.arrays else f"{n} [-]" for n in tl.array_names))
    dist = None
    if last.handles is not None and last.targets is not None and last.handles.shape == last.targets.shape:
        dist = float(np.linalg.norm(last.handles.astype(np.float64) - last.targets, axis=1).max())
        lines.append(f"final max handle distance: {_fmt(dist)} (|handle - target| at frame {fr[-1]})")
    else:
        for name in tl.array_names:
            if "dist" in name.lower() and name in last.arrays and len(last.arrays[name]):
                lines.append(f"final max handle distance: {_fmt(float(np.max(last.arrays[name])))} "
                             f"(max of {name} at frame {fr[-1]})")
                break
    for title, d in (("config", tl.config), ("metadata", tl.metadata)):
        if d:
            body = _dict_summary(d)
            lines.append(f"{title}:".ljust(12) + body[0])
            lines += ["            " + b for b in body[1:]]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------------
# filmstrip


def _default_frames(frames: list, n: int = 6) -> list:
    if len(frames) <= n:
        return list(frames)
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, n)).astype(int))
    return [frames[k] for k in idx]


def _preview_camera():
    """render_preview's default view parameters (read from its signature, so the dots follow its camera)."""
    import inspect

    from .export import render_preview

    params = inspect.signature(render_preview).parameters
    return {k: params[k].default for k in ("azimuth_deg", "elevation_deg", "radius")}


def _project(points: np.ndarray, mvp, h: int, w: int):
    """Pixel coordinates (x, y with row 0 at the TOP, as render_preview returns images) and an in-front mask."""
    import torch

    p = torch.as_tensor(np.asarray(points), dtype=mvp.dtype)
    hom = torch.cat([p, torch.ones_like(p[:, :1])], 1) @ mvp.T
    px = (hom[:, 0] / hom[:, 3] + 1) * 0.5 * w - 0.5  # the rasterizer's pixel centres (row 0 at the bottom) ...
    py = (h - 1) - ((hom[:, 1] / hom[:, 3] + 1) * 0.5 * h - 0.5)  # ... flipped like render_preview's output
    return px, py, hom[:, 3] > 1e-6


def _splat(img, points: np.ndarray, mvp, rgb, radius: float):
    """Draw ``points`` as filled discs (dark rim) into ``img`` (H, W, 3), row 0 at the TOP."""
    import torch

    if points is None or not len(points):
        return img
    h, w, _ = img.shape
    px, py, ok = _project(points, mvp, h, w)
    color = torch.tensor(rgb, dtype=img.dtype)
    rim = color * 0.35
    r_out = radius + 1.0
    for x, y, good in zip(px.tolist(), py.tolist(), ok.tolist()):
        if not good:
            continue
        x0, x1 = max(0, math.floor(x - r_out)), min(w, math.ceil(x + r_out) + 1)
        y0, y1 = max(0, math.floor(y - r_out)), min(h, math.ceil(y + r_out) + 1)
        if x0 >= x1 or y0 >= y1:
            continue
        ys, xs = torch.meshgrid(torch.arange(y0, y1, dtype=img.dtype), torch.arange(x0, x1, dtype=img.dtype),
                                indexing="ij")
        d = ((xs - x) ** 2 + (ys - y) ** 2).sqrt()
        patch = img[y0:y1, x0:x1]
        patch[d <= r_out] = rim
        patch[d <= radius] = color
    return img


def render_points_preview(verts, faces, colors, *, handles=None, targets=None, resolution: int = 192):
    """:func:`tow3d_warp.export.render_preview` of a mesh with handles (blue) and targets (red) drawn as dots:
    (H, W, 3) in [0, 1], row 0 at the top."""
    from .export import render_preview
    from .ops import orbit_cameras

    cam = _preview_camera()
    # rendered where the mesh lives (a GPU machine's Warp may have no CPU compiler); the image comes back on the CPU
    img = render_preview(verts.detach(), faces.detach(), colors.detach().to(verts.device), resolution, **cam)
    mvp, _ = orbit_cameras(1, radius=cam["radius"], elevation_deg=cam["elevation_deg"],
                           azimuth_offset_deg=cam["azimuth_deg"])
    dot = max(1.5, resolution / 80)
    for pts, key in ((targets, "targets"), (handles, "handles")):
        if pts is not None:
            img = _splat(img, np.asarray(pts.detach().cpu() if hasattr(pts, "detach") else pts, dtype=np.float32),
                         mvp[0], _POINT_PRIMS[key][1], dot)
    return img


def render_filmstrip(path, out_png, frames: list | None = None, resolution: int = 192, cols: int | None = None,
                     timeline: Timeline | None = None) -> Path:
    """Render chosen frames (default: about 6 evenly spaced, first and last included) with
    :func:`tow3d_warp.export.render_preview`, handles as blue and targets as red dots, tiled
    (:func:`tow3d_warp.export.tile_images`, ``cols`` per row, default all in one row up to 6) and written to
    ``out_png`` atomically. Returns the PNG path."""
    import torch

    from .export import check_output_path, render_preview, tile_images, write_png
    from .ops import orbit_cameras

    out_png = check_output_path(out_png, (".png",))
    resolution = int(resolution)
    if not 16 <= resolution <= 2048:
        raise ValueError(f"resolution must lie in [16, 2048], got {resolution}")
    tl = timeline if timeline is not None else read_timeline(path)
    if not tl.frames:
        raise TimelineError(f"{tl.path}: has no frames")
    frames = _default_frames(tl.frames) if frames is None else [int(f) for f in frames]
    if not frames:
        raise ValueError("frames must not be empty")
    missing = [f for f in frames if f not in set(tl.frames)]
    if missing:
        raise TimelineError(f"frames not in {tl.path}: {', '.join(map(str, missing))} "
                            f"(it has {_frames_text(tl.frames)})")
    cam = _preview_camera()
    mvp, _ = orbit_cameras(1, radius=cam["radius"], elevation_deg=cam["elevation_deg"],
                           azimuth_offset_deg=cam["azimuth_deg"])
    mvp = mvp[0]
    dot = max(1.5, resolution / 80)
    tiles = []
    for t in frames:
        fd = tl.frame(t)
        v = torch.from_numpy(fd.verts)
        f = torch.from_numpy(fd.faces)
        c = torch.from_numpy(fd.colors) if fd.colors is not None else torch.full_like(v, 0.72)
        img = render_preview(v, f, c, resolution, **cam)
        img = _splat(img, fd.targets, mvp, _POINT_PRIMS["targets"][1], dot)
        img = _splat(img, fd.handles, mvp, _POINT_PRIMS["handles"][1], dot)
        tiles.append(img)
    cols = min(len(tiles), 6) if cols is None else max(1, int(cols))
    return write_png(out_png, tile_images(tiles, cols))


# --------------------------------------------------------------------------------------------------------------
# tow3d usd-info


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(message)


def _parse_frames(text: str) -> list[int]:
    out = []
    for tok in text.split(","):
        tok = tok.strip()
        if not tok:
            continue
        try:
            out.append(int(tok))
        except ValueError:
            raise _UsageError(f"--frames: {tok!r} is not a frame number (expected e.g. 0,10,20)") from None
    if not out:
        raise _UsageError("--frames: no frame numbers given (expected e.g. 0,10,20)")
    return out


def usd_info_main(argv=None) -> int:
    """``tow3d usd-info STAGE [--filmstrip OUT.png] [--frames 0,10,20] [--resolution N]``: print the timeline
    summary (and with --frames, one line per chosen frame); with --filmstrip render those frames (default about 6)
    to a PNG. Exit 0 on success, 1 for a missing/invalid stage, frames not in it or an unwritable output, 2 for a
    bad command line. Errors are one line on stderr: ``tow3d usd-info: error: ...``."""
    prog = "tow3d usd-info"
    argv = list(sys.argv[1:] if argv is None else argv)
    p = _Parser(prog=prog, description="Summarise a tow3d USD timeline (one time sample per edit iteration) and "
                "optionally render a filmstrip of some of its frames.")
    p.add_argument("stage", metavar="STAGE", help="a timeline .usdc/.usd/.usda written by TimelineWriter")
    p.add_argument("--filmstrip", metavar="OUT.png", help="render frames to this PNG")
    p.add_argument("--frames", metavar="LIST", help="comma-separated frame numbers, e.g. 0,10,20 (default for the "
                   "filmstrip: about 6 evenly spaced, first and last included)")
    p.add_argument("--resolution", type=int, default=192, metavar="N", help="filmstrip tile size in pixels "
                   "(16..2048, default 192)")
    p.add_argument("--cols", type=int, default=None, metavar="N", help="filmstrip tiles per row (default: one row, "
                   "up to 6)")
    try:
        try:
            args = p.parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        frames = _parse_frames(args.frames) if args.frames is not None else None
        if not 16 <= args.resolution <= 2048:
            raise _UsageError(f"--resolution must lie in [16, 2048], got {args.resolution}")
        if args.cols is not None and args.cols < 1:
            raise _UsageError(f"--cols must be >= 1, got {args.cols}")
    except _UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    from .export import ExportError, check_output_path

    try:
        tl = read_timeline(args.stage)
        if frames is not None:
            missing = [f for f in frames if f not in set(tl.frames)]
            if missing:
                raise TimelineError(f"frames not in {tl.path}: {', '.join(map(str, missing))} "
                                    f"(it has {_frames_text(tl.frames)})")
        if args.filmstrip is not None:
            out = check_output_path(args.filmstrip, (".png",))
        print(timeline_info(tl.path, tl))
        if frames is not None:
            print("chosen frames:")
            for t in frames:
                nv, nf = tl.counts(t)
                fd = tl.frame(t)
                sc = ", ".join(f"{k}={_fmt(v)}" for k, v in fd.scalars.items())
                print(f"  frame {t}: {nv:,} vertices, {nf:,} faces" + (f", {sc}" if sc else ""))
        if args.filmstrip is not None:
            from .export import read_png_size

            render_filmstrip(tl.path, out, frames, args.resolution, args.cols, timeline=tl)
            w, h = read_png_size(out)
            shown = frames if frames is not None else _default_frames(tl.frames)
            print(f"filmstrip: {out} ({w}x{h}, frames {', '.join(map(str, shown))})")
    except (TimelineError, ExportError, OSError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(usd_info_main())
