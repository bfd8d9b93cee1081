"""mesh_sdf (Warp) against its brute-force torch reference, trimesh, and an analytic sphere; colours; bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tow3d_warp.ops.sdf import MeshSDF, mesh_sdf, mesh_sdf_torch, winding_number_torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The brute-force reference runs many small chunked ops; on a shared 2-core machine two torch threads made
    them about 5x slower than one (thread hand-off under contention). One thread keeps this file well under 15 s."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def _open_box():
    """A box with its +y face removed (10 triangles): not watertight, inside still well defined by winding number."""
    box = trimesh.creation.box(extents=(0.6, 0.5, 0.4))
    keep = box.triangles_center[:, 1] < 0.24
    return box.vertices, box.faces[keep]


def _icosphere(radius=0.35, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return m.vertices, m.faces


def _points(n, dtype, seed=0, half=0.5):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1) * half


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", ["open_box", "icosphere", "open_icosphere"])
def test_matches_torch_reference(device, dtype, shape):
    if shape == "open_box":
        v, f = _open_box()
    else:
        v, f = _icosphere(subdivisions=2)
        if shape == "open_icosphere":
            m = trimesh.Trimesh(v, f, process=False)
            f = f[m.triangles_center[:, 1] < 0.25]  # a cap cut off
    verts = torch.tensor(v, dtype=dtype)
    faces = torch.tensor(f, dtype=torch.int64)
    colors = torch.rand(verts.shape[0], 3, generator=torch.Generator().manual_seed(3), dtype=dtype)
    pts = _points(2000, dtype)
    sdf, closest, rgb = mesh_sdf(verts.to(device), faces.to(device), pts.to(device), colors.to(device))
    assert sdf.device == pts.to(device).device and sdf.dtype == dtype and rgb.shape == (2000, 3)
    sdf, closest, rgb = sdf.cpu(), closest.cpu(), rgb.cpu()
    ref_sdf, ref_closest, ref_rgb = mesh_sdf_torch(verts, faces, pts, colors)
    tol = 1e-5 if dtype == torch.float32 else 1e-7  # the closest face is chosen in float32 either way
    torch.testing.assert_close(sdf.abs(), ref_sdf.abs(), atol=tol, rtol=0)
    # signs: Warp's fast winding number vs the exact one; only points whose exact winding number is within its
    # approximation error of 0.5 may differ
    wn = winding_number_torch(verts.double(), faces, pts.double())
    clear = (wn - 0.5).abs() > 0.01
    assert bool((torch.sign(sdf) == torch.sign(ref_sdf))[clear].all())
    assert (~clear).sum() < 30
    # closest points / colours agree wherever the nearest face is unique (ties: same distance, another point)
    same = (closest - ref_closest).norm(dim=1) < (1e-6 if dtype == torch.float32 else 1e-10)
    assert same.float().mean() > 0.95
    torch.testing.assert_close(rgb[same], ref_rgb[same], atol=1e-4 if dtype == torch.float32 else 1e-8, rtol=0)
    # the closest point lies at the reported distance
    torch.testing.assert_close((pts - closest).norm(dim=1), sdf.abs(), atol=tol, rtol=0)


def test_unsigned_distance_matches_trimesh(device):
    v, f = _icosphere(0.3, 2)
    mesh = trimesh.Trimesh(v, f, process=False)
    pts = _points(4000, torch.float64, seed=5)
    sdf, closest, _ = mesh_sdf(torch.tensor(v).to(device), torch.tensor(f).to(device), pts.to(device))
    ref_closest, ref_dist, _ = trimesh.proximity.closest_point(mesh, pts.numpy())
    np.testing.assert_allclose(sdf.abs().cpu().numpy(), ref_dist, atol=1e-7)
    np.testing.assert_allclose((closest.cpu() - pts).norm(dim=1).numpy(), ref_dist, atol=1e-7)


def test_sign_matches_trimesh_contains_on_watertight_mesh(device):
    # a watertight, non-convex mesh with a through hole
    mesh = trimesh.creation.annulus(r_min=0.15, r_max=0.4, height=0.3, sections=48)
    assert mesh.is_watertight
    pts = _points(4000, torch.float64, seed=7)
    sdf, _, _ = mesh_sdf(torch.tensor(mesh.vertices).to(device), torch.tensor(mesh.faces).to(device), pts.to(device))
    sdf = sdf.cpu()
    inside = mesh.contains(pts.numpy())
    far = sdf.abs() > 1e-6  # contains() is a ray test: leave points on the surface out
    assert 0.1 < inside.mean() < 0.5
    np.testing.assert_array_equal((sdf > 0).numpy()[far.numpy()], inside[far.numpy()])


def test_analytic_sphere(device):
    r = 0.3
    v, f = _icosphere(r, 5)  # 20480 faces: the faceting error is below 1e-3 of r
    pts = _points(5000, torch.float64, seed=9)
    sdf, closest, _ = mesh_sdf(torch.tensor(v).to(device), torch.tensor(f).to(device), pts.to(device))
    exact = r - pts.norm(dim=1)  # positive inside
    # the inscribed polyhedron is inside the sphere: sdf <= exact, by at most the largest gap between a face's
    # plane and the sphere
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    sagitta = float((r - np.abs((n / np.linalg.norm(n, axis=1, keepdims=True) * tri[:, 0]).sum(1))).max())
    assert sagitta < 1e-3 * r
    err = exact - sdf.cpu()
    assert float(err.max()) <= sagitta and float(err.min()) > -1e-7
    assert float((closest.cpu().norm(dim=1) - r).abs().max()) <= sagitta


def test_colors_at_vertices_are_vertex_colors(device):
    v, f = _open_box()
    verts = torch.tensor(v, dtype=torch.float32)
    used = np.unique(f)
    colors = torch.rand(verts.shape[0], 3, generator=torch.Generator().manual_seed(1))
    sdf, closest, rgb = mesh_sdf(verts.to(device), torch.tensor(f).to(device), verts[used].to(device),
                                 colors.to(device))
    assert float(sdf.abs().max()) < 1e-6
    torch.testing.assert_close(closest.cpu(), verts[used], atol=1e-6, rtol=0)
    torch.testing.assert_close(rgb.cpu(), colors[used], atol=1e-6, rtol=0)
    # and a face centre gets the mean of its three vertex colours
    centre = verts[f[3]].mean(0, keepdim=True)
    _, _, rgb = mesh_sdf(verts, torch.tensor(f), centre, colors)
    torch.testing.assert_close(rgb[0], colors[f[3]].mean(0), atol=1e-6, rtol=0)


def test_mesh_sdf_object_reuse_and_no_grad(device):
    v, f = _icosphere(0.3, 2)
    verts = torch.tensor(v, dtype=torch.float32, device=device, requires_grad=True)
    query = MeshSDF(verts, torch.tensor(f, device=device))
    assert not query.has_colors
    pts = _points(100, torch.float32).to(device).requires_grad_(True)
    a, _, rgb = query(pts)
    b, _, _ = query(pts)
    assert rgb is None and not a.requires_grad
    torch.testing.assert_close(a, b)
    empty, closest, _ = query(torch.zeros(0, 3, device=device))
    assert empty.shape == (0,) and closest.shape == (0, 3)


def test_solid_sign_fills_closed_cavities(device):
    """A thick-walled hollow box (outer walls facing out, cavity walls facing into the cavity): the winding number
    (1 - 1 = 0 in the cavity) calls the cavity outside, ``sign="solid"`` calls it inside; elsewhere they agree."""
    outer = trimesh.creation.box(extents=(0.8, 0.6, 0.7))
    inner = trimesh.creation.box(extents=(0.5, 0.3, 0.4))
    inner.invert()
    v = np.concatenate([outer.vertices, inner.vertices])
    f = np.concatenate([outer.faces, inner.faces + len(outer.vertices)])
    verts, faces = torch.tensor(v, device=device), torch.tensor(f, device=device)
    pts = _points(3000, torch.float64, seed=11, half=0.6)
    a = pts.abs()
    in_cavity = ((a[:, 0] < 0.25) & (a[:, 1] < 0.15) & (a[:, 2] < 0.2)).to(device)
    in_wall = ((a[:, 0] < 0.4) & (a[:, 1] < 0.3) & (a[:, 2] < 0.35)).to(device) & ~in_cavity
    winding, _, _ = mesh_sdf(verts, faces, pts.to(device))
    solid, _, _ = mesh_sdf(verts, faces, pts.to(device), sign="solid")
    assert in_cavity.sum() > 50 and in_wall.sum() > 200
    assert bool((winding[in_cavity] < 0).all()) and bool((solid[in_cavity] > 0).all())
    assert bool((winding[in_wall] > 0).all()) and bool((solid[in_wall] > 0).all())
    outside = ~(in_cavity | in_wall)
    assert bool((winding[outside] < 0).all()) and bool((solid[outside] < 0).all())
    torch.testing.assert_close(solid.abs(), winding.abs())
    # an open box stays open where the opening lets rays out, and keeps the winding number's inside
    v, f = _open_box()
    pts = _points(2000, torch.float64, seed=12)
    w, _, _ = mesh_sdf(torch.tensor(v).to(device), torch.tensor(f).to(device), pts.to(device))
    s, _, _ = mesh_sdf(torch.tensor(v).to(device), torch.tensor(f).to(device), pts.to(device), sign="solid")
    assert bool((s[w > 0] > 0).all())
    in_box = (pts.abs() < torch.tensor([0.3, 0.25, 0.2])).all(1).to(device)
    assert bool((s[~in_box] < 0).all())  # nothing outside the box is filled


@pytest.mark.parametrize(
    "verts, faces, points, colors, error, message",
    [
        ((4, 2), None, (5, 3), None, ValueError, r"verts must have shape \(V, 3\), got \(4, 2\)"),
        ((4, 3), (2, 4), (5, 3), None, ValueError, r"faces must have shape \(F, 3\), got \(2, 4\)"),
        ((4, 3), (0, 3), (5, 3), None, ValueError, r"faces must hold at least one triangle, got shape \(0, 3\)"),
        ((4, 3), None, (5, 2), None, ValueError, r"points must have shape \(N, 3\), got \(5, 2\)"),
        ((4, 3), None, (5, 3), (3, 3), ValueError, r"vertex_colors must have shape \(4, 3\), got \(3, 3\)"),
    ],
)
def test_rejects_bad_shapes(verts, faces, points, colors, error, message):
    f = torch.tensor([[0, 1, 2], [0, 2, 3]]) if faces is None else torch.zeros(faces, dtype=torch.int64)
    c = None if colors is None else torch.zeros(colors)
    with pytest.raises(error, match=message):
        mesh_sdf(torch.rand(verts), f, torch.zeros(points), c)
    with pytest.raises(error, match=message):
        mesh_sdf_torch(torch.rand(verts), f, torch.zeros(points), c)


def test_rejects_bad_values_and_types():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = torch.tensor([[0, 1, 2], [0, 3, 1]])
    p = torch.zeros(5, 3)
    with pytest.raises(ValueError, match=r"faces holds indices in \[0, 4\], outside \[0, 4\)"):
        mesh_sdf(v, torch.tensor([[0, 1, 4]]), p)
    with pytest.raises(TypeError, match="faces must have dtype int32, int64, got float32"):
        mesh_sdf(v, f.float(), p)
    with pytest.raises(TypeError, match="points must have dtype float32, float64, got int64"):
        mesh_sdf(v, f, p.long())
    with pytest.raises(TypeError, match="floating-point inputs must share one dtype, got verts is float32, points is "
                                        "float64"):
        mesh_sdf(v, f, p.double())
    with pytest.raises(TypeError, match="floating-point inputs must share one dtype, got verts is float32, "
                                        "vertex_colors is float64"):
        mesh_sdf(v, f, p, torch.zeros(4, 3, dtype=torch.float64))
    bad = p.clone()
    bad[1, 2] = float("inf")
    with pytest.raises(ValueError, match="points contains NaN or Inf values"):
        mesh_sdf(v, f, bad)
    with pytest.raises(TypeError, match="verts must be a torch.Tensor, got ndarray"):
        mesh_sdf(v.numpy(), f, p)
    with pytest.raises(ValueError, match="accuracy must be a finite number, got nan"):
        mesh_sdf(v, f, p, accuracy=float("nan"))
    with pytest.raises(ValueError, match=r"threshold must be >= 0.0 and <= 1.0, got 1.5"):
        mesh_sdf(v, f, p, threshold=1.5)
    with pytest.raises(ValueError, match="sign must be 'winding' or 'solid', got 'parity'"):
        mesh_sdf(v, f, p, sign="parity")
    sliver = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(ValueError, match="the mesh has no usable triangle: every face is degenerate"):
        mesh_sdf(sliver, torch.tensor([[0, 1, 2]]), p)
    with pytest.raises(ValueError, match="the mesh has no usable triangle: every face is degenerate"):
        mesh_sdf_torch(sliver, torch.tensor([[0, 1, 2]]), p)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="all inputs must be on one device"):
            mesh_sdf(v.cuda(), f.cuda(), p)
