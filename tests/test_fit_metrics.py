"""tow3d_warp.metrics against independent references (scipy cKDTree, trimesh, analytic cases) and
tow3d_warp.fit.fit_latent on the shipped chair model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tow3d_warp.metrics import (
    chamfer_l1,
    connected_components,
    hausdorff,
    nn_distances,
    normal_consistency,
    sample_surface,
    surface_metrics,
    watertight,
)

cKDTree = pytest.importorskip("scipy.spatial").cKDTree
trimesh = pytest.importorskip("trimesh")


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread for this module (brute-force NN blocks and the fits are slower with more on a shared CPU);
    the previous setting is restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _rand(n, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * scale


def _sphere_dirs(n, seed):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return d / d.norm(dim=1, keepdim=True)


# --------------------------------------------------------------------------------------------------------------
# point-set metrics


@pytest.mark.parametrize("na,nb", [(1, 1), (1500, 700), (2049, 3000)])
def test_point_metrics_match_ckdtree(na, nb):
    a, b = _rand(na, 1), _rand(nb, 2, 0.7)
    an, bn = torch.randn(na, 3, dtype=torch.float64), torch.randn(nb, 3, dtype=torch.float64)
    A, B = a.numpy(), b.numpy()
    d_ab, i_ab = cKDTree(B).query(A)
    d_ba, i_ba = cKDTree(A).query(B)
    assert chamfer_l1(a, b) == pytest.approx(0.5 * (d_ab.mean() + d_ba.mean()), rel=1e-9, abs=1e-12)
    assert hausdorff(a, b) == pytest.approx(max(d_ab.max(), d_ba.max()), rel=1e-9, abs=1e-12)
    NA = an.numpy() / np.linalg.norm(an.numpy(), axis=1, keepdims=True)
    NB = bn.numpy() / np.linalg.norm(bn.numpy(), axis=1, keepdims=True)
    ref_nc = 0.5 * (np.abs((NA * NB[i_ab]).sum(1)).mean() + np.abs((NB * NA[i_ba]).sum(1)).mean())
    assert normal_consistency(a, an, b, bn) == pytest.approx(ref_nc, rel=1e-9)
    m = surface_metrics(a, an, b, bn)
    assert m["chamfer_l1"] == pytest.approx(chamfer_l1(a, b), rel=1e-12)
    assert m["accuracy"] == pytest.approx(d_ab.mean(), rel=1e-9)
    assert m["completeness"] == pytest.approx(d_ba.mean(), rel=1e-9)
    dist, idx = nn_distances(a, b, chunk=97)  # a chunk size that does not divide N
    np.testing.assert_allclose(dist.numpy(), d_ab, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(idx.numpy(), i_ab)


def test_metrics_of_float32_numpy_and_identical_sets():
    a = _rand(500, 3).float()
    assert chamfer_l1(a, a) == 0.0 and hausdorff(a, a) == 0.0
    assert chamfer_l1(a.numpy(), a.numpy() + np.float32(0.01) * np.array([1, 0, 0], np.float32)) == \
        pytest.approx(0.01, abs=1e-6)
    assert normal_consistency(a, a, a, -a) == pytest.approx(1.0)  # orientation does not count


def test_concentric_spheres():
    r1, r2 = 0.3, 0.38
    d = _sphere_dirs(4000, 0)
    # the same directions on both: every nearest neighbour is radial, so both metrics equal |r1 - r2| exactly
    assert chamfer_l1(r1 * d, r2 * d) == pytest.approx(r2 - r1, rel=1e-9)
    assert hausdorff(r1 * d, r2 * d) == pytest.approx(r2 - r1, rel=1e-9)
    assert normal_consistency(r1 * d, d, r2 * d, d) == pytest.approx(1.0, abs=1e-12)
    # independent samples: ~|r1 - r2| (the sampling adds a little: NN distances are never below the gap)
    a, b = r1 * _sphere_dirs(6000, 1), r2 * _sphere_dirs(6000, 2)
    cd, hd = chamfer_l1(a, b), hausdorff(a, b)
    assert r2 - r1 <= cd < (r2 - r1) * 1.03
    assert r2 - r1 <= hd < (r2 - r1) * 1.4
    # the same from meshes: icospheres sampled by area
    s1, s2 = trimesh.creation.icosphere(4, radius=r1), trimesh.creation.icosphere(4, radius=r2)
    p1, n1 = sample_surface(torch.tensor(s1.vertices), torch.tensor(s1.faces), 6000, seed=0)
    p2, n2 = sample_surface(torch.tensor(s2.vertices), torch.tensor(s2.faces), 6000, seed=1)
    assert chamfer_l1(p1, p2) == pytest.approx(r2 - r1, rel=0.03)
    assert normal_consistency(p1, n1, p2, n2) > 0.999


# --------------------------------------------------------------------------------------------------------------
# surface sampling


def test_sample_surface_area_weighted_deterministic_and_on_faces():
    # two triangles of areas 0.5 and 1.5 in the z = 0 plane, both facing +z
    verts = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 1, 0]], dtype=torch.float32)
    faces = torch.tensor([[0, 1, 2], [3, 4, 5]])
    p, n = sample_surface(verts, faces, 40000, seed=3)
    assert p.shape == (40000, 3) and n.shape == (40000, 3) and p.dtype == torch.float32
    p2, n2 = sample_surface(verts, faces, 40000, seed=3)
    assert torch.equal(p, p2) and torch.equal(n, n2)
    assert not torch.equal(p, sample_surface(verts, faces, 40000, seed=4)[0])
    second = p[:, 0] >= 2
    assert second.float().mean().item() == pytest.approx(0.75, abs=0.01)
    torch.testing.assert_close(n, torch.tensor([[0.0, 0.0, 1.0]]).expand_as(n))
    first = p[~second]
    assert bool((first[:, :2] >= 0).all()) and bool((first[:, 0] + first[:, 1] <= 1 + 1e-6).all())
    # uniform within a triangle: the mean is the centroid
    torch.testing.assert_close(first.mean(0), torch.tensor([1 / 3, 1 / 3, 0.0]), atol=0.01, rtol=0)


def test_sample_surface_box_normals_point_outwards():
    box = trimesh.creation.box(extents=(0.4, 0.2, 0.6))
    p, n = sample_surface(box.vertices, box.faces, 5000, seed=0)
    assert p.dtype == torch.float64
    assert bool(((p * n).sum(1) > 0).all())  # centred box: outward normals point away from the origin
    torch.testing.assert_close(n.norm(dim=1), torch.ones(5000, dtype=torch.float64))
    # points lie on the box surface
    half = torch.tensor([0.2, 0.1, 0.3], dtype=torch.float64)
    assert bool(((p.abs() - half).abs().min(dim=1).values < 1e-12).all())


# --------------------------------------------------------------------------------------------------------------
# topology


def _tm_closed(m):
    return bool(m.is_watertight and m.is_winding_consistent)


def test_watertight_against_trimesh():
    box = trimesh.creation.box()
    assert watertight(box.vertices, box.faces) is True and _tm_closed(box)
    open_box = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)
    assert watertight(open_box.vertices, open_box.faces) is False and not _tm_closed(open_box)
    flipped = box.faces.copy()
    flipped[0] = flipped[0, ::-1]
    fb = trimesh.Trimesh(box.vertices, flipped, process=False)
    assert watertight(fb.vertices, fb.faces) is False and not _tm_closed(fb)
    # a duplicated face: three faces on its edges
    dup = trimesh.Trimesh(box.vertices, np.concatenate([box.faces, box.faces[:1]]), process=False)
    assert watertight(dup.vertices, dup.faces) is False and not _tm_closed(dup)
    sphere = trimesh.creation.icosphere(3)
    assert watertight(torch.tensor(sphere.vertices), torch.tensor(sphere.faces)) is True


def test_connected_components_against_trimesh():
    a = trimesh.creation.box()
    b = trimesh.creation.icosphere(2)
    b.apply_translation([3, 0, 0])
    c = trimesh.creation.box()
    c.apply_translation([0, 5, 0])
    both = trimesh.util.concatenate([a, b, c])
    assert connected_components(both.vertices, both.faces) == 3 == len(both.split(only_watertight=False))
    assert connected_components(a.vertices, a.faces) == 1
    # unused vertices do not count
    v = np.concatenate([a.vertices, [[9.0, 9.0, 9.0]]])
    assert connected_components(v, a.faces) == 1


def test_generated_mesh_topology_matches_trimesh():
    from tow3d_warp.models import available, load_default

    if "chair" not in available():
        pytest.skip("the default chair model is not shipped")
    mesh = load_default("chair").mesh(0)
    tm = trimesh.Trimesh(mesh.verts.numpy(), mesh.faces.numpy(), process=False)
    assert watertight(mesh.verts, mesh.faces) == _tm_closed(tm)
    assert connected_components(mesh.verts, mesh.faces) == len(tm.split(only_watertight=False))


# --------------------------------------------------------------------------------------------------------------
# input checks


def test_metric_input_errors():
    a = _rand(10, 0)
    with pytest.raises(ValueError, match=r"a_pts must have shape \(N, 3\)"):
        chamfer_l1(a[:, :2], a)
    with pytest.raises(ValueError, match="b_pts is empty"):
        chamfer_l1(a, a[:0])
    bad = a.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="b_pts contains NaN"):
        hausdorff(a, bad)
    with pytest.raises(ValueError, match="one normal per point"):
        normal_consistency(a, a[:5], a, a)
    with pytest.raises(ValueError, match="zero-length normal"):
        normal_consistency(a, torch.zeros_like(a), a, a)
    with pytest.raises(ValueError, match="chunk must be"):
        chamfer_l1(a, a, chunk=0)
    with pytest.raises(TypeError, match="real numbers"):
        chamfer_l1(torch.ones(4, 3, dtype=torch.bool), a)
    box = trimesh.creation.box()
    v, f = torch.tensor(box.vertices), torch.tensor(box.faces)
    with pytest.raises(ValueError, match="faces is empty"):
        sample_surface(v, f[:0], 10)
    with pytest.raises(ValueError, match="verts is empty"):
        watertight(v[:0], f)
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 8\)"):
        watertight(v, f + 1)
    with pytest.raises(TypeError, match="integer"):
        connected_components(v, f.double())
    with pytest.raises(ValueError, match="n must be an int >= 1"):
        sample_surface(v, f, 0)
    with pytest.raises(ValueError, match="seed must be"):
        sample_surface(v, f, 5, seed=-1)
    with pytest.raises(ValueError, match="zero surface area"):
        sample_surface(torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), 5)
    vn = v.clone()
    vn[0, 0] = float("inf")
    with pytest.raises(ValueError, match="verts contains NaN or Inf"):
        sample_surface(vn, f, 5)


# --------------------------------------------------------------------------------------------------------------
# latent fitting


@pytest.fixture(scope="module")
def chair_model():
    from tow3d_warp.models import available, load_default

    if "chair" not in available():
        pytest.skip("the default chair model is not shipped")
    return load_default("chair")


def _surface_of(shape, n, seed):
    tm = shape.mesh(resolution=96)
    return sample_surface(tm.vertices, tm.faces, n, seed=seed)


def test_fit_latent_reduces_sdf_loss_and_chamfer(chair_model):
    from tow3d_warp.data import make_shape
    from tow3d_warp.fit import FitResult, fit_latent, prepare_target, target_sdf_loss

    m = chair_model
    name = m.shape_names[0]
    assert name == "chair-seed0"  # training shape 0 is procedural seed 0
    target = prepare_target(make_shape("chair", 0), seed=0)
    start = fit_latent(m, target, steps=0)  # the initial latent: w_avg in every row
    torch.testing.assert_close(start.ws_geo[0], m.generator.mapping_geo.w_avg.expand_as(start.ws_geo[0]))
    res = fit_latent(m, target, steps=60, seed=0)
    assert isinstance(res, FitResult) and res.mode == "w+" and len(res.losses) == 60
    assert res.ws_geo.shape == start.ws_geo.shape and res.ws_tex.shape == start.ws_tex.shape
    assert not res.ws_geo.requires_grad
    assert np.mean(res.sdf_losses[-10:]) < np.mean(res.sdf_losses[:5])
    assert np.mean(res.rgb_losses[-10:]) < np.mean(res.rgb_losses[:5])
    l0, l1 = target_sdf_loss(m, start.ws_geo, target), target_sdf_loss(m, res.ws_geo, target)
    assert l1 < 0.8 * l0
    ref_p, _ = _surface_of(target.shape, 5000, 1)
    cds = []
    for r in (start, res):
        mesh = r.mesh(m)
        p, _ = sample_surface(mesh.verts, mesh.faces, 5000, seed=0)
        cds.append(chamfer_l1(p, ref_p))
    assert cds[1] < 0.8 * cds[0], cds
    # deterministic for a seed
    again = fit_latent(m, target, steps=5, seed=3)
    torch.testing.assert_close(again.ws_geo, fit_latent(m, target, steps=5, seed=3).ws_geo)


@pytest.mark.parametrize("mode", ["w", "z"])
def test_fit_latent_other_modes(chair_model, mode):
    from tow3d_warp.data import make_shape
    from tow3d_warp.fit import fit_latent, prepare_target

    target = prepare_target(make_shape("chair", 1000), n_pool=8192)
    res = fit_latent(chair_model, target, steps=15, mode=mode)
    assert np.mean(res.sdf_losses[-5:]) < res.sdf_losses[0]
    rows = res.ws_geo[0]
    torch.testing.assert_close(rows, rows[:1].expand_as(rows))  # one w shared by every row
    assert (res.z_geo is not None) == (mode == "z")


def test_fit_latent_trimesh_and_samples_targets(chair_model):
    from tow3d_warp.data import SDFSamples
    from tow3d_warp.fit import fit_latent, prepare_target

    box = trimesh.creation.box(extents=(2.0, 1.0, 1.0))  # outside the world box: needs normalize
    with pytest.raises(ValueError, match="normalize=True"):
        prepare_target(box)
    tgt = prepare_target(box, normalize=True, n_pool=4096)
    assert not tgt.has_color and tgt.points.shape == (4096, 3)
    # the normalised box spans 0.9 x 0.45 x 0.45: its centre is inside, the corner region outside
    assert float(tgt.shape.sdf_and_color(torch.zeros(1, 3))[0]) == pytest.approx(0.225, abs=1e-4)
    res = fit_latent(chair_model, tgt, steps=3)
    assert res.rgb_losses == (0.0, 0.0, 0.0)
    torch.testing.assert_close(res.ws_tex[0], chair_model.generator.mapping.w_avg.expand_as(res.ws_tex[0]))
    with pytest.raises(ValueError, match="has no colours"):
        fit_latent(chair_model, tgt, steps=1, color=True)
    coloured = box.copy()
    coloured.visual.vertex_colors = np.tile([200, 30, 30, 255], (len(box.vertices), 1))
    assert prepare_target(coloured, normalize=True, n_pool=1024).has_color
    pts = torch.rand(2000, 3) - 0.5
    sdf = 0.3 - pts.norm(dim=1)  # a sphere of radius 0.3, positive inside
    samples = SDFSamples(pts, sdf, torch.full((2000, 3), 0.5))
    res = fit_latent(chair_model, samples, steps=3, n_points=256)
    assert len(res.losses) == 3


def test_fit_latent_errors(chair_model):
    from tow3d_warp.data import make_shape
    from tow3d_warp.fit import fit_latent, prepare_target

    target = prepare_target(make_shape("chair", 1000), n_pool=1024)
    with pytest.raises(TypeError, match="TrainedModel"):
        fit_latent("chair", target)
    with pytest.raises(TypeError, match="target must be"):
        fit_latent(chair_model, 42)
    with pytest.raises(ValueError, match="mode must be one of"):
        fit_latent(chair_model, target, mode="zz")
    with pytest.raises(ValueError, match="steps must be an int >= 0"):
        fit_latent(chair_model, target, steps=-1)
    with pytest.raises(ValueError, match="lr must be a finite number > 0"):
        fit_latent(chair_model, target, lr=0.0)
    with pytest.raises(ValueError, match="lr must be"):
        fit_latent(chair_model, target, lr=math.nan)
    with pytest.raises(ValueError, match="n_points must be"):
        fit_latent(chair_model, target, n_points=1)
    with pytest.raises(ValueError, match="init geo must have shape"):
        fit_latent(chair_model, target, steps=1, init=(torch.zeros(1, 3, 64), torch.zeros(1, 7, 64)))
    ws = chair_model.training_ws(0)
    with pytest.raises(ValueError, match="rows are all equal"):
        fit_latent(chair_model, target, steps=1, mode="w", init=(ws[0] + torch.randn_like(ws[0]), ws[1]))
    res = fit_latent(chair_model, target, steps=1, init=ws)  # a training code as the start
    assert res.ws_geo.shape == ws[0].shape
    with pytest.raises(ValueError, match="no faces"):
        prepare_target(trimesh.Trimesh(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64), process=False))
    nan_box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    nan_box.vertices[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN or Inf"):
        prepare_target(nan_box)
