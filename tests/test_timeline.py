"""USD timelines of edits (tow3d_warp.timeline): round trip, metadata, validators, crash safety under SIGKILL, error
paths, filmstrip and `tow3d usd-info`."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from tow3d_warp import timeline as tlm
from tow3d_warp.export import ExportError, write_usd
from tow3d_warp.timeline import (TimelineError, TimelineWriter, journal_path, read_timeline, render_filmstrip,
                                 timeline_info, usd_info_main)

ROOT = Path(__file__).resolve().parents[1]

# a deterministic frame, shared with the subprocesses below (exec'd there)
FRAME_SRC = """
import numpy as np

def sphere(n_lat, n_lon, r=0.4):
    th = np.linspace(0, np.pi, n_lat)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    t, p = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.cos(t), np.sin(t) * np.sin(p)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]]) * r
    m, faces = len(th), []
    for j in range(n_lon):
        k = (j + 1) % n_lon
        faces.append((0, 1 + k, 1 + j))
        for i in range(m - 1):
            a, b, c, d = 1 + i * n_lon + j, 1 + i * n_lon + k, 1 + (i + 1) * n_lon + j, 1 + (i + 1) * n_lon + k
            faces += [(a, b, d), (a, d, c)]
        last = len(v) - 1
        faces.append((last, 1 + (m - 1) * n_lon + j, 1 + (m - 1) * n_lon + k))
    return v.astype(np.float32), np.asarray(faces, np.int64)

def frame_data(i):
    v, f = sphere(6 + i % 3, 8 + i % 4)  # the topology changes from frame to frame
    v = v * (1.0 + 0.01 * i) + np.float32(0.001 * i)
    return v.astype(np.float32), f
"""
_ns: dict = {}
exec(FRAME_SRC, _ns)
frame_data = _ns["frame_data"]


def write_edit(path, n=4, **kw):
    """n frames with everything a timeline holds; returns what was written per frame."""
    rng = np.random.default_rng(0)
    written = []
    with TimelineWriter(path, fps=12.0, **kw) as w:
        for i in range(n):
            v, f = frame_data(i)
            c = None if i == 2 else rng.random((len(v), 3)) * 1.2 - 0.1  # clamped to [0, 1]
            h = rng.random((3, 3)).astype(np.float32) - 0.5
            tg = None if i == 1 else h + 0.05
            st = rng.random((5, 3)).astype(np.float32) if i >= 1 else None
            sc = {"loss/total": 1.0 / (i + 1), "max distance": 0.3 - 0.05 * i}
            if i != 1:
                sc["only some"] = float(i)
            ar = {"handle distance": rng.random(3)}
            w.write_frame(i, v, f, c, handles=h, targets=tg, structure=st, scalars=sc, arrays=ar)
            written.append({"v": v, "f": f, "c": c, "h": h, "t": tg, "s": st, "sc": sc, "ar": ar})
    return written


# --------------------------------------------------------------------------------------------------------------
# round trip


def test_round_trip(tmp_path):
    path = tmp_path / "edit.usdc"
    written = write_edit(path)
    tl = read_timeline(path)
    assert tl.frames == [0, 1, 2, 3] and tl.fps == 12.0 and len(tl) == 4
    assert tl.scalar_names == ["loss/total", "max distance", "only some"] or \
        sorted(tl.scalar_names) == ["loss/total", "max distance", "only some"]
    for i, w in enumerate(written):
        fd = tl.frame(i)
        np.testing.assert_array_equal(fd.verts, w["v"])
        np.testing.assert_array_equal(fd.faces, w["f"])
        if w["c"] is None:
            assert fd.colors is None
        else:
            np.testing.assert_array_equal(fd.colors, np.clip(w["c"], 0, 1).astype(np.float32))
        np.testing.assert_array_equal(fd.handles, w["h"])
        for got, want in ((fd.targets, w["t"]), (fd.structure, w["s"])):
            assert (got is None) if want is None else np.array_equal(got, want)
        assert fd.scalars == w["sc"]  # doubles: exact
        assert fd.arrays.keys() == w["ar"].keys()
        np.testing.assert_array_equal(fd.arrays["handle distance"], w["ar"]["handle distance"])
    assert len(tl.frame(0).faces) != len(tl.frame(1).faces)  # topology really changed
    np.testing.assert_array_equal(tl.scalars_series("loss/total"), [1, 1 / 2, 1 / 3, 1 / 4])
    s = tl.scalars_series("only some")
    assert s[0] == 0 and np.isnan(s[1]) and s[2] == 2 and s[3] == 3
    with pytest.raises(KeyError, match="no scalar 'nope'"):
        tl.scalars_series("nope")
    with pytest.raises(TimelineError, match=r"frame 9 is not in .*edit.usdc \(4 frames, 0..3\)"):
        tl.frame(9)

    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 3)
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == 12
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    world = stage.GetPrimAtPath("/World")
    assert world.GetAttribute("tow3d:loss_total").GetTimeSamples() == [0, 1, 2, 3]  # sanitised names
    assert world.GetAttribute("tow3d:handle_distance").GetTypeName() == "double[]"
    data = stage.GetRootLayer().customLayerData
    assert data["tow3d:frames"] == 4 and data["tow3d:scalars"]["max distance"] == "max_distance"
    assert UsdGeom.Points(stage.GetPrimAtPath("/World/Handles")).GetPointsAttr().GetTimeSamples() == [0, 1, 2, 3]
    # reading at a frame gives that frame (a viewer scrubbing the timeline)
    pts = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Mesh")).GetPointsAttr().Get(2))
    np.testing.assert_array_equal(pts, written[2]["v"])


def test_frame_zero_readable_and_nothing_before(tmp_path):
    path = tmp_path / "t.usdc"
    w = TimelineWriter(path)
    assert not path.exists() and os.listdir(tmp_path) == []  # nothing written before the first frame
    v, f = frame_data(0)
    w.write_frame(0, v, f)
    tl = read_timeline(path)  # while the writer is still open
    assert tl.frames == [0] and tl.frame(0).colors is None and tl.frame(0).handles is None
    np.testing.assert_array_equal(tl.frame(0).verts, v)
    v1, f1 = frame_data(1)
    w.write_frame(1, v1, f1, handles=np.zeros((2, 3)))
    assert read_timeline(path).frames == [0, 1]
    np.testing.assert_array_equal(tl.frame(0).verts, v)  # a reader opened earlier still reads its frames
    w.close()
    assert sorted(os.listdir(tmp_path)) == ["t.usdc"]  # the journal is gone after close
    tl = read_timeline(path)
    assert tl.frame(0).handles is None and tl.frame(1).handles.shape == (2, 3)  # added late: none before


def test_frame_order_enforced(tmp_path):
    path = tmp_path / "o.usdc"
    v, f = frame_data(0)
    with TimelineWriter(path) as w:
        with pytest.raises(ValueError, match=r"^the first frame must be 0, got 1$"):
            w.write_frame(1, v, f)
        assert not path.exists()
        w.write_frame(0, v, f)
        with pytest.raises(ValueError, match=r"^frames must be written in increasing order: frame 0 after frame 0$"):
            w.write_frame(0, v, f)
        w.write_frame(5, v, f)  # gaps are allowed
        with pytest.raises(ValueError, match=r"^frames must be written in increasing order: frame 3 after frame 5$"):
            w.write_frame(3, v, f)
        with pytest.raises(TypeError):
            w.write_frame(6.0, v, f)
        # bad inputs are refused before anything is written
        with pytest.raises(ValueError, match=r"faces index outside verts"):
            w.write_frame(6, v, f + len(v))
        with pytest.raises(ValueError, match=r"verts must have shape \(n, 3\), got \(3,\)"):
            w.write_frame(6, v[0], f)
        with pytest.raises(ValueError, match=r"colors must have shape"):
            w.write_frame(6, v, f, v[:2])
        with pytest.raises(ValueError, match=r"verts contains non-finite values"):
            w.write_frame(6, v * np.nan, f)
        with pytest.raises(ValueError, match=r"array 'x' must be a 1-D array"):
            w.write_frame(6, v, f, arrays={"x": np.zeros((2, 2))})
    assert read_timeline(path).frames == [0, 5]
    with pytest.raises(ValueError, match=r"TimelineWriter for .*o.usdc is closed"):
        w.write_frame(7, v, f)


def test_config_metadata_round_trip(tmp_path):
    config = {"lr": 0.01, "steps": 200, "shape": (1, 2, 3), "names": ("a", "b"), "flags": [True, False],
              "nested": {"deep": {"x": [0.5, 1.5], "grid": [[1, 2], [3, 4]], "none": None}, "mixed": [1, "a", 2.5]},
              "empty": [], "big": 2 ** 40, "ints_as_float": [1.0, 2.0], "np": np.float32(0.25), "arr": np.arange(3),
              "path": Path("/x/y"), "on": True}
    meta = {"category": "chair", "seed": 7, "git": None}
    path = tmp_path / "c.usdc"
    v, f = frame_data(0)
    with TimelineWriter(path, config=config, metadata=meta, up_axis="z", meters_per_unit=0.01) as w:
        w.write_frame(0, v, f)
    tl = read_timeline(path)
    assert tl.config == {"lr": 0.01, "steps": 200, "shape": [1, 2, 3], "names": ["a", "b"], "flags": [True, False],
                         "nested": {"deep": {"x": [0.5, 1.5], "grid": [[1, 2], [3, 4]], "none": None},
                                    "mixed": [1, "a", 2.5]},
                         "empty": [], "big": 2 ** 40, "ints_as_float": [1.0, 2.0], "np": 0.25, "arr": [0, 1, 2],
                         "path": "/x/y", "on": True}
    assert isinstance(tl.config["steps"], int) and isinstance(tl.config["ints_as_float"][0], float)
    assert tl.metadata == meta and tl.up_axis == "Z" and tl.meters_per_unit == 0.01
    with pytest.raises(ValueError, match="config is not JSON-serialisable"):
        TimelineWriter(tmp_path / "x.usdc", config={"f": object()})
    with pytest.raises(ValueError, match="up_axis must be 'Y' or 'Z'"):
        TimelineWriter(tmp_path / "x.usdc", up_axis="X")


def test_validators_pass(tmp_path):
    from pxr import Usd, UsdValidation

    path = tmp_path / "v.usdc"
    write_edit(path, n=3, config={"a": 1})
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) >= 20
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(path)))
    assert [(e.GetName(), e.GetMessage()) for e in errors] == []
    # the same validators do flag a stage without defaultPrim and metersPerUnit
    bare = Usd.Stage.CreateInMemory()
    bare.DefinePrim("/World", "Xform")
    assert {e.GetName() for e in UsdValidation.ValidationContext(validators).Validate(bare)}


def test_usda_and_usd_extensions(tmp_path):
    for name in ("t.usda", "t.usd"):
        path = tmp_path / name
        write_edit(path, n=3)
        tl = read_timeline(path)
        assert tl.frames == [0, 1, 2]
        np.testing.assert_array_equal(tl.frame(2).verts, frame_data(2)[0])
    assert (tmp_path / "t.usda").read_text().startswith("#usda")
    assert (tmp_path / "t.usd").read_bytes()[:8] == b"PXR-USDC"


def test_incremental_save_only_rewrites_the_tail(tmp_path):
    """The journal relies on this: a crate save in place keeps every byte before the first structural section and
    rewrites only the header and the tail (checked here so a USD upgrade that changes it fails loudly)."""
    path = tmp_path / "inc.usdc"
    with TimelineWriter(path) as w:
        v, f = frame_data(0)
        w.write_frame(0, v, f)
        for i in range(1, 4):
            before = path.read_bytes()
            with open(path, "rb") as fh:
                _, start, _ = tlm._crate_tail_start(fh)
            ino = path.stat().st_ino
            v, f = frame_data(i)
            w.write_frame(i, v, f, scalars={"i": i})
            after = path.read_bytes()
            assert path.stat().st_ino == ino  # in place, not a rewrite
            assert len(after) > len(before) and after[tlm._BOOT:start] == before[tlm._BOOT:start]
            assert journal_path(path).read_bytes()[:8] == b"\0" * 8  # idle between frames


# --------------------------------------------------------------------------------------------------------------
# crash safety: real SIGKILLs of a writing process


CHILD_LOOP = FRAME_SRC + """
import sys
from tow3d_warp.timeline import TimelineWriter
with TimelineWriter(sys.argv[1]) as w:
    for i in range(100000):
        v, f = frame_data(i)
        w.write_frame(i, v, f, scalars={"i": float(i)})
        print(i, flush=True)
"""

CHILD_DIES_IN_SAVE = FRAME_SRC + """
import os, signal, sys
from tow3d_warp import timeline
K = int(sys.argv[2])
end = timeline.TimelineWriter._journal_end
def dying_end(self):  # frame K's save has finished, its journal is still marked in progress: die right here
    if len(self.frames) == K:
        os.kill(os.getpid(), signal.SIGKILL)
    end(self)
timeline.TimelineWriter._journal_end = dying_end
with timeline.TimelineWriter(sys.argv[1]) as w:
    for i in range(K + 1):
        v, f = frame_data(i)
        w.write_frame(i, v, f, scalars={"i": float(i)})
"""


def _spawn(src, *args):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(src), *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _check_frames(tl, n):
    assert len(tl.frames) >= n and tl.frames == list(range(len(tl.frames)))
    for i in tl.frames:
        fd = tl.frame(i)
        v, f = frame_data(i)
        np.testing.assert_array_equal(fd.verts, v)
        np.testing.assert_array_equal(fd.faces, f)
        assert fd.scalars == {"i": float(i)}


def _plain_open(path):
    from pxr import Sdf, Usd

    return Usd.Stage.Open(Sdf.Layer.OpenAsAnonymous(str(path)))


def test_sigkill_leaves_readable_timeline(tmp_path):
    loop_path, die_path, k = tmp_path / "loop.usdc", tmp_path / "die.usdc", 4
    loop = _spawn(CHILD_LOOP, loop_path)  # both children start at once: their imports overlap
    die = _spawn(CHILD_DIES_IN_SAVE, die_path, k)
    try:
        # 1. a writer killed from outside at an arbitrary moment after it reported N finished frames
        n = -1
        for line in loop.stdout:
            n = int(line)
            if n >= 6:
                break
        os.kill(loop.pid, signal.SIGKILL)
        loop.wait(30)
        assert n >= 6, loop.stderr.read()
        _check_frames(read_timeline(loop_path), n + 1)
        _plain_open(loop_path)
        assert not journal_path(loop_path).exists()  # its writer is gone: the reader removed the journal

        # 2. a writer killed inside a save (deterministically: after frame k's save, before its journal is idle)
        assert die.wait(60) == -signal.SIGKILL, die.stderr.read()
    finally:
        for p in (loop, die):
            if p.poll() is None:
                p.kill()
                p.wait()
    fd = os.open(journal_path(die_path), os.O_RDONLY)
    rec = tlm._read_record(fd)
    os.close(fd)
    assert rec[0] == "valid"
    _, _, old_size, start, boot, _ = rec
    # the states a kill inside the save can leave: (a) everything written but the journal; (b) all the new data
    # but the old header; (c) the old header and only part of the new data
    variants = {"a": die_path.read_bytes()}
    variants["b"] = boot + variants["a"][len(boot):]
    variants["c"] = variants["b"][:start + 1000]
    journal = journal_path(die_path).read_bytes()
    for name, data in variants.items():
        path = tmp_path / f"die_{name}.usdc"
        path.write_bytes(data)
        journal_path(path).write_bytes(journal)
        if name in "bc":
            with pytest.raises(Exception):  # what usdview would see before the repair
                _plain_open(path)
        tl = read_timeline(path)
        assert tl.repaired and tl.frames == list(range(k))  # frame k never finished: rolled back
        _check_frames(tl, k)
        assert path.stat().st_size == old_size and not journal_path(path).exists()
        _plain_open(path)  # a valid stage again, for any USD tool
        assert not read_timeline(path).repaired


# --------------------------------------------------------------------------------------------------------------
# error paths


def test_writer_path_errors(tmp_path, monkeypatch):
    with pytest.raises(ExportError, match=r"^.*t\.obj: unknown output extension '\.obj'; expected one of \.usdc, "
                                          r"\.usd, \.usda$"):
        TimelineWriter(tmp_path / "t.obj")
    with pytest.raises(ExportError, match=r"folder '.*nope' does not exist$"):
        TimelineWriter(tmp_path / "nope" / "t.usdc")
    with pytest.raises(ExportError, match=r"is a folder$"):
        (tmp_path / "d.usdc").mkdir()
        TimelineWriter(tmp_path / "d.usdc")
    from tow3d_warp import export

    monkeypatch.setattr(export.os, "access", lambda *a: False)  # an unwritable folder (the tests may run as root)
    with pytest.raises(ExportError, match=r"folder '.*' is not writable$"):
        TimelineWriter(tmp_path / "t.usdc")
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["d.usdc"]


def test_read_errors(tmp_path):
    missing = tmp_path / "missing.usdc"
    with pytest.raises(TimelineError, match=f"^{missing}: no such file$"):
        read_timeline(missing)
    plain = tmp_path / "plain.usdc"
    v, f = frame_data(0)
    write_usd(plain, v, f)
    with pytest.raises(TimelineError, match=rf"^{plain}: not a tow3d timeline \(no tow3d:frames in its "
                                            r"customLayerData or no /World/Mesh\)$"):
        read_timeline(plain)
    junk = tmp_path / "junk.usdc"
    junk.write_bytes(b"not a stage at all")
    with pytest.raises(TimelineError, match=rf"^{junk}: not a readable USD stage"):
        read_timeline(junk)
    with pytest.raises(TimelineError, match=r"is a folder, not a timeline$"):
        read_timeline(tmp_path)
    assert issubclass(TimelineError, ValueError)


# --------------------------------------------------------------------------------------------------------------
# summary, filmstrip, usd-info


@pytest.fixture(scope="module")
def edit(tmp_path_factory):
    path = tmp_path_factory.mktemp("edit") / "edit.usdc"
    write_edit(path, n=4, config={"lr": 0.01, "model": {"category": "chair"}}, metadata={"seed": 3})
    return path


def test_timeline_info(edit):
    text = timeline_info(edit)
    assert f"tow3d timeline {edit}" in text
    assert "frames:     4 (time codes 0..3), 12 fps, duration 0.33 s" in text
    lo, hi = min(len(frame_data(i)[0]) for i in range(4)), max(len(frame_data(i)[0]) for i in range(4))
    assert f"mesh:       {lo}..{hi} vertices" in text
    assert "handles:    3 (frames with any: 4)" in text and "targets:    0..3 (frames with any: 3)" in text
    assert "loss/total    1 -> 0.25  (4 frames)" in text
    assert "final max handle distance: 0.0866" in text  # |(0.05, 0.05, 0.05)|
    assert "config:     lr=0.01, model.category=chair" in text and "metadata:   seed=3" in text


def _decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def test_filmstrip(edit, tmp_path):
    out = tmp_path / "strip.png"
    assert render_filmstrip(edit, out, frames=[0, 3], resolution=48) == out
    img = _decode_png(out.read_bytes())
    assert img.shape == (48 + 8, 2 * 48 + 3 * 4, 3)
    tile = img[4:52, 4:52].astype(int)
    assert tile.std() > 10  # not blank: a shaded mesh on the background
    blue = (tile[..., 2] > 180) & (tile[..., 0] < 80)
    red = (tile[..., 0] > 180) & (tile[..., 2] < 80)
    assert blue.sum() >= 3 and red.sum() >= 3  # handle and target dots
    assert tlm._default_frames(list(range(100))) == [0, 20, 40, 59, 79, 99]
    # the dots use render_preview's camera: mesh vertices pulled slightly inwards all project onto mesh pixels
    import torch

    from tow3d_warp.export import render_preview
    from tow3d_warp.ops import orbit_cameras

    cam = tlm._preview_camera()
    v, f = frame_data(0)
    shot = render_preview(torch.from_numpy(v), torch.from_numpy(f), torch.full((len(v), 3), 0.5), 64, **cam)
    import inspect

    bg = torch.tensor(inspect.signature(render_preview).parameters["background"].default)
    on_mesh = (shot - bg).abs().sum(-1) > 0.02
    mvp = orbit_cameras(1, radius=cam["radius"], elevation_deg=cam["elevation_deg"],
                        azimuth_offset_deg=cam["azimuth_deg"])[0][0]
    px, py, ok = tlm._project(v * 0.9, mvp, 64, 64)
    assert ok.all() and on_mesh[py.round().long(), px.round().long()].all()
    with pytest.raises(TimelineError, match=r"frames not in .*edit.usdc: 7, 9 \(it has 4 frames, 0..3\)"):
        render_filmstrip(edit, out, frames=[0, 7, 9], resolution=48)
    with pytest.raises(ExportError, match="unknown output extension"):
        render_filmstrip(edit, tmp_path / "strip.jpg")


def test_usd_info_main(edit, tmp_path, capsys):
    assert usd_info_main([str(edit)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"tow3d timeline {edit}\n") and "scalars (first -> last frame written):" in out

    missing = tmp_path / "none.usdc"
    assert usd_info_main([str(missing)]) == 1
    assert capsys.readouterr().err == f"tow3d usd-info: error: {missing}: no such file\n"

    assert usd_info_main([str(edit), "--frames", "0,x"]) == 2
    assert capsys.readouterr().err == ("tow3d usd-info: error: --frames: 'x' is not a frame number "
                                       "(expected e.g. 0,10,20)\n")
    assert usd_info_main([str(edit), "--frames", "0,5,12"]) == 1
    assert capsys.readouterr().err == (f"tow3d usd-info: error: frames not in {edit}: 5, 12 "
                                       "(it has 4 frames, 0..3)\n")
    assert usd_info_main([str(edit), "--resolution", "4"]) == 2
    assert capsys.readouterr().err == "tow3d usd-info: error: --resolution must lie in [16, 2048], got 4\n"
    assert usd_info_main([]) == 2
    assert capsys.readouterr().err.startswith("tow3d usd-info: error: the following arguments are required: STAGE")
    assert usd_info_main([str(edit), "--filmstrip", str(tmp_path / "x.gif")]) == 1
    assert "unknown output extension '.gif'" in capsys.readouterr().err
    assert usd_info_main(["--help"]) == 0
    assert "--filmstrip" in capsys.readouterr().out

    out_png = tmp_path / "f.png"
    assert usd_info_main([str(edit), "--filmstrip", str(out_png), "--frames", "1,3", "--resolution", "32"]) == 0
    out = capsys.readouterr().out
    assert "  frame 1: " in out and f"filmstrip: {out_png} (76x40, frames 1, 3)" in out
    assert _decode_png(out_png.read_bytes()).shape == (40, 76, 3)
