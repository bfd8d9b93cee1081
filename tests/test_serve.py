"""`tow3d serve`: the browser editor.

Fast tests drive :class:`EditorServer` without a browser, over a stand-in engine (``FakeSession``: the EditSession
API on a small sphere, with controllable speed and an injectable failing step): commands, throttling, exports,
refusal of a second Run, a failed step keeping the last good state, a client disconnecting mid-run, the CLI.
The click-ray intersection is checked against trimesh's ray caster.

The browser test (marked ``browser``) serves the shipped chair in-process and drives Debian's Chromium headless
through playwright (``/usr/bin/chromium``; never ``playwright install``): the canvas renders, a click on the mesh
adds a handle at the surface point under the cursor, dragging the target gizmo and pressing Run moves the handle
toward it, a second Run is refused in the page, Undo restores the original vertices, Export downloads a mesh that
trimesh loads, and no request leaves 127.0.0.1. It skips only when /usr/bin/chromium is missing
(``scripts/install-system-deps.sh`` installs it; ``make test`` runs that).
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import shutil
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from tow3d_warp import serve as serve_mod
from tow3d_warp.edit import EditConfig, IterationState, KeepRegion, SnapResult, config_for_method
from tow3d_warp.generator import GeneratedMesh
from tow3d_warp.geometry import closest_points_on_mesh
from tow3d_warp.serve import EditorServer, Throttle, is_loopback, ray_mesh_intersect, ray_sphere_intersect
from tow3d_warp.timeline import read_timeline

CHROMIUM = Path("/usr/bin/chromium")
STAMP = re.compile(r"^(?P<name>[a-z]+)(?P<seed>\d+)_\d{8}-\d{6}(-\d+)?\.(?P<ext>\w+)$")


# --------------------------------------------------------------------------------------------------------------
# a stand-in engine with EditSession's API


class FakeSession:
    """EditSession's interface on a sphere of radius 0.3: each iteration moves the vertices within 0.1 of each
    handle (and the handle) ``step`` toward its target. ``delay`` seconds per iteration; ``fail_at``: the step of
    that iteration raises FloatingPointError (the session keeps the last good state, as EditSession does)."""

    delay = 0.0
    fail_at: int | None = None
    step = 0.01
    jacobian_delay: float | None = None  # a run with the metric: seconds of "Jacobian" after its first state

    def __init__(self, model=None, seed=0):
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
        self._v = torch.tensor(sphere.vertices, dtype=torch.float32)
        self._f = torch.tensor(sphere.faces, dtype=torch.int64)
        self._rgb = torch.zeros_like(self._v) + torch.tensor([0.2, -0.2, -0.5]) + 0.0 * seed
        self._undo: list[torch.Tensor] = []
        self._drag = None
        self._stop = False
        self.seed = seed
        self.runs = 0

    def bounds(self):
        return torch.full((3,), -0.5), torch.full((3,), 0.5)

    @property
    def mesh(self):
        return GeneratedMesh(self._v.clone(), self._f.clone(), self._rgb.clone())

    @property
    def handles(self):
        return None if self._drag is None else self._drag["handles"].clone()

    @property
    def targets(self):
        return None if self._drag is None else self._drag["targets"].clone()

    @property
    def can_undo(self):
        return bool(self._undo)

    def set_drag(self, handles, targets, *, snap_tolerance=None):
        h = torch.as_tensor(np.asarray(handles), dtype=torch.float32).reshape(-1, 3)
        t = torch.as_tensor(np.asarray(targets), dtype=torch.float32).reshape(-1, 3)
        snapped, dist, _ = closest_points_on_mesh(h, self._v, self._f)
        self._undo.append(self._v.clone())
        self._drag = {"handles": snapped.clone(), "targets": t, "iterations": 0}
        return SnapResult(h, snapped, dist)

    def stop(self):
        self._stop = True

    def metric_takes_jacobian(self, config):
        return self.jacobian_delay is not None

    def run_config(self, config):
        return config

    def commit(self):
        self._drag = None

    def undo(self):
        if not self._undo:
            return False
        self._v = self._undo.pop()
        self._drag = None
        return True

    def _state(self, reason=None):
        d = self._drag
        dist = (d["handles"] - d["targets"]).norm(dim=1)
        losses = {"motion": float(dist.sum()), "keep": 0.0, "structure": 0.0, "semantic": 0.0,
                  "total": float(dist.sum())}
        return IterationState(d["iterations"], d["handles"].clone(), d["targets"].clone(), dist, losses, self.mesh,
                              d["handles"].clone(), time.perf_counter() - self._t0, reason)

    def run(self, config=None):
        config = config or EditConfig()
        self.runs += 1
        self._stop = False
        self._t0 = time.perf_counter()
        yield self._state()
        time.sleep(self.jacobian_delay or 0.0)
        for it in range(1, config.max_iters + 1):
            time.sleep(self.delay)
            d = self._drag
            if self.fail_at is not None and d["iterations"] + 1 == self.fail_at:
                raise FloatingPointError(f"the edit diverged at iteration {self.fail_at} (losses nan)")
            move = d["targets"] - d["handles"]
            move = move / move.norm(dim=1, keepdim=True).clamp_min(1e-12) * move.norm(dim=1,
                                                                                 keepdim=True).clamp_max(self.step)
            for h, m in zip(d["handles"], move):
                near = (self._v - h).norm(dim=1) < 0.1
                self._v[near] += m
            d["handles"] = d["handles"] + move
            d["iterations"] += 1
            st = self._state()
            reason = ("reached" if st.max_distance <= config.stop_distance else "stopped" if self._stop
                      else "max_iters" if it >= config.max_iters else None)
            if reason is not None:
                yield dataclasses.replace(st, stop_reason=reason)
                return
            yield st


def _fake_server(tmp_path, **kw) -> EditorServer:
    kw.setdefault("config", config_for_method("drag3d", max_iters=5))
    kw.setdefault("categories", ())
    return EditorServer(object(), 0, name="ball", port=0, out_dir=tmp_path / "usd_out",
                        session_factory=FakeSession, **kw)


@pytest.fixture
def fake(tmp_path):
    srv = _fake_server(tmp_path)
    yield srv
    srv.stop()


def _ray_to(point, origin=(0.0, 0.0, 2.0)):
    o = np.asarray(origin, dtype=np.float64)
    return o, np.asarray(point, dtype=np.float64) - o


# --------------------------------------------------------------------------------------------------------------
# geometry and throttling


def test_ray_mesh_intersect_matches_trimesh():
    rng = np.random.default_rng(0)
    meshes = [trimesh.creation.icosphere(subdivisions=3, radius=0.3), trimesh.creation.box((0.4, 0.2, 0.6)),
              trimesh.creation.torus(0.3, 0.1)]
    for mesh in meshes:
        o = rng.normal(size=(60, 3))
        o = o / np.linalg.norm(o, axis=1, keepdims=True) * 1.5
        d = rng.uniform(-0.35, 0.35, size=(60, 3)) - o
        caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
        loc, ray, _ = caster.intersects_location(o, d, multiple_hits=True)
        n_hit = 0
        for r in range(len(o)):
            hit = ray_mesh_intersect(o[r], d[r], mesh.vertices, mesh.faces)
            mine = loc[ray == r]
            if len(mine) == 0:
                assert hit is None
                continue
            n_hit += 1
            first = mine[np.argmin(np.linalg.norm(mine - o[r], axis=1))]
            assert hit is not None
            np.testing.assert_allclose(hit.point, first, atol=1e-7)
            assert hit.t == pytest.approx(np.linalg.norm(first - o[r]), abs=1e-7)
            assert hit.normal @ d[r] < 0  # turned toward the viewer
        assert n_hit > 20
    # a ray pointing away, and an empty mesh
    assert ray_mesh_intersect((0, 0, 2), (0, 0, 1), meshes[0].vertices, meshes[0].faces) is None
    assert ray_mesh_intersect((0, 0, 2), (0, 0, -1), np.zeros((0, 3)), np.zeros((0, 3), int)) is None
    with pytest.raises(ValueError):
        ray_mesh_intersect((0, 0, 2), (0, 0, 0), meshes[0].vertices, meshes[0].faces)


def test_ray_sphere_intersect():
    centers = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [5.0, 0.0, 0.0]])
    assert ray_sphere_intersect((0, 0, 3), (0, 0, -1), centers, 0.1) == (1, pytest.approx(1.9))
    assert ray_sphere_intersect((0, 0, 3), (0, 0, 1), centers, 0.1) is None
    assert ray_sphere_intersect((0, 0, 0), (1, 0, 0), centers[:1], 0.1) == (0, pytest.approx(0.1))
    assert ray_sphere_intersect((0, 0, 3), (0, 0, -1), np.zeros((0, 3)), 0.1) is None


def test_throttle():
    now = [100.0]
    th = Throttle(10.0, clock=lambda: now[0])
    assert th.ready() and th.wait_time() == 0.0
    th.mark()
    assert not th.ready() and th.wait_time() == pytest.approx(0.1)
    now[0] += 0.06
    assert th.wait_time() == pytest.approx(0.04)
    now[0] += 0.05
    assert th.ready()
    with pytest.raises(ValueError):
        Throttle(0)


def test_is_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("127.1.2.3") and is_loopback("::1")
    assert is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("example.org")


# --------------------------------------------------------------------------------------------------------------
# commands (no browser)


def test_click_adds_selects_and_removes_handles(fake):
    v, f, c = fake.mesh_arrays()
    assert c.min() >= 0 and c.max() <= 1
    assert fake.click(*_ray_to((0.0, 0.0, 0.0))) == "added"
    h = fake.handles
    assert h.shape == (1, 3)
    _, dist, _ = closest_points_on_mesh(torch.tensor(h, dtype=torch.float32), torch.tensor(v), torch.tensor(f))
    assert float(dist[0]) < 1e-6  # a surface point
    assert h[0, 2] == pytest.approx(0.3, abs=0.01)  # the front of the sphere, as seen from +z
    t = fake.targets[0]
    assert np.linalg.norm(t - h[0]) == pytest.approx(serve_mod.TARGET_OFFSET, rel=1e-6)
    assert t[2] > h[0, 2]  # the target starts off the surface, toward the viewer
    assert fake.click(*_ray_to((0.15, 0.1, 0.0))) == "added"
    assert len(fake.handles) == 2 and fake.selected == 1
    # a click on the first handle's sphere selects it instead of adding one
    assert fake.click(*_ray_to(h[0])) == "selected"
    assert fake.selected == 0 and len(fake.handles) == 2
    assert fake.click((0, 0, 2), (0, 1, 0)) == "missed"
    assert "no surface" in fake.last_message
    # targets are clamped into the generator's volume
    fake.set_target(0, (0.1, 0.2, 3.0))
    assert fake.targets[0, 2] < 0.5 and fake.targets[0, :2] == pytest.approx([0.1, 0.2])
    assert fake.remove_handle() and len(fake.handles) == 1
    fake.clear_handles()
    assert len(fake.handles) == 0 and fake.selected is None
    assert not fake.remove_handle()


def test_run_undo_reset(fake):
    v0 = fake.mesh_vertices()
    np.testing.assert_array_equal(v0, fake.initial_vertices)
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    h0 = fake.handles.copy()
    fake.set_target(0, h0[0] + [0.0, 0.04, 0.0])
    assert fake.request_run()
    assert fake.wait_idle(10)
    d = [e["distances"][0] for e in fake.history]
    assert d[0] == pytest.approx(0.04, abs=1e-5) and len(d) == 5 and d[-1] < d[0] - 0.03  # 4 steps of 0.01
    assert fake.handles[0, 1] > h0[0, 1] + 0.03  # the handles follow the tracked positions
    assert not np.array_equal(fake.mesh_vertices(), v0)
    assert "reached" in fake.last_message or "iterations" in fake.last_message
    # Run again with the same handles continues the same drag (one undo level); a moved target starts a new one
    assert fake.request_run(config_for_method("drag3d", max_iters=1)) and fake.wait_idle(10)
    assert fake._session.runs == 2 and len(fake._session._undo) == 1
    fake.set_target(0, fake.handles[0] + [0.02, 0.0, 0.0])
    v_mid = fake.mesh_vertices()
    assert fake.request_run(config_for_method("drag3d", max_iters=1)) and fake.wait_idle(10)
    assert len(fake._session._undo) == 2
    # Undo: back to before the last drag (mesh and handles)
    assert fake.request_undo() and fake.wait_idle(10)
    np.testing.assert_array_equal(fake.mesh_vertices(), v_mid)
    assert fake.request_undo() and fake.wait_idle(10)
    np.testing.assert_array_equal(fake.mesh_vertices(), v0)
    np.testing.assert_allclose(fake.handles, h0, atol=1e-6)
    assert fake.request_undo() and fake.wait_idle(10)
    assert fake.last_message == "nothing to undo"
    # Reset: the generated shape, no handles
    fake.request_run() and fake.wait_idle(10)
    assert fake.request_reset() and fake.wait_idle(10)
    np.testing.assert_array_equal(fake.mesh_vertices(), v0)
    assert len(fake.handles) == 0 and not fake.can_undo
    # Run without handles says so
    assert fake.request_run() and fake.wait_idle(10)
    assert "add a handle" in fake.last_message


@pytest.mark.parametrize("says", [True, False])
def test_its_counts_after_the_metrics_jacobian(tmp_path, monkeypatch, says):
    """Where the run takes the far-field metric's Jacobian between its first state and its first step (0.6 s here,
    then 0.01 s an iteration), the editor's it/s counts from the state after it and says it is taken; a session that
    does not say so gets its set-up counted (the control)."""
    monkeypatch.setattr(FakeSession, "delay", 0.01)
    monkeypatch.setattr(FakeSession, "jacobian_delay", 0.6)
    if not says:
        monkeypatch.setattr(FakeSession, "metric_takes_jacobian", lambda self, config: False)
    srv = _fake_server(tmp_path, config=config_for_method("drag3d", max_iters=6))
    try:
        srv.click(*_ray_to((0.0, 0.0, 0.0)))
        srv.set_target(0, srv.handles[0] + [0.0, 0.2, 0.0])
        messages = []
        monkeypatch.setattr(srv, "_message", lambda text, *a, **k: messages.append(text))
        assert srv.request_run() and srv.wait_idle(20)
        # with the Jacobian said, the count starts again at iteration 1 (no iteration counted there yet); without,
        # iteration 1 already counts one, over the Jacobian's 0.6 s and more
        first = srv.history[1]["it_s"]
        assert (first == 0.0) if says else (0 < first < 1 / 0.6), first
        its = srv.history[-1]["it_s"]
        assert (its > 9.1) if says else (0 < its < 9.1), its  # 5 iterations in 0.05 s and the frames', or 6 in 0.66 s
        assert any("takes its Jacobian" in m for m in messages) == says
    finally:
        srv.stop()


def test_second_run_is_refused_and_stop_works(fake, monkeypatch):
    monkeypatch.setattr(FakeSession, "delay", 0.05)
    monkeypatch.setattr(FakeSession, "step", 0.0001)
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    assert fake.request_run(config_for_method("drag3d", max_iters=400))
    assert fake.running
    assert not fake.request_run()
    # the worker's own "running ..." line may land after the refusal: look in the message log
    assert any("already running" in text and "ignored" in text for _, text in fake.messages)
    # nothing else while it runs
    assert not fake.request_undo() and not fake.request_reset() and not fake.request_new_shape(seed=4)
    assert fake.click(*_ray_to((0.1, 0.1, 0.0))) == "refused" and len(fake.handles) == 1
    with pytest.raises(RuntimeError):
        fake.set_target(0, (0.0, 0.0, 0.45))
    time.sleep(0.3)
    fake.request_stop()
    assert fake.wait_idle(10)
    assert 1 <= fake.history[-1]["iteration"] < 400
    assert fake.last_message.startswith("stopped at iteration")
    assert fake._session.runs == 1


def test_stop_before_the_first_iteration(fake, monkeypatch):
    """EditSession.run clears its stop flag when it starts: a Stop pressed while the drag is set up still counts."""
    monkeypatch.setattr(FakeSession, "step", 0.0001)
    slow_set_drag = FakeSession.set_drag

    def set_drag(self, *a, **k):
        time.sleep(0.3)
        return slow_set_drag(self, *a, **k)

    monkeypatch.setattr(FakeSession, "set_drag", set_drag)
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    assert fake.request_run(config_for_method("drag3d", max_iters=1000))
    fake.request_stop()
    assert fake.wait_idle(10)
    assert fake.history[-1]["iteration"] == 1 and fake.last_message == "stopped at iteration 1 (distances 0.0499)"


def test_failed_step_keeps_last_good_state(fake, monkeypatch):
    monkeypatch.setattr(FakeSession, "fail_at", 3)
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    assert fake.request_run(config_for_method("drag3d", max_iters=10))
    assert fake.wait_idle(10)
    assert fake.last_error is not None and "diverged at iteration 3" in fake.last_error
    assert "kept the last good state (iteration 2)" in fake.last_error
    assert fake.history[-1]["iteration"] == 2
    # the page shows the session's (last good) shape and the tracked handles of iteration 2
    np.testing.assert_array_equal(fake.mesh_vertices(), fake._session.mesh.verts.numpy())
    np.testing.assert_allclose(fake.handles, fake._session.handles.numpy(), atol=1e-6)
    assert fake.busy is None
    # an exception that is not an engine error does not kill the worker either
    monkeypatch.setattr(FakeSession, "fail_at", None)
    monkeypatch.setattr(FakeSession, "set_drag", lambda *a, **k: 1 / 0)
    fake.set_target(0, fake.targets[0] + 0.01)
    assert fake.request_run() and fake.wait_idle(10)
    assert "ZeroDivisionError" in fake.last_error
    assert fake.request_undo() and fake.wait_idle(10)
    np.testing.assert_array_equal(fake.mesh_vertices(), fake.initial_vertices)


def test_pushes_are_throttled_and_the_last_state_is_shown(tmp_path):
    srv = _fake_server(tmp_path, max_rate=10.0, timeline=False)
    try:
        FakeSession.step = 0.0001
        srv.click(*_ray_to((0.0, 0.0, 0.0)))
        pushes0 = srv.push_count
        t0 = time.monotonic()
        assert srv.request_run(config_for_method("drag3d", max_iters=300, stop_distance=0.0))
        assert srv.wait_idle(30)
        time.sleep(0.25)  # the last push is at most one interval late
        wall = time.monotonic() - t0
        pushes = srv.push_count - pushes0
        assert srv.history[-1]["iteration"] == 300
        assert 1 <= pushes <= wall * 10 + 2, (pushes, wall)
        np.testing.assert_array_equal(srv.last_pushed.verts, srv.mesh_vertices())
        np.testing.assert_allclose(srv.last_pushed.tracked, srv.handles)
    finally:
        FakeSession.step = 0.01
        srv.stop()


def test_config_from_settings(fake):
    cfg = fake.current_config()
    assert cfg.method == "drag3d" and cfg.max_iters == 5
    fake.set_config(method="tow3d", max_iters=7.0, lr=0.01, n_views=2)
    fake.set_keep_region(KeepRegion.sphere((0, -0.2, 0), 0.1))
    cfg = fake.current_config()
    assert cfg.method == "tow3d" and cfg.structure and cfg.semantic
    assert cfg.max_iters == 7 and isinstance(cfg.max_iters, int) and cfg.lr == 0.01 and cfg.n_views == 2
    assert cfg.keep.kind == "sphere" and cfg.hold_weight == EditConfig().hold_weight > 0  # the hold on by default
    fake.set_config(hold_weight=0.0)  # the page's "Far-field hold" field, 0: off
    assert fake.current_config().hold_weight == 0.0
    assert cfg.far_metric == EditConfig().far_metric == 0.3  # the far-field metric, on by default
    fake.set_config(far_metric=0.0)  # the page's "Far-field metric" field, 0: off
    assert fake.current_config().far_metric == 0.0
    fake.set_config(far_metric=0.2, far_metric_empty=0.05)  # and its "Metric: empty space" field
    assert fake.current_config().far_metric_empty == 0.05 and fake.current_config().far_metric == 0.2
    fake.set_config(lr=-1.0)
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    assert not fake.request_run()
    assert "invalid settings" in fake.last_error and "lr" in fake.last_error


def test_exports_are_timestamped_files_under_out_dir(fake):
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    fake.request_run(config_for_method("drag3d", max_iters=3))
    assert fake.wait_idle(10)
    out = fake.out_dir
    paths = [fake.export_mesh(fmt) for fmt in ("obj", "glb", "ply")] + [fake.export_mesh("obj")]
    v, f, _ = fake.mesh_arrays()
    for p in paths:
        assert p.parent == out and p.is_file()
        m = STAMP.match(p.name)
        assert m and m["name"] == "ball" and m["seed"] == "0", p.name
        loaded = trimesh.load(p, force="mesh", process=False)
        assert len(loaded.faces) == len(f)
        np.testing.assert_allclose(np.sort(loaded.vertices, 0), np.sort(v, 0), atol=1e-5)
    assert len({p.name for p in paths}) == 4  # two OBJ exports in the same second get distinct names
    with pytest.raises(ValueError, match="unknown mesh format"):
        fake.export_mesh("../../etc/passwd")
    # the session's timeline: frame 0 (the generated shape) + the run's 4 states
    tp = fake.export_timeline()
    assert tp.parent == out and STAMP.match(tp.name) and tp.suffix == ".usdc"
    tl = read_timeline(tp)
    assert tl.frames == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(tl.frame(4).verts, v, atol=1e-6)
    np.testing.assert_allclose(tl.frame(0).verts, fake.initial_vertices, atol=1e-6)
    fake.request_undo()
    assert fake.wait_idle(10)
    assert read_timeline(fake.export_timeline()).frames == [0, 1, 2, 3, 4, 5]
    assert sorted(p.name for p in out.iterdir()) == sorted(q.name for q in out.iterdir() if not
                                                          q.name.startswith("."))  # no temporary files left


def test_new_shape(fake):
    fake.click(*_ray_to((0.0, 0.0, 0.0)))
    assert fake.request_new_shape(seed=5) and fake.wait_idle(10)
    assert fake.seed == 5 and len(fake.handles) == 0
    assert not fake.request_new_shape(seed=-1) and "non-negative" in fake.last_error
    assert not fake.request_new_shape(category="boat") and "unknown category" in fake.last_error


def test_new_category(tmp_path):
    loaded = []

    def loader(category, device):
        loaded.append(category)
        return object()

    srv = _fake_server(tmp_path, categories=("ball", "cube"), model_loader=loader)
    try:
        srv.click(*_ray_to((0.0, 0.0, 0.0)))
        assert srv.request_new_shape(seed=2, category="cube") and srv.wait_idle(10)
        assert loaded == ["cube"] and srv.name == "cube" and srv.seed == 2 and len(srv.handles) == 0
        assert STAMP.match(srv.export_mesh("ply").name)["name"] == "cube"
        assert read_timeline(srv.export_timeline()).frames == [0]  # a new shape starts a new timeline
    finally:
        srv.stop()


def test_client_disconnect_mid_run_does_not_disturb_the_server(tmp_path, monkeypatch):
    """A websocket client (speaking viser's protocol) that goes away mid-run: the run finishes, the server serves."""
    import viser
    from websockets.sync.client import connect

    monkeypatch.setattr(FakeSession, "delay", 0.05)
    monkeypatch.setattr(FakeSession, "step", 0.0001)
    srv = _fake_server(tmp_path)
    try:
        url = srv.start()
        assert url.startswith("http://127.0.0.1:")
        ws_url = url.replace("http", "ws")
        protocol = [f"viser-v{viser.__version__}"]
        ws = connect(ws_url, subprotocols=protocol, open_timeout=10)
        assert ws.recv(timeout=10)  # the scene and the GUI, replayed to the new client
        srv.click(*_ray_to((0.0, 0.0, 0.0)))
        assert srv.request_run(config_for_method("drag3d", max_iters=60))
        _wait(lambda: srv.history and srv.history[-1]["iteration"] >= 3, 10, "three iterations")
        assert ws.recv(timeout=5)  # live updates arrive
        ws.socket.close()  # abrupt: no closing handshake
        assert srv.running
        assert srv.wait_idle(20)
        assert srv.last_error is None and srv.history[-1]["iteration"] == 60
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        with connect(ws_url, subprotocols=protocol, open_timeout=10) as ws2:
            assert ws2.recv(timeout=10)
        # viser's share link (a public tunnel through an outside relay) is disabled
        assert srv._viser.request_share_url() is None and "share links are disabled" in srv.last_message
        assert srv.request_undo() and srv.wait_idle(10)
        np.testing.assert_array_equal(srv.mesh_vertices(), srv.initial_vertices)
    finally:
        srv.stop()


# --------------------------------------------------------------------------------------------------------------
# the command line


def test_serve_main(monkeypatch, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        serve_mod.serve_main(["--seed", "x"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        serve_mod.serve_main(["--category", "boat"])
    assert e.value.code == 2
    capsys.readouterr()

    made = {}

    class StubServer:
        def __init__(self, model, seed, **kw):
            made.update(kw, seed=seed, model=model)
            self.port = 8123

        def start(self):
            return "http://127.0.0.1:8123/"

        def stop(self):
            made["stopped"] = True

    from tow3d_warp import models

    monkeypatch.setattr(models, "load_default", lambda category, device=None: f"model:{category}")
    monkeypatch.setattr(serve_mod, "EditorServer", StubServer)

    def interrupt(_):
        raise KeyboardInterrupt

    monkeypatch.setattr(serve_mod.time, "sleep", interrupt)
    assert serve_mod.serve_main(["--seed", "4", "--port", "8123", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "open http://127.0.0.1:8123/" in out.out and "anyone" not in out.err
    assert made["host"] == "127.0.0.1" and made["seed"] == 4 and made["model"] == "model:chair" and made["stopped"]
    assert serve_mod.serve_main(["--host", "0.0.0.0", "--port", "8123", "--category", "table",
                                 "--out-dir", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "anyone who can reach this port can use the editor" in err


# --------------------------------------------------------------------------------------------------------------
# the real thing: the chair in headless Chromium


CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
W, H = 800, 600
TOP = 160  # viser's notification ("software WebGL") covers the top left


def _quat_matrix(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _project(camera, p) -> tuple[float, float]:
    """Pixel of world point p in the client's view (viser cameras: OpenCV axes, vertical fov)."""
    pc = _quat_matrix(camera.wxyz).T @ (np.asarray(p, dtype=np.float64) - camera.position)
    f = (H / 2) / np.tan(camera.fov / 2)
    return W / 2 + f * pc[0] / pc[2], H / 2 + f * pc[1] / pc[2]


def _wait(cond, timeout, what):
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if cond():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"{CHROMIUM} is missing: run `sh scripts/install-system-deps.sh` "
                                                   "(as root: apt-get install -y chromium)")
def test_editor_in_headless_chromium(tmp_path):
    from playwright.sync_api import sync_playwright

    from tow3d_warp.models import load_default

    config = config_for_method("drag3d", max_iters=100, stop_distance=0.0)
    srv = EditorServer(load_default("chair"), 3, port=0, out_dir=tmp_path / "usd_out", config=config)
    requests: list[str] = []
    T0 = time.monotonic()

    def log(what):
        print(f"[{time.monotonic() - T0:6.1f} s] {what}", flush=True)

    try:
        url = srv.start()
        log("server started")
        v0, f0, _ = srv.mesh_arrays()
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True, accept_downloads=True,
                args=CHROMIUM_ARGS, viewport={"width": W, "height": H})
            try:
                def route(r):
                    requests.append(r.request.url)
                    host = r.request.url.split("/")[2] if "://" in r.request.url else ""
                    if host.split(":")[0] in ("127.0.0.1", "") or r.request.url.startswith(("data:", "blob:")):
                        r.continue_()
                    else:
                        r.abort()

                ctx.route("**/*", route)
                ctx.on("request", lambda req: requests.append(req.url))
                page = ctx.pages[0] if ctx.pages else ctx.new_page()
                page.goto(url)
                log("page loaded")
                page.get_by_text("ToW3D editor").wait_for(timeout=30_000)
                _wait(lambda: srv._viser.get_clients() and srv.push_count >= 1, 30, "the client and the mesh")
                client = next(iter(srv._viser.get_clients().values()))
                log("client connected, mesh pushed")

                # ---- the canvas renders the mesh (not blank: shaded, many colours, left of the panel)
                t_shot = time.monotonic()
                while True:
                    shot = page.screenshot(timeout=90_000)
                    img = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(int)
                    scene = img[TOP:H - 40, :int(W * 0.5)]  # below the notifications, left of the panel
                    shaded = scene.mean(2) < 235
                    n_colours = len(np.unique(scene[shaded].reshape(-1, 3), axis=0))
                    if (shaded.mean() > 0.05 and n_colours > 50) or time.monotonic() - t_shot > 60:
                        break
                    time.sleep(0.5)
                (tmp_path / "editor.png").write_bytes(shot)
                assert shaded.mean() > 0.05 and n_colours > 50, \
                    f"the canvas looks blank: {shaded.mean():.3f} shaded, {n_colours} colours"
                log("screenshot")
                t_pick = time.monotonic()

                # ---- a click on the mesh adds a handle at the surface point under the cursor
                cam = client.camera
                rng = np.random.default_rng(0)
                best = None
                for i in rng.permutation(len(v0))[:2000]:
                    x, y = _project(cam, v0[i])
                    if not (40 < x < W * 0.5 - 20 and TOP + 60 < y < H - 40):
                        continue
                    d = v0[i] - cam.position
                    hit = ray_mesh_intersect(cam.position, d, v0, f0)
                    if hit is None or np.linalg.norm(hit.point - v0[i]) > 1e-4:
                        continue  # hidden behind another part
                    score = abs(hit.normal @ d) / np.linalg.norm(d)  # facing the camera: a stable click
                    if best is None or score > best[0]:
                        best = (score, i, x, y)
                    if score > 0.9:
                        break
                assert best is not None, "no visible vertex in the canvas"
                _, i, x, y = best
                log(f"picked a visible vertex in {time.monotonic() - t_pick:.1f} s")
                page.mouse.click(x, y)
                _wait(lambda: len(srv.handles) == 1, 15, "a handle from the click")
                log("handle added")
                o, d, hit = srv.last_click
                assert np.linalg.norm(hit.point - v0[i]) < 0.01  # where the user clicked (pixel rounding)
                loc, _, _ = trimesh.ray.ray_triangle.RayMeshIntersector(trimesh.Trimesh(v0, f0, process=False)) \
                    .intersects_location([o], [d], multiple_hits=True)
                first = loc[np.argmin(np.linalg.norm(loc - o, axis=1))]
                np.testing.assert_allclose(srv.handles[0], first, atol=1e-6)  # the first surface point on the ray
                handle0 = srv.handles[0].copy()

                # ---- drag the target gizmo's up arrow by 0.06
                t0 = srv.targets[0].copy()
                a = _project(cam, t0 + [0.0, 0.08, 0.0])
                b = _project(cam, t0 + [0.0, 0.14, 0.0])
                page.mouse.move(*a)
                page.mouse.down()
                for k in range(1, 5):
                    page.mouse.move(a[0] + (b[0] - a[0]) * k / 4, a[1] + (b[1] - a[1]) * k / 4)
                page.mouse.up()
                _wait(lambda: srv.targets[0][1] > t0[1] + 0.03, 15, "the target to follow the gizmo")
                log("target moved")
                page.screenshot(path=str(tmp_path / "handle.png"), timeout=60_000)
                assert len(srv.handles) == 1  # the drag added no handle
                target = srv.targets[0].copy()
                assert target[1] > t0[1] + 0.03
                np.testing.assert_allclose(target[[0, 2]], t0[[0, 2]], atol=0.01)  # the up arrow moves y alone
                d0 = np.linalg.norm(target - handle0)

                # ---- Run: the handle moves toward the target over the iterations; a second Run is refused; Stop
                run = page.get_by_role("button", name="Run", exact=True)
                run.click()
                _wait(lambda: srv.running, 15, "the run to start")
                log("running")
                run.click()
                page.get_by_text("already running").first.wait_for(timeout=30_000)
                log("refusal shown")
                # a second client that connects and goes away mid-run disturbs nothing
                page2 = ctx.new_page()
                page2.goto(url, wait_until="commit")
                _wait(lambda: len(srv._viser.get_clients()) == 2, 30, "the second client")
                page2.close()
                _wait(lambda: len(srv._viser.get_clients()) == 1, 30, "the second client to leave")
                log("second client came and went")
                _wait(lambda: len(srv.history) >= 3 or not srv.running, 120, "two iterations")
                page.screenshot(path=str(tmp_path / "running.png"), timeout=60_000)  # mid-edit
                keep = os.environ.get("TOW3D_SCREENSHOTS")  # e.g. for the README's picture of the editor
                if keep:
                    Path(keep).mkdir(parents=True, exist_ok=True)
                    for name in ("editor.png", "handle.png", "running.png"):
                        shutil.copy(tmp_path / name, Path(keep) / name)
                page.get_by_role("button", name="Stop", exact=True).click()
                _wait(lambda: srv.busy is None, 120, "the run to stop")
                log(f"run stopped after {srv.history[-1]['iteration']} iterations")
                assert srv.last_error is None
                dist = [e["distances"][0] for e in srv.history]
                assert [e["iteration"] for e in srv.history] == list(range(len(dist))) and len(dist) >= 3
                assert dist[0] == pytest.approx(d0, abs=0.01) and dist[-1] < dist[1] < dist[0], dist
                assert np.linalg.norm(srv.targets[0] - srv.handles[0]) == pytest.approx(dist[-1], abs=1e-5)
                assert srv.last_message.startswith("stopped at iteration")
                page.get_by_text(f"iteration {len(dist) - 1}", exact=False).first.wait_for(timeout=30_000)
                v1, f1, _ = srv.mesh_arrays()
                assert len(v1) != len(v0) or not np.array_equal(v1, v0)  # the mesh followed

                def download(button: str) -> Path:
                    with page.expect_download(timeout=30_000) as dl:
                        page.get_by_role("button", name=button, exact=True).click()
                    path = tmp_path / dl.value.suggested_filename
                    dl.value.save_as(path)
                    assert STAMP.match(path.name), path.name
                    assert (srv.out_dir / path.name).read_bytes() == path.read_bytes()  # also under usd_out/
                    return path

                # ---- Export: a browser download of the edited mesh that trimesh loads
                path = download("Export mesh")
                log("mesh downloaded")
                assert path.suffix == ".obj"
                mesh = trimesh.load(path, force="mesh", process=False)
                assert len(mesh.faces) == len(f1)
                np.testing.assert_allclose(np.sort(mesh.vertices, 0), np.sort(v1, 0), atol=1e-5)

                # ---- Undo restores the original vertices exactly
                page.get_by_role("button", name="Undo", exact=True).click()
                _wait(lambda: srv.last_message and srv.last_message.startswith("undone"), 60, "undo")
                log("undone")
                np.testing.assert_array_equal(srv.mesh_vertices(), v0)
                np.testing.assert_array_equal(srv._session.mesh.verts.numpy(), v0)
                np.testing.assert_allclose(srv.handles[0], handle0, atol=1e-6)

                # ---- the session's USD timeline: the generated shape, every iteration, the undo
                tl = read_timeline(download("Export timeline"))
                log("timeline downloaded")
                assert tl.frames == list(range(len(dist) + 2))
                np.testing.assert_allclose(tl.frame(tl.frames[-1]).verts, v0, atol=1e-6)
            finally:
                ctx.close()
    finally:
        srv.stop()
    hosts = {u.split("/")[2] for u in requests if "://" in u and not u.startswith(("data:", "blob:"))}
    assert requests and all(h.split(":")[0] == "127.0.0.1" for h in hosts), hosts


def test_gizmo_moves_apply_as_deltas(fake):
    """A gizmo drag moves the target by the gizmo's motion between client-reported positions, even when the
    client's copy of the gizmo position disagrees with the server's (seen under load in headless Chromium: the
    client reported x = z = 0). viser's "start" event carries the server's copy, so it is not a reference."""
    from types import SimpleNamespace

    assert fake.click(*_ray_to((0.0, 0.0, 0.0))) == "added"
    hid = fake._handles[0].hid
    t0 = fake.targets[0].copy()
    cb = fake._gizmo_callback(hid)
    client = object()

    def ev(pos, phase):
        return SimpleNamespace(client=client, target=SimpleNamespace(position=tuple(pos)), phase=phase)

    y = float(t0[1])
    cb(ev(t0, "start"))                       # the server's copy of the gizmo position
    np.testing.assert_array_equal(fake.targets[0], t0)
    cb(ev((0.0, y + 0.01, 0.0), "update"))    # the client's copy is off in x and z: the first update is the reference
    np.testing.assert_allclose(fake.targets[0], t0, atol=1e-9)
    cb(ev((0.0, y + 0.03, 0.0), "update"))
    np.testing.assert_allclose(fake.targets[0], t0 + [0.0, 0.02, 0.0], atol=1e-9)
    cb(ev((0.0, y + 0.04, 0.0), "end"))
    np.testing.assert_allclose(fake.targets[0], t0 + [0.0, 0.03, 0.0], atol=1e-9)
    assert hid not in fake._gizmo_drag_start
    # a client without drag phases: its first event is the reference
    cb(ev((0.5, 0.5, 0.5), None))
    cb(ev((0.5, 0.52, 0.5), None))
    np.testing.assert_allclose(fake.targets[0], t0 + [0.0, 0.05, 0.0], atol=1e-9)
