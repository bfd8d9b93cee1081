"""The edit engine on a shipped default model (CPU): drags move handles, the shove losses behave, undo is exact,
bad input is refused with clear errors."""

import math

import numpy as np
import pytest
import torch
import trimesh

from tow3d_warp.edit import (EditConfig, EditError, EditSession, KeepRegion, ScalarAdam, balanced_gradient,
                             boosted_lr, config_for_method, continue_message, pace_short, retry_configs,
                             retry_message, retry_plan)
from tow3d_warp.geometry import closest_points_on_mesh, farthest_point_sampling, lattice_offsets, nearest_vertices
from tow3d_warp.models import load_default

# the far-field metric (on by default) off unless a test is about it: its Jacobian takes 768 generator passes
FAST = dict(n_views=2, view_resolution=64, n_structure=64, arap_iterations=4, far_metric=0.0)


@pytest.fixture(scope="module")
def chair():
    return load_default("chair")


def _top_handle(session):
    v = session.mesh.verts
    h = v[v[:, 1].argmax()]
    return h, h + torch.tensor([0.0, 0.05, 0.0])


def _run(session, config):
    return list(session.run(config))


def _top_drag(model, seed=3):
    """A session of ``model``'s shape ``seed`` with its topmost vertex dragged 0.05 up."""
    s = EditSession(model, seed=seed)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    return s


def _top_drag_run(model, config):
    """(session, states) of a run of ``_top_drag`` with ``config``."""
    s = _top_drag(model)
    return s, _run(s, config)


# ----------------------------------------------------------------------------------------------- geometry helpers


def test_closest_points_match_trimesh():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, (40, 3))
    ref_pt, ref_d, _ = trimesh.proximity.closest_point(mesh, pts)
    pt, d, f = closest_points_on_mesh(torch.tensor(pts), torch.tensor(mesh.vertices), torch.tensor(mesh.faces))
    np.testing.assert_allclose(d.numpy(), ref_d, atol=1e-9)
    np.testing.assert_allclose(pt.numpy(), ref_pt, atol=1e-9)
    # the reported face holds the point
    tri = mesh.triangles[f.numpy()]
    bary = trimesh.triangles.points_to_barycentric(tri, pt.numpy())
    assert (bary > -1e-9).all()


def test_nearest_vertices_and_fps():
    rng = np.random.default_rng(1)
    v = torch.tensor(rng.normal(size=(500, 3)))
    q = torch.tensor(rng.normal(size=(30, 3)))
    idx, dist = nearest_vertices(q, v)
    ref = np.linalg.norm(q.numpy()[:, None] - v.numpy()[None], axis=-1)
    np.testing.assert_array_equal(idx.numpy(), ref.argmin(1))
    np.testing.assert_allclose(dist.numpy(), ref.min(1), atol=1e-12)
    sel = farthest_point_sampling(v, 20)
    # greedy definition, recomputed independently
    chosen = [0]
    dmin = np.linalg.norm(v.numpy() - v.numpy()[0], axis=1)
    for _ in range(19):
        nxt = int(dmin.argmax())
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(v.numpy() - v.numpy()[nxt], axis=1))
    assert sel.tolist() == chosen


def test_lattice_offsets():
    o = lattice_offsets(2, 0.5)
    assert o.shape == (125, 3) and o[0].abs().sum() == 0
    assert torch.unique(o, dim=0).shape[0] == 125 and o.abs().max() == 1.0


# ----------------------------------------------------------------------------------------------- config


def test_config_defaults_and_methods():
    c = EditConfig()
    assert (c.lr, c.k_neighbors, c.n_views, c.stop_distance, c.method) == (2e-3, 5, 6, 1e-3, "tow3d")
    assert (c.shove_balance, c.w_sdf, c.motion_anchor) == ("norm", 1.0, 0.5)
    assert config_for_method("drag3d").method == "drag3d"
    assert (config_for_method("structure-only").structure, config_for_method("structure-only").semantic) == (True, False)
    assert config_for_method("semantic-only").method == "semantic-only"
    keep = KeepRegion.sphere((0, 0.1, 0), 0.1)
    c2 = config_for_method("drag3d", max_iters=7, keep=keep, rows=(2, 10))
    back = EditConfig.from_dict(c2.to_dict())
    assert back == c2


def test_config_errors():
    with pytest.raises(EditError, match=r"^EditConfig.lr must be a positive number, got -1.0$"):
        EditConfig(lr=-1.0)
    with pytest.raises(EditError, match=r"^EditConfig.max_iters must be a non-negative integer, got 2.5$"):
        EditConfig(max_iters=2.5)
    with pytest.raises(EditError, match=r"^unknown method 'dragan' \(choose from tow3d, drag3d, structure-only, "
                                        r"semantic-only\)$"):
        config_for_method("dragan")
    with pytest.raises(EditError, match=r"^unknown EditConfig field\(s\): bogus$"):
        EditConfig.from_dict({"bogus": 1})
    with pytest.raises(EditError, match=r"^keep region size must be positive, got \(0.0, 0.0, 0.0\)$"):
        KeepRegion.sphere((0, 0, 0), 0.0)
    with pytest.raises(EditError, match="method 'drag3d' has structure=False, but the config says structure=True"):
        config_for_method("drag3d", structure=True)
    with pytest.raises(EditError, match=r"^EditConfig.w_sdf must be a non-negative number, got -0.5$"):
        EditConfig(w_sdf=-0.5)
    with pytest.raises(EditError, match=r"^EditConfig.step_min must be a non-negative number, got -0.001$"):
        EditConfig(step_min=-0.001)
    with pytest.raises(EditError, match=r"^EditConfig.motion_anchor must be a number in \[0, 1\], got 1.5$"):
        EditConfig(motion_anchor=1.5)
    with pytest.raises(EditError, match=r"^EditConfig.shove_balance must be 'sum' or 'norm', got 'max'$"):
        EditConfig(shove_balance="max")
    with pytest.raises(EditError, match=r"^EditConfig.hold_decay must be a number in \(0, 1\], got 0$"):
        EditConfig(hold_decay=0)
    with pytest.raises(EditError, match=r"^EditConfig.hold_radius must be a positive number, got 0.0$"):
        EditConfig(hold_radius=0.0)
    with pytest.raises(EditError, match=r"^EditConfig.hold_points must be a positive integer, got 0$"):
        EditConfig(hold_points=0)
    with pytest.raises(EditError, match=r"^EditConfig.hold_weight must be a non-negative number, got -1$"):
        EditConfig(hold_weight=-1)
    with pytest.raises(EditError, match=r"^EditConfig.hold_retry must be a bool, got 1$"):
        EditConfig(hold_retry=1)
    with pytest.raises(EditError, match=r"^EditConfig.far_metric must be a non-negative number, got -0.1$"):
        EditConfig(far_metric=-0.1)


def _two_terms(p):
    """Two losses of very different scale sharing one intermediate (so the first gradient must retain the graph),
    and a keep-like extra term."""
    y = torch.tanh(p) * 2
    return 1e3 * (y.sin() ** 2).sum(), (y - 0.3).pow(2).sum(), (p.cos()).sum()


def test_balanced_gradient_matches_separate_gradients():
    torch.manual_seed(0)
    p = torch.randn(2, 5, 4, dtype=torch.float64, requires_grad=True)
    want = []
    for k in range(3):  # each term's gradient from a graph of its own
        (g,) = torch.autograd.grad(_two_terms(p)[k], p)
        want.append(g)
    n1, n2 = want[0].norm(), want[1].norm()
    assert n1 > 100 * n2  # the case the balance is for
    s = (n1 + n2) / 2
    l1, l2, extra = _two_terms(p)
    got = balanced_gradient([(1.0, l1), (0.5, l2)], p, extra=extra)
    torch.testing.assert_close(got, s * want[0] / n1 + 0.5 * s * want[1] / n2 + want[2], rtol=1e-12, atol=1e-12)
    l1, l2, _ = _two_terms(p)
    got = balanced_gradient([(1.0, l1), (1.0, l2)], p)
    torch.testing.assert_close(got, s * (want[0] / n1 + want[1] / n2), rtol=1e-12, atol=1e-12)
    # the two terms pull equally hard, and the sum of the plain gradients would not
    assert float((got - s * want[1] / n2).norm() / (s * want[1] / n2).norm()) == pytest.approx(1.0, rel=1e-9)
    # a term that does not pull (zero gradient) adds nothing, and the other keeps its own scale
    l1, _, _ = _two_terms(p)
    got = balanced_gradient([(1.0, l1), (1.0, 0.0 * p.sum())], p)
    torch.testing.assert_close(got, want[0], rtol=1e-12, atol=1e-12)
    l1, _, _ = _two_terms(p)  # nor does one with no gradient at all (a constant)
    got = balanced_gradient([(1.0, torch.tensor(0.5, dtype=p.dtype)), (2.0, l1)], p)
    torch.testing.assert_close(got, 2.0 * want[0], rtol=1e-12, atol=1e-12)


def _boost_reference(lr, history, it, lr_boost, lr_max, window, horizon, stop, margin=2.0):
    """The adaptive-rate rule restated: check on multiples of the window; boost when the window's pace, kept for
    the iterations left to the horizon (one window at least), covers less than `margin` times the distance still
    to go."""
    if lr_boost == 1 or lr >= lr_max or it == 0 or it % window:
        return lr
    covered = (history[it - window] - history[it]) / window * max(horizon - it, window)
    if history[it] <= stop or covered >= margin * (history[it] - stop):
        return lr
    return min(lr * lr_boost, lr_max)


def test_boosted_lr_rule():
    c = EditConfig(max_iters=7, boost_horizon=100, boost_window=5, lr=1e-3, lr_boost=3.0, lr_max=5e-3)
    rng = np.random.default_rng(4)
    for _ in range(300):
        it = int(rng.integers(1, 130))
        hist = list(np.cumsum(rng.uniform(-0.001, 0.004, it + 1))[::-1] + 0.0005)
        lr = float(rng.choice([1e-3, 3e-3, 5e-3]))
        margin = float(rng.choice([2.0, 0.5, 4.0]))
        want = _boost_reference(lr, hist, it, 3.0, 5e-3, 5, 100, 1e-3, margin)
        got = boosted_lr(lr, hist, it, c.replace(boost_margin=margin))
        assert got == pytest.approx(want, rel=0, abs=0), (it, hist[-6:], lr, margin)
    # the cases by hand: a stalled drag at a check speeds up, capped; a drag on pace, off-check or done does not
    stalled = [0.05] * 11
    assert boosted_lr(1e-3, stalled, 10, c) == 3e-3 and boosted_lr(3e-3, stalled, 10, c) == 5e-3
    assert boosted_lr(1e-3, stalled[:10], 9, c) == 1e-3
    on_pace = [0.05 - 0.002 * k for k in range(11)]  # 0.002 / it over 90 iterations left covers 0.18 >= 2 x 0.029
    assert boosted_lr(1e-3, on_pace, 10, c) == 1e-3
    assert boosted_lr(1e-3, on_pace, 10, c.replace(boost_margin=7.0)) == 3e-3  # 0.18 < 7 x 0.029
    assert boosted_lr(1e-3, stalled, 10, c.replace(lr_boost=1.0)) == 1e-3
    assert boosted_lr(1e-3, [0.0009] * 11, 10, c) == 1e-3


def test_pace_short_is_the_boost_rules_test():
    """pace_short (the far-field hold's decay test) is true exactly where the rate rule would boost a rate below
    its cap, whatever the rate."""
    c = EditConfig(boost_horizon=100, boost_window=5, lr=1e-3, lr_boost=3.0, lr_max=5e-3)
    rng = np.random.default_rng(7)
    seen = set()
    for _ in range(300):
        it = int(rng.integers(1, 130))
        hist = list(np.cumsum(rng.uniform(-0.001, 0.004, it + 1))[::-1] + 0.0005)
        want = _boost_reference(1e-3, hist, it, 3.0, 5e-3, 5, 100, 1e-3) != 1e-3
        assert pace_short(hist, it, c) == want
        seen.add(want)
    assert seen == {True, False}
    assert pace_short([0.05] * 11, 10, c.replace(lr_boost=1.0))  # the test does not depend on the rate's settings


def _path_distance_reference(points, starts, ends) -> np.ndarray:
    """Each point's distance to the nearest segment start -> end, from a dense sampling of the segments (float64
    numpy): an independent reference for the engine's closed-form segment distance."""
    t = np.linspace(0.0, 1.0, 20001)
    a, b = starts.double().numpy(), ends.double().numpy()
    seg = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    return np.sqrt(((points.double().numpy()[:, None, None, :] - seg[None]) ** 2).sum(-1)).min(-1).min(-1)


def _hold_reference(session, config, ws_geo):
    """The far-field hold recomputed from its definition: farthest-point samples of the first mesh, the distance
    to the drag paths by dense sampling of the segments (numpy float64), the SDF through ``generator.sdf``."""
    drag = session._drag
    v0 = drag.mesh0.verts
    pts = v0[farthest_point_sampling(v0, config.hold_points, start=config.seed % v0.shape[0])]
    d = _path_distance_reference(pts, drag.handles0, drag.targets)
    r = np.clip((d - config.hold_radius) / config.hold_radius, 0.0, 1.0)
    offs = lattice_offsets(config.structure_patch_radius, config.structure_patch_spacing)
    lat = (pts[:, None, :] + offs[None]).reshape(-1, 3)
    gen = session.generator
    with torch.no_grad():
        s0 = gen.sdf(drag.ws_geo0, lat)[0, :, 0].reshape(pts.shape[0], -1)
        s = gen.sdf(ws_geo, lat)[0, :, 0].reshape(pts.shape[0], -1)
    per = (s - s0).abs().mean(1).double().numpy()
    return float((r * per).sum() / r.sum()), r


def test_far_field_hold_loss_against_reference(chair):
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    cfg = config_for_method("structure-only", hold_points=96, hold_radius=0.15)
    drag = s._drag
    with torch.no_grad():
        planes = s.generator.synthesize(s._ws_geo, None).geo
        assert float(s._hold_loss(drag, planes, s._ws_geo, cfg)) == 0.0  # the first shape holds itself
        ws = s._ws_geo.clone()
        ws[:, 4:] += 0.05 * torch.randn(ws[:, 4:].shape, generator=torch.Generator().manual_seed(2))
        got = float(s._hold_loss(drag, s.generator.synthesize(ws, None).geo, ws, cfg))
    want, r = _hold_reference(s, cfg, ws)
    assert got == pytest.approx(want, rel=1e-4) and got > 1e-4
    assert (r == 0).any() and (r == 1).any()  # the radius leaves the points near the drag out, and not all
    # the gradient reaches the latent through the planes and the decoder rows alike
    ws = ws.requires_grad_(True)
    s._hold_loss(drag, s.generator.synthesize(ws, None).geo, ws, cfg).backward()
    assert ws.grad[:, 4:12].abs().sum() > 0 and ws.grad[:, 12:].abs().sum() > 0


def test_far_field_hold_in_a_run(chair):
    """The hold is the structure module's: reported (and decayed) in structure-only runs, never evaluated in
    Drag3D's; a strong hold keeps the far field nearer its first SDF than no hold."""
    def run(method, **kw):
        s = EditSession(chair, seed=3)
        h, t = _top_handle(s)
        s.set_drag(h[None], t[None])
        states = _run(s, config_for_method(method, max_iters=8, **{**FAST, **kw}))
        return s, states

    _, states = run("drag3d", hold_weight=50.0)
    assert all(st.losses["hold"] == 0.0 for st in states)
    cfg = dict(hold_points=96, hold_decay=1.0, w_sem=0.0, boost_window=4, hold_retry=False, far_metric=0.0)
    held, states = run("structure-only", hold_weight=200.0, **cfg)
    assert all(st.losses["hold"] > 0 for st in states[2:])
    free, _ = run("structure-only", hold_weight=0.0, **cfg)
    ref = config_for_method("structure-only", **{**FAST, **cfg})
    far_held, _ = _hold_reference(held, ref, held._ws_geo)
    far_free, _ = _hold_reference(free, ref, free._ws_geo)
    assert far_held < 0.5 * far_free


def test_scalar_adam_against_reference():
    """ScalarAdam is Adam (bias-corrected moments) with one second moment, the mean of the squared entries: its
    steps keep the gradient's direction; a changed rate applies from the next step."""
    gen = torch.Generator().manual_seed(0)
    p = torch.randn(3, 5, generator=gen, dtype=torch.float64)
    grads = [torch.randn(3, 5, generator=gen, dtype=torch.float64) for _ in range(4)]
    opt = ScalarAdam([p], lr=0.1)
    x, m, v = p.detach().numpy().copy(), np.zeros((3, 5)), 0.0
    for t, gr in enumerate(grads, 1):
        lr = 0.1 if t < 3 else 0.4
        opt.param_groups[0]["lr"] = lr
        opt.zero_grad()
        p.grad = gr.clone()
        opt.step()
        m = 0.9 * m + 0.1 * gr.numpy()
        v = 0.999 * v + 0.001 * float((gr.numpy() ** 2).mean())
        x = x - lr * (m / (1 - 0.9 ** t)) / (math.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
        np.testing.assert_allclose(p.detach().numpy(), x, rtol=1e-12, atol=1e-12)
    # the first step is the gradient's direction, scaled to an RMS of lr
    q = torch.zeros(4, dtype=torch.float64)
    opt = ScalarAdam([q], lr=0.01)
    q.grad = torch.tensor([3.0, -1.0, 0.5, 0.0], dtype=torch.float64)
    opt.step()
    want = -0.01 * q.grad / q.grad.pow(2).mean().sqrt()
    torch.testing.assert_close(q.detach(), want, rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match=r"^ScalarAdam optimises one tensor, got 2$"):
        ScalarAdam([q, p], lr=0.1)


# the far-field metric on, with 4 optimised rows (a Jacobian of 256 columns, quicker to take)
METRIC = dict(rows=(12, None), hold_points=48, w_sem=0.0, far_metric=0.1, far_metric_empty=0.0)


def test_far_jacobian_against_autograd(chair):
    """far_jacobian (forward differences) against autograd's vector-Jacobian products of the same far-field SDF,
    restated with the public SDF query on the hold's lattice (recomputed from its definition)."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    cfg = config_for_method("structure-only", **{**FAST, **METRIC})
    J = s.far_jacobian(cfg).double()
    drag = s._drag
    v0 = drag.mesh0.verts
    pts = v0[farthest_point_sampling(v0, cfg.hold_points, start=cfg.seed % v0.shape[0])]
    r = np.clip((_path_distance_reference(pts, drag.handles0, drag.targets) - cfg.hold_radius) / cfg.hold_radius,
                0.0, 1.0)
    keep = r > 0
    offs = lattice_offsets(cfg.structure_patch_radius, cfg.structure_patch_spacing)
    lat = (pts[torch.from_numpy(keep)][:, None, :] + offs[None]).reshape(-1, 3)
    w = torch.from_numpy(np.sqrt(r[keep])).float()[:, None].expand(-1, offs.shape[0]).reshape(-1)
    assert J.shape == (lat.shape[0], 4 * chair.generator.config.w_dim)
    ws0 = s.ws[0]
    param = ws0[:, 12:].clone().requires_grad_(True)
    far = chair.generator.sdf(torch.cat([ws0[:, :12], param], 1), lat)[0, :, 0] * w
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        u = torch.randn(far.shape[0], generator=gen)
        (vjp,) = torch.autograd.grad(far, param, u, retain_graph=True)
        fd = J.T @ u.double()
        assert float((fd - vjp.reshape(-1).double()).norm() / vjp.norm()) < 0.03
    # batched passes (5 columns each, the last batch short) give the same columns, up to the differences' rounding
    Jb = s.far_jacobian(cfg, batch=5).double()
    assert Jb.shape == J.shape and float((Jb - J).norm() / J.norm()) < 0.05  # measured 0.019 (float32 SDF steps)
    assert float((Jb[:, 1:] - J[:, :-1]).norm() / J.norm()) > 0.5  # a shift by one column would show
    with pytest.raises(EditError, match=r"^far_jacobian's batch must be a positive int or None, got 0$"):
        s.far_jacobian(cfg, batch=0)
    with pytest.raises(EditError, match=r"^far_jacobian needs a drag: call set_drag first$"):
        EditSession(chair, seed=3).far_jacobian(cfg)
    # a hold radius that covers the whole shape leaves no far field: no metric, per-coordinate Adam
    wide = cfg.replace(hold_radius=5.0)
    assert s.far_jacobian(wide).shape == (0, J.shape[1]) and s._far_metric(drag, wide) is None


def test_ieee_float32_puts_the_settings_back():
    """_ieee_float32: TF32 off in cuDNN and matmuls inside (nested too), torch's settings as they were after, also
    after an exception and with a matmul precision that the TF32 flag alone cannot express ("medium")."""
    from tow3d_warp.edit import _ieee_float32

    conv, prec = torch.backends.cudnn.allow_tf32, torch.get_float32_matmul_precision()
    try:
        torch.backends.cudnn.allow_tf32 = True
        torch.set_float32_matmul_precision("medium")
        with pytest.raises(RuntimeError, match="^inside$"):
            with _ieee_float32():
                with _ieee_float32():
                    assert not torch.backends.cudnn.allow_tf32
                    assert torch.get_float32_matmul_precision() == "highest"
                assert not torch.backends.cudnn.allow_tf32  # the inner exit leaves the outer's settings
                raise RuntimeError("inside")
        assert torch.backends.cudnn.allow_tf32 and torch.get_float32_matmul_precision() == "medium"
    finally:
        torch.backends.cudnn.allow_tf32 = conv
        torch.set_float32_matmul_precision(prec)


def test_far_jacobian_halves_its_batch_when_out_of_memory(chair, monkeypatch):
    """A batch the device has no memory for is halved and taken again: the same J as that smaller batch's."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    cfg = config_for_method("structure-only", **{**FAST, **METRIC})
    want = s.far_jacobian(cfg, batch=2)
    real = chair.generator.sdf
    sizes = []

    def sdf(ws, points, planes=None):
        sizes.append(ws.shape[0])
        if ws.shape[0] > 3:  # a batch of 2 columns and its base fit, more do not
            raise torch.cuda.OutOfMemoryError("CUDA out of memory (test)")
        return real(ws, points, planes)

    monkeypatch.setattr(chair.generator, "sdf", sdf)
    got = s.far_jacobian(cfg, batch=8)
    assert torch.equal(got, want) and sizes[:3] == [9, 5, 3] and set(sizes[3:]) <= {2, 3}


def test_far_metric_empty_rows(chair):
    """far_metric_empty: J gains one row per chosen grid vertex, the grid vertices where the first shape's SDF lies in
    (-band, 0), farther than EMPTY_GAP from its surface vertices (scipy's KD-tree here) and beyond hold_radius of the
    drag (the ramp restated from the path distance), at most far_metric_empty_points of them; their rows are forward
    differences of the SDF there (against autograd), weighted by the square root of the ramp; the surface lattice's
    rows stay as they were."""
    from scipy.spatial import cKDTree

    from tow3d_warp.edit import EMPTY_GAP

    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    base = config_for_method("structure-only", **{**FAST, **METRIC})
    cfg = base.replace(far_metric_empty=0.05, far_metric_empty_points=40)
    drag = s._drag
    g = chair.generator
    tv = g.tet_verts
    sdf = g.sdf(s.ws[0], tv)[0, :, 0].detach().numpy()
    gap = cKDTree(drag.mesh0.verts.numpy()).query(tv.numpy())[0]
    near_level = (sdf < 0) & (sdf > -0.05) & (gap > EMPTY_GAP)
    assert near_level.sum() > 1000  # enough candidates for the cap to matter
    pts, r = s._empty_setup(drag, cfg)
    assert pts.shape == (40, 3)
    idx = nearest_vertices(pts, tv)[0].numpy()
    assert np.array_equal(tv[idx].numpy(), pts.numpy()) and near_level[idx].all() and len(set(idx.tolist())) == 40
    ramp = np.clip((_path_distance_reference(tv[idx], drag.handles0, drag.targets) - cfg.hold_radius)
                   / cfg.hold_radius, 0.0, 1.0)
    assert (ramp > 0).all()
    np.testing.assert_allclose(r.numpy(), ramp, rtol=1e-5, atol=1e-6)
    J0 = s.far_jacobian(base).double()
    J = s.far_jacobian(cfg).double()
    assert J.shape == (J0.shape[0] + 40, J0.shape[1])
    # up to the differences' rounding: a float32 step of an SDF value over the step of 1e-3 is about 3e-5
    torch.testing.assert_close(J[:J0.shape[0]], J0, rtol=0, atol=1e-4)
    ws0 = s.ws[0]
    param = ws0[:, 12:].clone().requires_grad_(True)
    far = g.sdf(torch.cat([ws0[:, :12], param], 1), pts)[0, :, 0] * r.sqrt()
    gen = torch.Generator().manual_seed(2)
    for _ in range(3):
        u = torch.randn(40, generator=gen)
        (vjp,) = torch.autograd.grad(far, param, u, retain_graph=True)
        fd = J[J0.shape[0]:].T @ u.double()
        assert float((fd - vjp.reshape(-1).double()).norm() / vjp.norm()) < 0.05
    # off: no rows
    assert s._empty_setup(drag, base)[0].shape == (0, 3)


def test_metric_takes_jacobian(chair):
    """metric_takes_jacobian: true for a drag's first run with the metric, false once its Jacobian is kept, for a
    config without the metric, or where no hold point lies beyond hold_radius; the run then takes it, or not."""
    s = EditSession(chair, seed=3)
    cfg = config_for_method("structure-only", max_iters=1, hold_retry=False, **{**FAST, **METRIC})
    assert not s.metric_takes_jacobian(cfg)  # no drag yet
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    assert s.metric_takes_jacobian(cfg)
    assert not s.metric_takes_jacobian(cfg.replace(far_metric=0.0))
    assert not s.metric_takes_jacobian(cfg.replace(structure=False))
    assert not s.metric_takes_jacobian(cfg.replace(hold_radius=5.0))
    assert not s.metric_takes_jacobian(cfg.replace(max_iters=0))  # the run ends at iteration 0
    assert not s.metric_takes_jacobian(cfg.replace(stop_distance=1.0))  # reached already
    calls = []
    take = s._far_jacobian
    s._far_jacobian = lambda *a, **k: calls.append(1) or take(*a, **k)
    _run(s, cfg)
    assert calls == [1] and not s.metric_takes_jacobian(cfg)
    assert not s.metric_takes_jacobian(cfg.replace(far_metric=1.0))  # another strength: the same Jacobian
    assert s.metric_takes_jacobian(cfg.replace(far_metric_empty=0.05))  # another far field: a new one
    _run(s, cfg.replace(hold_radius=5.0))
    assert calls == [1]


def test_far_metric_filters_the_drag_step(chair):
    """With the far-field metric a drag step is ScalarAdam's on the filtered gradient e (J^T J / m + e I)^-1 g (the
    filter recomputed here in numpy from far_jacobian, e = far_metric x the mean eigenvalue of J^T J / m); g is the
    SDF part's gradient, restated as in the test above; the shove's rate is set negligible."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    cfg = config_for_method("structure-only", max_iters=1, w_motion=0.0, hold_weight=0.0, shove_lr=1e-12,
                            hold_retry=False, **{**FAST, **METRIC})
    J = s.far_jacobian(cfg).double().numpy()
    B = J.T @ J / J.shape[0]
    e = cfg.far_metric * np.trace(B) / B.shape[0]
    filt = e * np.linalg.inv(B + e * np.eye(B.shape[0]))
    g = s.generator
    ws0 = s.ws[0]
    param = ws0[:, 12:].clone().requires_grad_(True)
    planes = g.synthesize(torch.cat([ws0[:, :12], param], 1), None).geo
    h0 = s.handles[0]
    d = (t - h0) / (t - h0).norm() * cfg.step_size
    q = h0 + lattice_offsets(cfg.patch_radius, cfg.patch_spacing)
    loss = (g.sdf(ws0, q + d, planes) - g.sdf(ws0, q, planes.detach())).abs().mean()
    (grad,) = torch.autograd.grad(loss, param)
    fg = filt @ grad.reshape(-1).double().numpy()
    expected = -cfg.lr * fg / (np.sqrt((fg ** 2).mean()) + 1e-8)
    _run(s, cfg)
    delta = (s.ws[0][:, 12:] - ws0[:, 12:]).reshape(-1).double().numpy()
    np.testing.assert_allclose(delta, expected, rtol=0, atol=2e-3 * np.abs(expected).max())
    # the filter is not the identity: the unfiltered step (along -g) and per-coordinate Adam's (-lr sign g) point
    # elsewhere
    for plain in (-grad.reshape(-1).double().numpy(), -np.sign(grad.reshape(-1).numpy())):
        assert np.dot(delta, plain) / (np.linalg.norm(delta) * np.linalg.norm(plain)) < 0.9
    # another far_metric reuses the drag's Jacobian (only e changes): no second set of generator passes
    calls = []
    s._far_jacobian = lambda *a, **k: calls.append(1)
    f2 = s._far_metric(s._drag, cfg.replace(far_metric=1.0)).double().numpy()
    e2 = 1.0 * np.trace(B) / B.shape[0]
    np.testing.assert_allclose(f2, e2 * np.linalg.inv(B + e2 * np.eye(B.shape[0])), atol=1e-5)
    assert calls == []


def test_far_metric_filters_the_shove_step(chair):
    """The shove's step goes through the same filter: after one iteration (the shape has moved, so the structure
    loss is not 0), a second run with the drag's rate negligible changes the latent by ScalarAdam's first step on the
    filtered gradient of the structure loss (the engine's own loss at the structure points the shove tracked; the
    filter of the drag's Jacobian, kept from the first run, recomputed in numpy as above)."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    first = config_for_method("structure-only", max_iters=1, hold_weight=0.0, hold_retry=False, **{**FAST, **METRIC})
    J = s.far_jacobian(first).double().numpy()
    B = J.T @ J / J.shape[0]
    e = first.far_metric * np.trace(B) / B.shape[0]
    filt = e * np.linalg.inv(B + e * np.eye(B.shape[0]))
    _run(s, first)
    ws0 = s.ws[0]
    cfg = first.replace(lr=1e-12)
    _run(s, cfg)
    param = ws0[:, 12:].clone().requires_grad_(True)
    planes = s.generator.synthesize(torch.cat([ws0[:, :12], param], 1), None).geo
    (grad,) = torch.autograd.grad(s._structure_loss(s._drag, planes, cfg), param)
    fg = filt @ grad.reshape(-1).double().numpy()
    expected = -cfg.shove_lr * fg / (np.sqrt((fg ** 2).mean()) + 1e-8)
    delta = (s.ws[0][:, 12:] - ws0[:, 12:]).reshape(-1).double().numpy()
    np.testing.assert_allclose(delta, expected, rtol=0, atol=2e-3 * np.abs(expected).max())
    plain = -grad.reshape(-1).double().numpy()
    assert np.dot(delta, plain) / (np.linalg.norm(delta) * np.linalg.norm(plain)) < 0.9


def test_far_metric_jacobian_comes_after_iteration_zero_and_stops(chair, monkeypatch):
    """The metric's Jacobian is taken after iteration 0 has been yielded (a caller sees the shape before the
    generator passes), and a stop() asked for during them ends the run on iteration 0 at once, with nothing cached:
    the next run takes J whole."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    ws0 = s.ws[0].clone()
    cfg = config_for_method("structure-only", max_iters=1, hold_weight=0.0, hold_retry=False, **{**FAST, **METRIC})
    run = s.run(cfg, meshes=False)
    first = next(run)
    assert (first.iteration, first.stop_reason) == (0, None) and "metric_key" not in s._drag.setup
    calls = []
    real = chair.generator.sdf

    def counting(*a, **k):
        calls.append(1)
        if len(calls) == 5:
            s.stop()
        return real(*a, **k)

    monkeypatch.setattr(chair.generator, "sdf", counting)
    rest = list(run)
    assert [(st.iteration, st.stop_reason) for st in rest] == [(0, "stopped")]
    assert len(calls) == 5  # of the 258 (the lattice's first SDF, the base, 256 columns)
    assert "metric_key" not in s._drag.setup and torch.equal(s.ws[0], ws0)
    assert s.metric_takes_jacobian(cfg)  # nothing kept: the next run takes it
    states = list(s.run(cfg, meshes=False))
    assert [st.stop_reason for st in states] == [None, "max_iters"] and "metric_key" in s._drag.setup
    assert len(calls) >= 5 + 257 and not torch.equal(s.ws[0], ws0)


def test_far_metric_keeps_the_far_field(chair):
    """The metric is the structure module's (never taken in a Drag3D run); over a few iterations of the same drag
    it leaves the far field (the hold's measure, recomputed from its definition) nearer its first SDF than plain
    Adam does (a seventh of it on this drag), while the handle still moves (0.007 of plain Adam's 0.011)."""
    def run(method, **kw):
        s = EditSession(chair, seed=3)
        h, t = _top_handle(s)
        s.set_drag(h[None], t[None])
        cfg = {**FAST, "hold_points": 48, "w_sem": 0.0, "hold_weight": 0.0, "hold_retry": False, **kw}
        return s, _run(s, config_for_method(method, max_iters=16, **cfg))

    assert EditConfig().far_metric == 0.3  # (on by default since the twenty-third session, at 0.3 since the 26th)
    d3, _ = run("drag3d")
    assert "metric_key" not in d3._drag.setup
    metric, m_states = run("structure-only", far_metric=0.1, far_metric_empty=0.0)
    free, f_states = run("structure-only", far_metric=0.0)
    ref = config_for_method("structure-only", **{**FAST, "hold_points": 48})
    far_metric, _ = _hold_reference(metric, ref, metric._ws_geo)
    far_free, _ = _hold_reference(free, ref, free._ws_geo)
    assert far_metric < 0.3 * far_free
    assert m_states[-1].max_distance < m_states[0].max_distance - 0.004
    assert f_states[-1].max_distance < f_states[0].max_distance - 0.004


def test_hold_retry_starts_again_without_the_hold(chair):
    """A held drag that hits max_iters starts again from the drag's first shape without the hold: the second
    attempt's states are exactly those of a run without the hold (the reset leaves nothing of the first attempt),
    numbered on from the first attempt's; with hold_retry off, or when the run is stopped, there is no retry."""
    cfg = config_for_method("structure-only", max_iters=3, **{**FAST, "hold_points": 96, "w_sem": 0.0,
                                                                 "hold_weight": 200.0, "hold_decay": 1.0,
                                                                 "far_metric": 0.0})

    def run(config, stop_first=False):
        s = EditSession(chair, seed=3)
        h, t = _top_handle(s)
        s.set_drag(h[None], t[None])
        if stop_first:
            s.stop()
        return s, _run(s, config)

    assert cfg.hold_retries and config_for_method("tow3d").hold_retries  # (on by default)
    assert cfg.replace(hold_weight=0.0, far_metric=0.1).hold_retries  # the metric alone retries too (below)
    assert [c.far_field_terms for c in (cfg, cfg.replace(hold_weight=0.0, far_metric=0.1),
                                        cfg.replace(far_metric=0.1), cfg.replace(hold_weight=0.0),
                                        config_for_method("drag3d", far_metric=0.1))] == [
        "far-field hold", "far-field metric", "far-field hold and metric", "", ""]
    assert not any(c.hold_retries for c in (config_for_method("drag3d"), config_for_method("semantic-only"),
                                            cfg.replace(hold_weight=0.0), cfg.replace(hold_retry=False),
                                            cfg.replace(max_iters=0)))
    held, states = run(cfg)
    free, free_states = run(cfg.replace(hold_weight=0.0))
    assert [st.iteration for st in states] == list(range(7))
    assert [st.stop_reason for st in states] == [None] * 6 + ["max_iters"]
    assert [st.restarted for st in states] == [False] * 4 + [True, False, False]
    # (the hold is measured on the shape before each step: 0 on the first shape)
    assert [st.losses["hold"] > 0 for st in states] == [False, False, True, True, False, False, False]
    assert free_states[-1].stop_reason == "max_iters" and free_states[-1].max_distance > cfg.stop_distance
    for a, b in zip(states[4:], free_states[1:]):
        assert torch.equal(a.handles, b.handles) and torch.equal(a.distances, b.distances)
        assert a.losses == b.losses
    assert torch.equal(held.ws[0], free.ws[0])
    assert torch.equal(states[-1].mesh.verts, free_states[-1].mesh.verts)
    # the first attempt's last state is where it got with the hold: not the retry's result
    assert not torch.equal(states[3].handles, states[-1].handles)

    off, off_states = run(cfg.replace(hold_retry=False))
    assert [st.iteration for st in off_states] == list(range(4)) and off_states[-1].stop_reason == "max_iters"
    assert torch.equal(off_states[-1].handles, states[3].handles)
    _, stopped = run(cfg, stop_first=True)
    assert [(st.iteration, st.stop_reason) for st in stopped] == [(0, "stopped")]

    # a stop asked for while the caller has the held attempt's last state ends the run on it, no retry
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    seen = []
    for st in s.run(cfg):
        seen.append(st)
        if st.iteration == cfg.max_iters and st.stop_reason is None:
            s.stop()
    assert [(st.iteration, st.stop_reason) for st in seen[3:]] == [(3, None), (3, "stopped")]
    assert torch.equal(seen[-1].handles, states[3].handles) and torch.equal(s.ws[0], off.ws[0])


def test_hold_retry_ladder_with_the_far_field_metric(chair):
    """A run with the far-field metric and the hold that hits max_iters starts again with the metric weakened to
    retry_metric, then with the hold alone, and if that hits max_iters too, with neither: each retry is exactly a
    run with its settings (retry_configs), and the messages name what each one changes."""
    cfg = config_for_method("structure-only", max_iters=2, **{**FAST, **METRIC, "hold_weight": 200.0,
                                                                 "hold_decay": 1.0})
    assert cfg.retry_metric == EditConfig().retry_metric == 1.0
    weak, hold_only = cfg.replace(far_metric=1.0), cfg.replace(far_metric=0.0)
    free_cfg = cfg.replace(hold_weight=0.0, far_metric=0.0)
    assert retry_configs(cfg) == [weak, hold_only, free_cfg] and retry_configs(hold_only) == [free_cfg]
    # the rung is skipped where retry_metric does not weaken the metric: the ladder before it
    assert retry_configs(cfg.replace(retry_metric=0.0)) == [hold_only.replace(retry_metric=0.0),
                                                            free_cfg.replace(retry_metric=0.0)]
    assert retry_configs(weak) == [hold_only.replace(far_metric=0.0), free_cfg]
    assert retry_configs(cfg.replace(hold_weight=0.0)) == [weak.replace(hold_weight=0.0), free_cfg]
    assert retry_configs(free_cfg) == []
    with pytest.raises(EditError, match=r"^EditConfig.retry_metric must be a non-negative number, got -1.0$"):
        cfg.replace(retry_metric=-1.0)
    assert retry_message(cfg, 1) == ("the far-field hold and metric kept the drag from its targets in 2 iterations: "
                                     "starting again from the first shape, with the far-field metric weakened (0.1 "
                                     "to 1)")
    assert retry_message(cfg, 2) == ("the far-field hold and metric kept the drag from its targets in 2 iterations: "
                                     "starting again from the first shape without the far-field metric (the hold "
                                     "alone)")
    assert retry_message(cfg, 3) == ("the far-field hold kept the drag from its targets in 2 iterations: starting "
                                     "again from the first shape without it")
    assert retry_message(cfg.replace(hold_weight=0.0, retry_metric=0.0), 1, where="here") == (
        "the far-field metric kept the drag from its targets in 2 iterations: starting again from here without it")
    with pytest.raises(ValueError, match=r"^a run with this config retries 1 time\(s\), not 2$"):
        retry_message(hold_only, 2)
    assert [retry_plan(c) for c in (cfg, cfg.replace(retry_metric=0.0), hold_only, cfg.replace(hold_weight=0.0),
                                    cfg.replace(hold_weight=0.0, retry_metric=0.0), free_cfg)] == [
        "with the far-field metric weakened, then without it, then without either",
        "without the far-field metric, then without either", "without the far-field hold",
        "with the far-field metric weakened, then without it", "without the far-field metric", ""]

    def run(config):
        return _top_drag_run(chair, config)

    both, states = run(cfg)
    assert both._drag.setup["metric_filter"][1] is not None
    # the first attempt does not depend on the ladder behind it (what the evaluation's carried entries rest on)
    _, before_states = run(cfg.replace(retry_metric=0.0))
    assert [st.iteration for st in before_states] == list(range(7))
    for a, b in zip(states[:3], before_states[:3]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    weakened, weak_states = run(weak.replace(hold_retry=False))
    held, held_states = run(hold_only.replace(hold_retry=False))
    free, free_states = run(free_cfg)
    assert [st.iteration for st in states] == list(range(9))
    assert [st.restarted for st in states] == [False] * 3 + [True, False] * 3
    for a, b in zip(states[3:5], weak_states[1:]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    for a, b in zip(states[5:7], held_states[1:]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    for a, b in zip(states[7:], free_states[1:]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    assert torch.equal(both.ws[0], free.ws[0])
    # the metric changed the first attempt: not the hold-only run's first steps, nor the weakened metric's
    assert not torch.equal(states[2].handles, held_states[2].handles)
    assert not torch.equal(states[2].handles, weak_states[2].handles)
    assert not torch.equal(weak_states[2].handles, held_states[2].handles)


def test_metric_growth_weakens_the_damping_at_slow_pace_checks(chair, monkeypatch):
    """metric_growth multiplies far_metric at every pace check that finds the drag too slow: the run is the fixed
    damping's up to the check, then steps with the filter e (J^T J / m + e I)^-1 of the grown e (checked against J
    itself). 1 (the default) is a fixed damping, outside every digest."""
    import tow3d_warp.edit as edit_mod
    from tow3d_warp.evaluation.runner import edit_config_digest

    assert EditConfig().metric_growth == 1.0
    assert edit_config_digest("tow3d", {"metric_growth": 1.0}) == edit_config_digest("tow3d")
    assert edit_config_digest("tow3d", {"metric_growth": 2.0}) != edit_config_digest("tow3d")
    with pytest.raises(EditError, match=r"^EditConfig.metric_growth must be a number >= 1 \(1: a fixed damping\), "
                                        r"got 0.5$"):
        EditConfig(metric_growth=0.5)
    monkeypatch.setattr(edit_mod, "pace_short", lambda history, it, config: it == 2)  # one slow check, after it 2
    cfg = config_for_method("structure-only", max_iters=4, **{**FAST, **METRIC, "hold_retry": False})

    def run(config):
        return _top_drag_run(chair, config)

    fixed, fixed_states = run(cfg)
    grown, grown_states = run(cfg.replace(metric_growth=4.0))
    for a, b in zip(fixed_states[:3], grown_states[:3]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    assert not torch.equal(fixed_states[4].handles, grown_states[4].handles)
    assert fixed._drag.setup["metric_filter"][0] == pytest.approx(0.1)
    e_rel, filt = grown._drag.setup["metric_filter"]
    assert e_rel == pytest.approx(0.4)
    J = _top_drag(chair).far_jacobian(cfg).double()  # J at the drag's first shape, where the run took it
    G = J.T @ J / J.shape[0]
    e = 0.4 * float(torch.linalg.eigvalsh(G).clamp_min(0).mean())
    lhs = filt.double() @ (G + e * torch.eye(G.shape[0], dtype=G.dtype))
    assert float((lhs - e * torch.eye(G.shape[0], dtype=G.dtype)).abs().max()) < 1e-3 * e


def test_retry_continue_goes_on_from_where_the_attempt_stopped(chair):
    """With retry_continue, an attempt with the far-field terms that hits max_iters first goes on from its own last
    state without them, for retry_continue iterations: exactly a second run() of the same drag without them (which
    starts where the first run stopped), its first state marked ``continued``; only then the ladder starts again
    from the first shape, exactly as without the continuation. Off by default, and outside every digest then."""
    from tow3d_warp.evaluation.runner import edit_config_digest

    cfg = config_for_method("structure-only", max_iters=2, **{**FAST, "hold_points": 96, "w_sem": 0.0,
                                                                 "hold_weight": 200.0, "hold_decay": 1.0})
    free = cfg.replace(hold_weight=0.0, far_metric=0.0)
    assert EditConfig().retry_continue == 0
    assert edit_config_digest("tow3d", {"retry_continue": 0}) == edit_config_digest("tow3d")
    assert edit_config_digest("tow3d", {"retry_continue": 3}) != edit_config_digest("tow3d")
    assert edit_config_digest("drag3d", {"retry_continue": 3}) == edit_config_digest("drag3d")
    with pytest.raises(EditError, match=r"^EditConfig.retry_continue must be a non-negative integer, got 1.5$"):
        cfg.replace(retry_continue=1.5)

    def session():
        return _top_drag(chair)

    s = session()
    states = _run(s, cfg.replace(retry_continue=3))
    # the reference: the held attempt alone, then a second run() without the hold for 3 iterations
    ref = session()
    held = _run(ref, cfg.replace(hold_retry=False))
    went_on = _run(ref, free.replace(max_iters=3))
    restart = session()
    plain = _run(restart, cfg)  # the ladder without the continuation
    assert [st.iteration for st in states] == list(range(3 + 3 + 2))
    assert [st.continued for st in states] == [False] * 3 + [True, False, False] + [False] * 2
    assert [st.restarted for st in states] == [False] * 6 + [True, False]
    for a, b in zip(states[:3], held):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    for a, b in zip(states[3:6], went_on[1:]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    assert states[5].max_distance > cfg.stop_distance  # (it did not reach: so the ladder's restart follows)
    for a, b in zip(states[6:], plain[3:]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    assert torch.equal(s.ws[0], restart.ws[0])
    assert states[-1].stop_reason == plain[-1].stop_reason == "max_iters"
    assert continue_message(cfg.replace(retry_continue=3)) == (
        "the far-field hold kept the drag from its targets in 2 iterations: going on from here without it for up to "
        "3 iterations")
    assert continue_message(cfg.replace(far_metric=0.1, retry_continue=3)).startswith(
        "the far-field hold and metric kept the drag from its targets in 2 iterations: going on from here without "
        "them")


def test_hold_retry_restarts_the_run_not_the_drag(chair):
    """A second run of the same drag that the hold keeps short starts again from where that run started, not
    from the drag's first shape: its retry is exactly a second run without the hold."""
    cfg = config_for_method("structure-only", max_iters=2, **{**FAST, "hold_points": 96, "w_sem": 0.0,
                                                                 "hold_weight": 200.0, "hold_decay": 1.0,
                                                                 "far_metric": 0.0})

    def two_runs(second):
        s = EditSession(chair, seed=3)
        h, t = _top_handle(s)
        s.set_drag(h[None], t[None])
        _run(s, cfg.replace(hold_weight=0.0))
        return s, _run(s, second)

    held, states = two_runs(cfg)
    free, free_states = two_runs(cfg.replace(hold_weight=0.0))
    assert [st.iteration for st in states] == [2, 3, 4, 5, 6] and states[3].restarted
    for a, b in zip(states[3:], free_states[1:]):
        assert torch.equal(a.handles, b.handles) and a.losses == b.losses
    assert torch.equal(held.ws[0], free.ws[0])


def test_adaptive_rate_in_a_run(chair):
    """The states report the drag step's rate; it follows the rule on the run's own distances, and the boosted
    rate is the one the optimiser uses (the first iterations equal a fixed-rate run's, later ones do not)."""
    cfg = config_for_method("drag3d", max_iters=6, boost_window=2, boost_horizon=20, lr=1e-3, lr_boost=4.0,
                            lr_max=1.6e-2)

    def run(config):
        s = EditSession(chair, seed=3)
        h, t = _top_handle(s)
        s.set_drag(h[None], (t + torch.tensor([0.0, 0.2, 0.0])).clamp(max=0.49)[None])  # far: it must stall
        return _run(s, config)

    boosted, fixed = run(cfg), run(cfg.replace(lr_boost=1.0))
    hist = [st.max_distance for st in boosted]
    lr, want = cfg.lr, []
    for it in range(1, len(boosted)):
        want.append(lr)
        lr = _boost_reference(lr, hist, it, cfg.lr_boost, cfg.lr_max, cfg.boost_window, cfg.boost_horizon,
                              cfg.stop_distance)
    assert boosted[0].lr is None and [st.lr for st in boosted[1:]] == pytest.approx(want, rel=1e-12)
    assert max(want) > cfg.lr, want  # the far drag was boosted at least once
    assert all(st.lr == cfg.lr for st in fixed[1:])
    first_boost = next(i for i, v in enumerate(want) if v > cfg.lr) + 1  # the first iteration at a higher rate
    for a, b in zip(boosted[:first_boost], fixed[:first_boost]):
        assert torch.equal(a.handles, b.handles)
    assert not torch.equal(boosted[first_boost].handles, fixed[first_boost].handles)  # its first step moves further
    assert not torch.equal(boosted[-1].mesh.verts, fixed[-1].mesh.verts)
    # a limit beyond the horizon does not change the run up to the shorter one's end
    longer = run(cfg.replace(max_iters=9))
    assert [st.lr for st in longer[1:len(boosted)]] == [st.lr for st in boosted[1:]]


def test_adaptive_rate_config_errors():
    with pytest.raises(EditError, match=r"^EditConfig.lr_boost must be a number >= 1 \(1: a fixed rate\), got 0.5$"):
        EditConfig(lr_boost=0.5)
    with pytest.raises(EditError, match=r"^EditConfig.boost_window must be a positive integer, got 0$"):
        EditConfig(boost_window=0)
    with pytest.raises(EditError, match=r"^EditConfig.lr_max must be a positive number, got nan$"):
        EditConfig(lr_max=float("nan"))
    with pytest.raises(EditError, match=r"^EditConfig.boost_margin must be a positive number, got 0$"):
        EditConfig(boost_margin=0)


# ----------------------------------------------------------------------------------------------- input checks


def test_bad_drag_inputs(chair):
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    with pytest.raises(EditError, match=r"^handles\[0\] is not finite: \[nan, 0.0, 0.0\]$"):
        s.set_drag([[math.nan, 0.0, 0.0]], [[0.0, 0.0, 0.0]])
    with pytest.raises(EditError, match=r"^2 handles but 1 targets: give one target per handle$"):
        s.set_drag(torch.stack([h, h]), t[None])
    with pytest.raises(EditError, match=r"^handles must be \(n, 3\) with n >= 1, got shape \(1, 2\)$"):
        s.set_drag([[0.0, 0.0]], [[0.0, 0.0, 0.0]])
    with pytest.raises(EditError, match=r"^target 0 at \(0.0000, 0.9000, 0.0000\) lies outside the generator's "
                                        r"volume \[\(-0.5000, -0.5000, -0.5000\), \(0.5000, 0.5000, 0.5000\)\]$"):
        s.set_drag(h[None], [[0.0, 0.9, 0.0]])
    far = h + torch.tensor([0.0, 0.2, 0.0])
    with pytest.raises(EditError, match=r"^handle 0 at \(.*\) is 0\.\d{4} from the surface \(snap tolerance 0.03\); "
                                        r"pick a point on the mesh$"):
        s.set_drag(far[None], t[None])
    assert s.handles is None and not s.can_undo  # nothing changed
    with pytest.raises(EditError, match=r"^no drag set: call set_drag\(handles, targets\) first$"):
        next(s.run(EditConfig()))
    with pytest.raises(EditError, match=r"^seed must be a non-negative integer, got -1$"):
        EditSession(chair, seed=-1)
    with pytest.raises(EditError, match=r"^give exactly one of seed= or ws=$"):
        EditSession(chair)
    wg, wt = chair.ws(0)
    with pytest.raises(EditError, match=r"^ws_geo contains NaN or infinite values$"):
        EditSession(chair, ws=(wg * math.nan, wt))


def test_snap_reports_distance(chair):
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    off = h + torch.tensor([0.0, 0.01, 0.0])
    snap = s.set_drag(off[None], t[None])
    m = s.mesh
    ref = trimesh.Trimesh(m.verts.numpy(), m.faces.numpy(), process=False)
    _, ref_d, _ = trimesh.proximity.closest_point(ref, off[None].numpy())
    assert snap.distances[0].item() == pytest.approx(ref_d[0], abs=1e-6)
    assert torch.allclose(s.handles, snap.snapped)


# ----------------------------------------------------------------------------------------------- the engine


def test_tracking_is_identity_on_unchanged_shape(chair):
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    drag = s._drag
    with torch.no_grad():
        planes = s.generator.synthesize(s._ws_geo, None).geo
        tracked = s._track_handles(drag, s._ws_geo, planes, EditConfig())
    assert torch.equal(tracked, drag.handles0)
    assert torch.equal(drag.off_surface, torch.zeros(1))


@pytest.mark.parametrize("method,iters", [("drag3d", 6), ("tow3d", 15)])
def test_handle_distance_falls(chair, method, iters):
    """The handle moves toward its target. ToW3D's balanced shove holds this drag (the top of the back, 0.05 up)
    almost still at the paper's rate (0.0495 after 10 iterations on the CPU), so it is given the adaptive rate's
    first boost (at iteration 10)."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    states = _run(s, config_for_method(method, max_iters=iters, hold_retry=False, **FAST))
    assert [st.iteration for st in states] == list(range(iters + 1))
    assert states[-1].stop_reason == "max_iters"
    d = [st.max_distance for st in states]
    assert d[0] == pytest.approx(0.05, abs=1e-6)
    assert d[-1] < d[0] - 0.003, d
    # the mesh follows: the highest vertex rises
    assert states[-1].mesh.verts[:, 1].max() > states[0].mesh.verts[:, 1].max() + 0.002
    assert states[0].losses["motion"] == 0.0 and states[1].losses["motion"] > 0.0


def test_sdf_part_of_the_drag_step_is_adams_step_on_its_gradient(chair):
    """The drag step's SDF part alone (w_motion 0) is Adam's first step on the gradient of
    n mean |S(h + q + d) - sg S(h + q)|, restated here with the public SDF query (the SDF of the edited tri-planes,
    decoded with the latent as it was): each optimised coordinate moves by lr g / (|g| + eps), and the decoder's rows
    of the latent, held by the term, do not move at all."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    cfg = config_for_method("drag3d", max_iters=1, w_motion=0.0, w_sdf=1.0)
    g = s.generator
    ws0, ws_tex = s.ws
    start = cfg.rows[0]
    param = ws0[:, start:].clone().requires_grad_(True)
    planes = g.synthesize(torch.cat([ws0[:, :start], param], 1), None).geo
    h0 = s.handles[0]
    d = (t - h0) / (t - h0).norm() * cfg.step_size
    q = h0 + lattice_offsets(cfg.patch_radius, cfg.patch_spacing)
    loss = (g.sdf(ws0, q + d, planes) - g.sdf(ws0, q, planes.detach())).abs().mean()
    (grad,) = torch.autograd.grad(loss, param)
    states = _run(s, cfg)
    assert states[1].losses["sdf"] == pytest.approx(loss.item(), rel=1e-5)
    assert states[1].losses["motion"] > 0.0  # measured, not optimised
    delta = s.ws[0][:, start:] - ws0[:, start:]
    expected = -cfg.lr * grad / (grad.abs() + 1e-8)
    clear = grad.abs() > 1e-4 * grad.abs().max()
    assert clear.sum() > 100
    torch.testing.assert_close(delta[clear], expected[clear], atol=2e-6, rtol=0)
    mlp = g.config.num_ws_geo_triplane - start
    assert mlp > 0 and torch.equal(grad[:, mlp:], torch.zeros_like(grad[:, mlp:]))
    assert torch.equal(delta[:, mlp:], torch.zeros_like(delta[:, mlp:]))


def test_step_min_keeps_the_drag_step_long_near_the_target_and_holds_a_reached_handle(chair):
    """Close to its target the motion step d is step_min long (not shortened to the remaining distance), while a
    handle already within the stop distance gets the fully shortened step: the first iteration is Adam's first step
    on the gradient of n mean |sg F(h + q) - F(h + q + d)| with those steps, restated with the public feature
    query (and differs from the loss with both steps shortened)."""
    s = EditSession(chair, seed=3)
    v = s.mesh.verts
    top, low = v[v[:, 1].argmax()], v[v[:, 1].argmin()]
    up = torch.tensor([0.0, 1.0, 0.0])
    s.set_drag(torch.stack([top, low]), torch.stack([top + 0.003 * up, low + 0.0005 * up]))
    cfg = config_for_method("drag3d", max_iters=1, w_sdf=0.0)
    assert cfg.step_min == 0.005 and cfg.stop_distance == 1e-3
    g = s.generator
    ws0, _ = s.ws
    start = cfg.rows[0]
    param = ws0[:, start:].clone().requires_grad_(True)
    planes = g.synthesize(torch.cat([ws0[:, :start], param], 1), None).geo
    h = s.handles.clone()
    u = (s.targets - h) / (s.targets - h).norm(dim=1, keepdim=True)
    dist = (s.targets - h).norm(dim=1)
    assert 0.0025 < float(dist[0]) < 0.0035 and float(dist[1]) < 1e-3
    q = lattice_offsets(cfg.patch_radius, cfg.patch_spacing)

    def loss_for(steps):
        qq = (h[:, None, :] + q[None]).reshape(-1, 3)
        qd = (h[:, None, :] + q[None] + (u * steps[:, None])[:, None, :]).reshape(-1, 3)
        return (g.sample_features(planes.detach(), qq)[0] - g.sample_features(planes, qd)[0]).abs().mean() * 2

    loss = loss_for(torch.stack([torch.tensor(0.005), dist[1]]))
    shortened = loss_for(dist)
    assert abs(loss.item() - shortened.item()) > 1e-3 * loss.item()  # the floor changes the step
    (grad,) = torch.autograd.grad(loss, param)
    states = _run(s, cfg)
    assert states[1].losses["motion"] == pytest.approx(loss.item(), rel=1e-5)
    delta = s.ws[0][:, start:] - ws0[:, start:]
    expected = -cfg.lr * grad / (grad.abs() + 1e-8)
    clear = grad.abs() > 1e-4 * grad.abs().max()
    assert clear.sum() > 100
    torch.testing.assert_close(delta[clear], expected[clear], atol=2e-6, rtol=0)


@pytest.mark.parametrize("part", ["motion", "sdf"])
def test_motion_anchor_blends_the_reference_patch_with_the_initial_handles(chair, part):
    """With motion_anchor a, a drag step after the handle has moved carries (1 - a) sg F(h + q) + a F_0(h_0 + q)
    (and the SDF part, the same blend of the SDFs) to h + q + d: after one iteration, the next run's first step
    is Adam's first step on the gradient of that loss, restated here with the public feature and SDF queries on
    the tracked handle, the latent after the first iteration and the drag's first shape."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    ws_first, _ = s.ws
    g = s.generator
    planes_first = g.synthesize(ws_first, None).geo
    h0 = s.handles[0].clone()
    a = 0.5
    weights = {"w_motion": 1.0, "w_sdf": 0.0} if part == "motion" else {"w_motion": 0.0, "w_sdf": 1.0}
    cfg = config_for_method("drag3d", max_iters=1, motion_anchor=a, **weights)
    _run(s, cfg)
    h1 = s.handles[0].clone()
    assert (h1 - h0).norm() > 1e-4  # the tracked handle moved, so the two references differ
    ws1, _ = s.ws
    start = cfg.rows[0]
    param = ws1[:, start:].clone().requires_grad_(True)
    planes = g.synthesize(torch.cat([ws1[:, :start], param], 1), None).geo
    d = (t - h1) / (t - h1).norm() * cfg.step_size
    q = lattice_offsets(cfg.patch_radius, cfg.patch_spacing)
    if part == "motion":
        ref = (1 - a) * g.sample_features(planes.detach(), h1 + q)[0] + a * g.sample_features(planes_first, h0 + q)[0]
        loss = (ref - g.sample_features(planes, h1 + q + d)[0]).abs().mean()
        ref0 = g.sample_features(planes.detach(), h1 + q)[0]
        loss_a0 = (ref0 - g.sample_features(planes, h1 + q + d)[0]).abs().mean()
    else:
        ref = (1 - a) * g.sdf(ws1, h1 + q, planes.detach()) + a * g.sdf(ws_first, h0 + q, planes_first)
        loss = (g.sdf(ws1, h1 + q + d, planes) - ref).abs().mean()
        loss_a0 = (g.sdf(ws1, h1 + q + d, planes) - g.sdf(ws1, h1 + q, planes.detach())).abs().mean()
    assert abs(loss.item() - loss_a0.item()) > 1e-3 * loss.item()  # the anchor changes the loss
    (grad,) = torch.autograd.grad(loss, param)
    states = _run(s, cfg)
    assert states[1].losses[part] == pytest.approx(loss.item(), rel=1e-5)
    delta = s.ws[0][:, start:] - ws1[:, start:]
    expected = -cfg.lr * grad / (grad.abs() + 1e-8)
    clear = grad.abs() > 1e-4 * grad.abs().max()
    assert clear.sum() > 100
    torch.testing.assert_close(delta[clear], expected[clear], atol=2e-6, rtol=0)


def test_shove_losses_zero_at_start_and_respond(chair):
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    states = _run(s, config_for_method("tow3d", max_iters=3, **FAST))
    l0 = states[0].losses
    assert l0["structure"] < 1e-6 and l0["semantic"] < 1e-5, l0
    assert states[-1].losses["structure"] > 1e-4 and states[-1].losses["semantic"] > 1e-4
    # the structure points were tracked (graph = structure points + the handle, constrained to the handle the
    # iteration's shove step used: the one tracked at the end of the previous iteration)
    assert states[-1].structure.shape == (FAST["n_structure"] + 1, 3)
    assert torch.allclose(states[-1].structure[-1], states[-2].handles[0], atol=1e-3)
    # baseline: modules off, their losses stay 0
    s.undo()
    s.set_drag(h[None], t[None])
    base = _run(s, config_for_method("drag3d", max_iters=2))
    assert all(st.losses["structure"] == 0.0 and st.losses["semantic"] == 0.0 for st in base)


def test_undo_restores_latent_exactly(chair):
    s = EditSession(chair, seed=5)
    ws0 = s.ws
    v = s.mesh.verts
    h = v[v[:, 0].argmax()]
    s.set_drag(h[None], (h + torch.tensor([0.04, 0.0, 0.0]))[None])
    _run(s, config_for_method("drag3d", max_iters=3))
    ws1 = s.ws
    assert not torch.equal(ws1[0], ws0[0])
    # a second drag from the edited shape, then two undos
    s.commit()
    v = s.mesh.verts
    h2 = v[v[:, 1].argmax()]
    s.set_drag(h2[None], (h2 + torch.tensor([0.0, 0.03, 0.0]))[None])
    _run(s, config_for_method("drag3d", max_iters=2))
    assert s.undo() and torch.equal(s.ws[0], ws1[0]) and torch.equal(s.ws[1], ws1[1])
    assert s.undo() and torch.equal(s.ws[0], ws0[0]) and torch.equal(s.ws[1], ws0[1])
    assert not s.undo()
    assert torch.equal(s.mesh.verts, load_default("chair").mesh(5).verts)


def test_stop_keeps_state(chair):
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    seen = []
    for st in s.run(config_for_method("drag3d", max_iters=50)):
        seen.append(st)
        if st.iteration == 2:
            s.stop()
    assert seen[-1].iteration == 3 and seen[-1].stop_reason == "stopped"
    assert torch.equal(s.mesh.verts, seen[-1].mesh.verts)
    # continuing the same drag resumes from there
    more = list(s.run(config_for_method("drag3d", max_iters=1)))
    assert [st.iteration for st in more] == [3, 4]


def test_reaching_the_target_stops(chair):
    s = EditSession(chair, seed=3)
    h, _ = _top_handle(s)
    s.set_drag(h[None], (h + torch.tensor([0.0, 0.0005, 0.0]))[None])
    states = _run(s, config_for_method("drag3d", max_iters=10))
    assert len(states) == 1 and states[0].stop_reason == "reached"


def test_keep_region_holds_features(chair):
    def run(keep):
        s = EditSession(chair, seed=3)
        h, t = _top_handle(s)
        s.set_drag(h[None], t[None])
        cfg = config_for_method("drag3d", max_iters=5, lr=5e-3, keep=keep)
        _run(s, cfg)
        region = KeepRegion.box((0.0, -0.3, 0.0), (0.25, 0.2, 0.25))
        pts = region.lattice(0.02)
        g = s.generator
        with torch.no_grad():
            f0 = g.sample_features(s._drag.planes0, pts)[0]
            f1 = g.sample_features(g.synthesize(s._ws_geo, None).geo, pts)[0]
        return (f1 - f0).abs().mean().item()

    free = run(None)
    held = run(KeepRegion.box((0.0, -0.3, 0.0), (0.25, 0.2, 0.25)))
    assert held < 0.5 * free, (held, free)


def test_surface_mesh_matches_full_mesh_and_gradients(chair):
    """The sparse differentiable mesh equals generator.mesh and carries the same gradient to the latent."""
    s = EditSession(chair, seed=3)
    g = s.generator
    wg = s._ws_geo.clone().requires_grad_(True)
    planes = g.synthesize(wg, s._ws_tex)
    full = g.mesh(wg, s._ws_tex, planes)
    w2 = s._ws_geo.clone().requires_grad_(True)
    sparse = s._extract(w2, g.synthesize(w2, s._ws_tex), grad=True)
    assert torch.equal(full.faces, sparse.faces)
    torch.testing.assert_close(sparse.verts, full.verts, atol=1e-6, rtol=0)
    torch.testing.assert_close(sparse.rgb, full.rgb, atol=1e-5, rtol=0)
    wv = torch.randn_like(full.verts)
    wc = torch.randn_like(full.rgb)
    (full.verts * wv).sum().add((full.rgb * wc).sum()).backward()
    (sparse.verts * wv).sum().add((sparse.rgb * wc).sum()).backward()
    torch.testing.assert_close(w2.grad, wg.grad, atol=1e-4 * wg.grad.abs().max().item(), rtol=1e-3)


def _track_reference(session, drag, ws_geo, planes_geo, config):
    """The tracker written handle by handle, one lattice level at a time (the engine's is batched)."""
    g = session.generator
    lo, hi = session.bounds()
    coarse = lattice_offsets(max(1, int(round(config.search_radius / config.search_step))), config.search_step)
    coarse = coarse[coarse.norm(dim=1) <= config.search_radius + 1e-9]
    levels = [coarse, lattice_offsets(4, config.search_step / 4), lattice_offsets(4, config.search_step / 16)]
    r, h = config.track_patch_radius, config.track_patch_spacing
    patch = [torch.tensor([i, j, k], dtype=torch.float32) * h
             for i in range(-r, r + 1) for j in range(-r, r + 1) for k in range(-r, r + 1)]
    out = []
    for i in range(drag.handles.shape[0]):
        p = drag.handles[i]
        desc0 = torch.cat([g.sample_features(drag.planes0, (drag.handles0[i] + o).clamp(lo, hi)[None])[0, 0]
                           for o in patch])
        for offs in levels:
            cand = (p[None] + offs.to(p)).clamp(lo, hi)
            desc = torch.cat([g.sample_features(planes_geo, (cand + o).clamp(lo, hi))[0] for o in patch], 1)
            score = (desc - desc0).abs().sum(-1)
            near = g.sdf(ws_geo, cand, planes_geo)[0, :, 0].abs() <= config.surface_band
            if near.any():
                score[~near] = math.inf
            p = cand[int(torch.argmin(score))]
        out.append(p)
    return torch.stack(out)


@pytest.mark.parametrize("patch_radius", [0, 1])
def test_batched_tracking_matches_per_handle_reference(chair, patch_radius):
    s = EditSession(chair, seed=3)
    v = s.mesh.verts
    hs = torch.stack([v[v[:, 1].argmax()], v[v[:, 0].argmin()]])
    s.set_drag(hs, hs + torch.tensor([0.0, 0.03, 0.0]))
    drag = s._drag
    ws = s._ws_geo.clone()
    ws[:, 4:] += 0.05 * torch.randn(ws[:, 4:].shape, generator=torch.Generator().manual_seed(1))  # a changed shape
    with torch.no_grad():
        planes = s.generator.synthesize(ws, None).geo
        cfg = EditConfig(track_project=0, track_patch_radius=patch_radius)
        got = s._track_handles(drag, ws, planes, cfg)
        want = _track_reference(s, drag, ws, planes, cfg)
        projected = s._track_handles(drag, ws, planes, cfg.replace(track_project=2))
        gap = drag.off_surface.clone()
        level = lambda p: (s.generator.sdf(ws, p, planes)[0, :, 0] - drag.sdf0).abs()  # noqa: E731
        before, after = level(got), level(projected)
    x = projected.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(s.generator.sdf(ws, x, planes)[0, :, 0].sum(), x)
    torch.testing.assert_close(gap, after / grad.norm(dim=1), rtol=1e-4, atol=1e-9)  # the gap left to the surface
    assert not torch.equal(got, drag.handles0)  # the shape changed, so the handles moved
    assert torch.allclose(got, want, atol=1e-6), (got, want)
    if patch_radius:  # the patch descriptor is not the point feature under another name
        with torch.no_grad():
            point = s._track_handles(drag, ws, planes, cfg.replace(track_patch_radius=0))
        assert not torch.allclose(got, point, atol=1e-4), (got, point)
    # the Newton steps put the tracked handles back on the handle's level set (they started up to the band off it)
    assert (after < 1e-4).all() and (after < before).all(), (before, after)
    assert ((projected - got).norm(dim=1) <= 2 * EditConfig().surface_band + 1e-6).all()


def test_tracker_gap_counts_against_reaching(chair):
    """A Newton step cut short by the cap leaves the handle off the surface: the gap is reported (against the
    step restated with autograd) and added to the state's distances, so a handle at its target but off the
    surface does not stop the run as reached."""
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    drag, g = s._drag, s.generator
    ws = s._ws_geo
    with torch.no_grad():
        planes = g.synthesize(ws, None).geo

    def sdf_grad(x):
        x = x.clone().requires_grad_(True)
        with torch.enable_grad():
            val = g.sdf(ws, x, planes)[0, :, 0]
            (grad,) = torch.autograd.grad(val.sum(), x)
        return val.detach(), grad

    _, n = sdf_grad(h[None])
    p = h[None] + 0.05 * n / n.norm()  # 0.05 off the surface along its gradient
    val, grad = sdf_grad(p)
    want = float((val - drag.sdf0).abs() / grad.norm()) - 0.01
    moved, gap = s._project_to_level(ws, planes, p, drag.sdf0, 0.01)
    assert want > 0.005  # the cap cut off a real part of the step
    assert float((moved - p).norm()) == pytest.approx(0.01, rel=1e-5)
    assert float(gap) == pytest.approx(want, rel=1e-4)
    _, full = s._project_to_level(ws, planes, p, drag.sdf0, 1.0)
    assert float(full) == 0.0
    drag.handles = drag.targets.clone()
    drag.off_surface = torch.tensor([0.004])
    st = s._state(0, drag, {}, None, 0.0)
    assert st.distances.tolist() == pytest.approx([0.004]) and s._reason(st.max_distance, EditConfig(), 1) is None
    drag.off_surface = torch.zeros(1)
    assert s._reason(s._state(0, drag, {}, None, 0.0).max_distance, EditConfig(), 1) == "reached"


def test_graphed_synthesis_is_eager_on_cpu(chair):
    from tow3d_warp.generator.graphs import GraphedSynthesis

    gs = GraphedSynthesis(chair.generator)
    ws_geo, ws_tex = chair.ws(3)
    w = ws_geo.clone().requires_grad_(True)
    got = gs(w, ws_tex)
    want = chair.generator.synthesize(ws_geo, ws_tex)
    assert torch.equal(got.geo, want.geo) and torch.equal(got.tex, want.tex)
    assert gs.stats == {"graphed": 0, "eager": 1, "captures": 0}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")
def test_graphed_synthesis_matches_eager_on_cuda():
    from tow3d_warp.generator.graphs import GraphedSynthesis

    model = load_default("chair", device="cuda:0")
    gen = model.generator
    gs = GraphedSynthesis(gen)
    ws_geo, ws_tex = model.ws(3)
    results = []
    for step in range(3):  # capture, then replays with new inputs; earlier outputs must stay valid
        base = ws_geo + 0.01 * step
        for use_tex in (False, True):
            w_g = base.clone().requires_grad_(True)
            w_e = base.clone().requires_grad_(True)
            got = gs(w_g, ws_tex if use_tex else None)
            want = gen.synthesize(w_e, ws_tex if use_tex else None)
            proj = torch.randn(got.geo.shape, device=got.geo.device, generator=torch.Generator("cuda:0").manual_seed(step))
            (gg,) = torch.autograd.grad((got.geo * proj).sum() + (got.tex.sum() if use_tex else 0), w_g)
            (ge,) = torch.autograd.grad((want.geo * proj).sum() + (want.tex.sum() if use_tex else 0), w_e)
            assert torch.allclose(got.geo, want.geo, atol=1e-3)
            assert torch.allclose(gg, ge, atol=1e-3 * max(1.0, float(ge.abs().max())))
            results.append((got.geo.detach(), want.geo.detach()))
    for got, want in results:
        assert torch.allclose(got, want, atol=1e-3)
    assert gs.stats["captures"] == 2 and gs.stats["graphed"] == 6 and not gs.disabled


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_far_jacobian_on_cuda_against_autograd():
    """The far-field metric's J on CUDA (batched passes, TF32 off inside) against autograd's vector-Jacobian
    products, as on the CPU above, and batch 1 against the default batch. With TF32 convolutions (torch's default
    on CUDA) a forward difference of 1e-3 is rounding: J of batch 1 and of batch 8 differed by 7 times J's norm on
    an H200 (twenty-second session)."""
    from tow3d_warp.edit import _ieee_float32

    model = load_default("chair", device="cuda:0")
    s = EditSession(model, seed=3)
    v = s.mesh.verts
    h = v[v[:, 1].argmax()]
    s.set_drag(h[None], (h + torch.tensor([0.0, 0.05, 0.0], device=h.device))[None])
    cfg = config_for_method("structure-only", **{**FAST, **METRIC})
    J = s.far_jacobian(cfg).double()
    J1 = s.far_jacobian(cfg, batch=1).double()
    assert J.shape[0] > 0 and float((J1 - J).norm() / J.norm()) < 0.05
    lattice, s0, r = s._hold_setup(s._drag, cfg)
    w = r.sqrt()[:, None].expand(s0.shape).reshape(-1)
    ws0 = s.ws[0]
    param = ws0[:, 12:].clone().requires_grad_(True)
    with _ieee_float32():
        far = model.generator.sdf(torch.cat([ws0[:, :12], param], 1), lattice).reshape(-1) * w
        gen = torch.Generator(device="cuda:0").manual_seed(1)
        for _ in range(3):
            u = torch.randn(far.shape[0], generator=gen, device=far.device)
            (vjp,) = torch.autograd.grad(far, param, u, retain_graph=True)
            assert float((J.T @ u.double() - vjp.reshape(-1).double()).norm() / vjp.norm()) < 0.05
    assert torch.backends.cudnn.allow_tf32 and torch.get_float32_matmul_precision() == "highest"  # put back


def _cuda_edit_eager_and_graphed(**config):
    """The CUDA whole-loop tests' edit (the chair of seed 3, its top vertex dragged 0.05 up; ToW3D with ``config``),
    run eager and with every graph: ((session, states) eager, (session, states) graphed)."""
    model = load_default("chair", device="cuda:0")
    runs = []
    for graphs in (False, True):
        s = EditSession(model, seed=3)
        v = s.mesh.verts
        h = v[v[:, 1].argmax()]
        s.set_drag(h[None], (h + torch.tensor([0.0, 0.05, 0.0], device=h.device))[None])
        runs.append((s, list(s.run(config_for_method("tow3d", cuda_graphs=graphs, **config), meshes=False))))
    return runs


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")
def test_edit_loop_graphs_match_eager_on_cuda():
    """A ToW3D edit on CUDA with every graph (synthesis, tracking, structure solve, encoder) against the same
    edit eager: the same drag (the first iteration's losses, computed from the same latent, and every iteration's
    handles), every graph captured and replayed, none dropped.

    Later losses are not compared: the loop is chaotic. Per-coordinate Adam's first step is lr sign(g) however
    small g is, so gradient noise far below float32's resolution of the largest entries flips the steps of the
    coordinates whose gradient is about 0. On the CPU, noise of 1e-6 of the largest gradient entry moved the
    semantic loss of iteration 3 from 0.134 to 0.163-0.197 and the structure loss of iteration 2 from 0.00070 to
    0.00063-0.00077; on CUDA the backward kernels' atomic adds (and TF32) are such noise. examples/loop_spread.py
    measured (H200, twenty-second session, eight runs with TF32 on and off): semantic losses at iteration 1 of
    0.077-0.088 eager and 0.082-0.270 graphed, at iteration 2 0.056 and 0.177 for two eager runs; structure losses
    0.00058-0.00086; every run's handles within 0.0023 of the first's. The test below compares the losses too, with
    an optimiser that does not amplify rounding."""
    # hold_retry off: a 4-iteration drag does not finish, and the retry would run 4 more from the first shape
    (se, eager), (sg, graphed) = _cuda_edit_eager_and_graphed(max_iters=4, hold_retry=False, far_metric=0.0)
    assert len(eager) == len(graphed) == 5
    for a, b in zip(eager, graphed):
        # a tracked handle may pick a neighbouring lattice candidate (0.004 apart); the drag step is 0.01
        torch.testing.assert_close(b.handles, a.handles, rtol=0, atol=5e-3)
        assert all(math.isfinite(x) for x in b.losses.values())
    # iteration 1's drag loss comes from the first latent in both (measured: 0.01505 in all four runs)
    assert graphed[1].losses["motion"] == pytest.approx(eager[1].losses["motion"], rel=1e-3)
    from tow3d_warp.graphs import graphed_module

    steps = [v for v in sg._steps.values()] + [sg._drag.setup["arap"]]
    for step in steps:
        assert not step.disabled and step.stats["replayed"] >= 3, step.name
    enc = graphed_module(sg._encoder, "image encoder")
    assert not enc.disabled and enc.stats["graphed"] >= 4
    assert not sg._graphed.disabled and sg._graphed.stats["graphed"] > 0
    assert all(not getattr(v, "stats", {}).get("replayed") for v in se._steps.values())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")
def test_edit_loop_graphs_match_eager_without_sign_steps_on_cuda():
    """The whole-loop comparison above with the far-field metric on, whose optimiser (ScalarAdam) steps along the
    gradient instead of lr sign(g), so that rounding is not amplified: the graphed and the eager edit must agree in
    the drag and structure losses of iterations 1 and 2, not only in the handles. Both run with TF32 off
    (``_ieee_float32``), so that the graphed encoder's TF32 rounding is not compared with the eager one's.

    Measured (H200, twenty-third session, examples/loop_spread.py with this edit, three runs of each; the first
    version of this test failed on the semantic loss): motion 0.0150543 at iteration 1 in every run, 0.01506-0.01508
    at iteration 2; structure 0.000136-0.000142 and 0.000122-0.000126 eager, 0.000139-0.000142 and
    0.000125-0.000126 graphed. The semantic loss is not stable enough to compare closely in any mode: at iteration
    1 eager 0.0019-0.0033 and graphed 0.0023-0.0034 with TF32 off (the CPU: 0.0018), eager 0.0072-0.0075 and
    graphed 0.0063-0.0069 with TF32 on, with the latent, the motion and structure losses the same to 5 digits. So
    it is only checked to be of the eager run's size (a graph replaying a stale render or embedding would give 0)."""
    from tow3d_warp.edit import _ieee_float32

    # METRIC's quick Jacobian, with the semantic term on
    with _ieee_float32():
        (_, eager), (_, graphed) = _cuda_edit_eager_and_graphed(max_iters=2, hold_retry=False, far_metric=0.1,
                                                                far_metric_empty=0.0, rows=(12, None),
                                                                hold_points=48)
    assert len(eager) == len(graphed) == 3
    for a, b in zip(eager[1:], graphed[1:]):
        torch.testing.assert_close(b.handles, a.handles, rtol=0, atol=5e-3)
        assert b.losses["motion"] == pytest.approx(a.losses["motion"], rel=1e-4 if b.iteration == 1 else 2e-3)
        assert b.losses["structure"] == pytest.approx(a.losses["structure"], rel=0.1)
        assert a.losses["semantic"] / 3 < b.losses["semantic"] < 3 * a.losses["semantic"]


def test_value_checks_are_on_between_iterations(chair):
    """The loop skips the ops' value checks of its own intermediates (ops._bridge.skip_value_checks) only while an
    iteration computes: at every yield, the caller's own op calls are checked again."""
    from tow3d_warp.ops import _bridge, sample_triplane

    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    s.set_drag(h[None], t[None])
    planes = torch.zeros(3, 4, 4, 2)
    bad = torch.tensor([[0.0, float("nan"), 0.0]])
    seen = 0
    for state in s.run(config_for_method("tow3d", max_iters=2, n_views=2, view_resolution=64, hold_retry=False,
                                         far_metric=0.0)):
        assert not _bridge._SKIP_VALUE_CHECKS.get()
        with pytest.raises(ValueError, match="points contains NaN or Inf values"):
            sample_triplane(planes, bad)
        seen += 1
    assert seen == 3


def test_structure_free_radius_weights(chair):
    from tow3d_warp.edit import _path_falloff

    g = torch.Generator().manual_seed(4)
    pts = torch.rand(200, 3, generator=g) - 0.5
    starts = torch.tensor([[0.0, 0.3, 0.0], [-0.2, -0.4, 0.1]])
    ends = starts + torch.tensor([[0.0, 0.1, -0.05], [0.0, 0.0, 0.08]])
    r = 0.12
    w = _path_falloff(pts, starts, ends, r)
    d = _path_distance_reference(pts, starts, ends)
    assert np.allclose(w.numpy(), np.clip((d - r) / r, 0.0, 1.0), atol=1e-4)
    assert (w == 0).any() and (w == 1).any() and ((w > 0) & (w < 1)).any()
    assert _path_falloff(pts, starts, ends, 0.0) is None
    with pytest.raises(EditError, match=r"structure_free_radius 5 frees every structure point"):
        _path_falloff(pts, starts, ends, 5.0)
    # in the engine: freed structure points do not enter L_geo
    s = EditSession(chair, seed=3)
    h, t_ = _top_handle(s)
    s.set_drag(h[None], t_[None])
    cfg = EditConfig(structure=True, semantic=False, n_structure=64, structure_free_radius=0.1)
    s._prepare(s._drag, cfg, None)
    w = s._drag.setup["structure_weights"]
    assert w is not None and (w == 0).any() and (w > 0).any()
    with torch.no_grad():
        planes = s.generator.synthesize(s._ws_geo, None).geo
        drag = s._drag
        base = float(s._structure_loss(drag, planes, cfg))
        freed = int((w == 0).nonzero()[0])
        drag.pf0 = drag.pf0.clone()
        drag.pf0[freed] += 1.0  # a large feature change at a freed point
        assert float(s._structure_loss(drag, planes, cfg)) == pytest.approx(base, abs=1e-7)
        kept = int((w == 1).nonzero()[0])
        drag.pf0[kept] += 1.0
        assert float(s._structure_loss(drag, planes, cfg)) > base + 1e-3


def test_shove_balance_in_the_loop(chair, monkeypatch):
    """"norm" routes ToW3D's shove step through balanced_gradient (once an iteration, the structure and semantic
    terms with their weights); "sum" does not; a one-term variant is the same either way, bit for bit."""
    import tow3d_warp.edit as edit

    calls = []
    real = edit.balanced_gradient

    def spy(terms, param, extra=None):
        calls.append(([w for w, _ in terms], extra is None))
        return real(terms, param, extra)

    monkeypatch.setattr(edit, "balanced_gradient", spy)
    s = EditSession(chair, seed=3)
    h, t = _top_handle(s)
    latents = {}
    for method, balance in (("tow3d", "norm"), ("tow3d", "sum"), ("structure-only", "norm"),
                            ("structure-only", "sum")):
        s.set_drag(h[None], t[None])
        calls.clear()
        _run(s, config_for_method(method, max_iters=2, shove_balance=balance, w_sem=0.5, hold_retry=False, **FAST))
        assert calls == ([([1.0, 0.5], True)] * 2 if (method, balance) == ("tow3d", "norm") else []), calls
        latents[method, balance] = s.ws[0].clone()
        s.undo()
    assert torch.equal(latents["structure-only", "norm"], latents["structure-only", "sum"])
    assert not torch.allclose(latents["tow3d", "norm"], latents["tow3d", "sum"], atol=1e-6)
