"""tet_grid and marching_tets: grid geometry, a closed outward sphere, Warp vs torch reference, gradcheck, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from tow3d_warp.ops import marching_tets, marching_tets_torch, tet_grid

# ----------------------------------------------------------------------------------------------------------------
# the grid


def _signed_volumes(verts, tets):
    p = verts[tets]  # (Nt, 4, 3)
    return torch.linalg.det(p[:, 1:] - p[:, :1]) / 6


@pytest.mark.parametrize("res", [1, 2, 5])
def test_tet_grid_counts_volumes_and_conforming(device, res):
    verts, tets = tet_grid(res, device=device, dtype=torch.float64)
    assert verts.shape == ((res + 1) ** 3, 3) and verts.dtype == torch.float64 and verts.device == torch.device(device)
    assert tets.shape == (6 * res**3, 4) and tets.dtype == torch.int64
    assert float(verts.min()) == -0.5 and float(verts.max()) == 0.5
    assert int(tets.min()) == 0 and int(tets.max()) == verts.shape[0] - 1
    vol = _signed_volumes(verts, tets)
    torch.testing.assert_close(vol, torch.full_like(vol, 1 / (6 * res**3)), rtol=1e-12, atol=0)
    assert abs(float(vol.sum()) - 1.0) < 1e-12
    # conforming: every triangular face is shared by exactly two tets, unless it lies on the cube's boundary
    faces = tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3).sort(1).values
    uniq, counts = torch.unique(faces, dim=0, return_counts=True)
    # all three corners on one of the planes x, y or z = +-0.5
    on_boundary = ((verts[uniq] == 0.5).all(1) | (verts[uniq] == -0.5).all(1)).any(1)
    assert bool((counts[~on_boundary] == 2).all()) and bool((counts[on_boundary] == 1).all())
    assert int(on_boundary.sum()) == 6 * 2 * res**2  # 2 triangles per boundary square


def test_tet_grid_float32_default_and_fast():
    import time

    t0 = time.perf_counter()
    verts, tets = tet_grid(90)
    assert time.perf_counter() - t0 < 2.0
    assert verts.dtype == torch.float32 and verts.device.type == "cpu"
    assert verts.shape == (91**3, 3) and tets.shape == (6 * 90**3, 4)


def test_tet_grid_rejects_bad_resolution():
    with pytest.raises(ValueError, match="resolution must be >= 1, got 0"):
        tet_grid(0)
    with pytest.raises(TypeError, match="resolution must be an int, got float"):
        tet_grid(2.0)
    with pytest.raises(TypeError, match="dtype must be float32 or float64, got float16"):
        tet_grid(2, dtype=torch.float16)


# ----------------------------------------------------------------------------------------------------------------
# the sphere


def _edge_face_counts(faces: np.ndarray) -> np.ndarray:
    e = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


def test_sphere_is_closed_oriented_and_on_the_surface(device):
    res, r = 32, 0.3
    verts, tets = tet_grid(res, device=device)
    sdf = r - verts.norm(dim=1)
    mv, mf = marching_tets(verts, tets, sdf[:, None])
    assert mv.dtype == torch.float32 and mf.dtype == torch.int64 and mf.shape[1] == 3
    mv, mf = mv.cpu().double().numpy(), mf.cpu().numpy()
    assert len(np.unique(mf)) == len(mv)  # every vertex is used
    assert bool((_edge_face_counts(mf) == 2).all())  # welded and closed
    mesh = trimesh.Trimesh(mv, mf, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.vertices) - len(mesh.edges_unique) + len(mesh.faces) == 2  # a sphere
    assert abs(mesh.volume / (4 / 3 * math.pi * r**3) - 1) < 0.03
    centroids = mv[mf].mean(1)
    outward = (np.einsum("ij,ij->i", mesh.face_normals, centroids) > 0).mean()
    assert outward > 0.999
    assert np.abs(np.linalg.norm(mv, axis=1) - r).max() < 1 / res


def test_deformation_is_added_and_empty_results(device):
    verts, tets = tet_grid(8, device=device)
    sdf = 0.3 - verts.norm(dim=1)
    shift = torch.tensor([0.01, -0.02, 0.03], device=device).expand_as(verts)
    mv0, mf0 = marching_tets(verts, tets, sdf)
    mv1, mf1 = marching_tets(verts, tets, sdf, shift)
    assert torch.equal(mf0, mf1)
    torch.testing.assert_close(mv1, mv0 + shift[:1])
    for const in (1.0, -1.0, 0.0):  # all inside, all outside, all exactly zero (outside)
        s = torch.full((verts.shape[0],), const, device=device, requires_grad=True)
        for fn in (marching_tets, marching_tets_torch):
            mv, mf = fn(verts, tets, s)
            assert mv.shape == (0, 3) and mf.shape == (0, 3) and mf.dtype == torch.int64
            (g,) = torch.autograd.grad(mv.sum(), s)  # still part of the graph, with a zero gradient
            assert bool((g == 0).all())


# ----------------------------------------------------------------------------------------------------------------
# Warp vs torch reference


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
def test_matches_torch_reference(device, dtype, index_dtype):
    g = torch.Generator().manual_seed(3)
    verts, tets = tet_grid(6, device=device, dtype=dtype)
    tets = tets.to(index_dtype)
    # a lumpy random field: many components and every case of the table
    sdf = (torch.randn(verts.shape[0], generator=g, dtype=dtype) + 0.2).to(device).requires_grad_(True)
    deform = (0.02 * torch.randn(verts.shape[0], 3, generator=g, dtype=dtype)).to(device).requires_grad_(True)
    vv = verts.clone().requires_grad_(True)
    mv, mf = marching_tets(vv, tets, sdf, deform)
    rv, rf = marching_tets_torch(vv, tets, sdf, deform)
    assert mf.shape[0] > 100 and torch.equal(mf, rf)
    tol = 1e-6 if dtype == torch.float32 else 1e-13
    torch.testing.assert_close(mv, rv, rtol=tol, atol=tol)
    # the ordering convention: vertices sorted by their edge key, faces by tet (checked on the topology)
    codes = ((sdf[tets.long()] > 0).long() * torch.tensor([1, 2, 4, 8], device=device)).sum(1)  # no int matmul on CUDA
    crossed = ((codes != 0) & (codes != 15)).sum()
    ntri = torch.tensor([0, 1, 1, 2, 1, 2, 2, 1, 1, 2, 2, 1, 2, 1, 1, 0], device=device)[codes].sum()
    assert crossed > 0 and mf.shape[0] == int(ntri)
    up = torch.randn(mv.shape, generator=g, dtype=dtype).to(device)
    ga = torch.autograd.grad(mv, (vv, sdf, deform), up)
    gb = torch.autograd.grad(rv, (vv, sdf, deform), up)
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=10 * tol, atol=10 * tol)


def test_every_case_is_closed_and_outward(device):
    """Random signs on a small grid hit all 14 non-trivial cases; the result is closed and oriented."""
    g = torch.Generator().manual_seed(4)
    verts, tets = tet_grid(5, device=device, dtype=torch.float64)
    sdf = torch.randn(verts.shape[0], generator=g, dtype=torch.float64).to(device)
    sdf[(verts.abs() == 0.5).any(1)] = -1.0  # outside on the boundary, so the mesh is closed
    codes = ((sdf[tets] > 0).long() * torch.tensor([1, 2, 4, 8], device=device)).sum(1)  # no int matmul on CUDA
    assert len(torch.unique(codes)) == 16
    mv, mf = marching_tets(verts, tets, sdf)
    mesh = trimesh.Trimesh(mv.cpu().numpy(), mf.cpu().numpy(), process=False)
    assert bool((_edge_face_counts(mf.cpu().numpy()) == 2).all())
    assert mesh.is_winding_consistent and mesh.volume > 0
    _, rf = marching_tets_torch(verts, tets, sdf)
    assert torch.equal(mf, rf)
    # faces come tet by tet: each face's plane separates its tet's inside vertices (behind) from the outside ones
    ntri = torch.tensor([0, 1, 1, 2, 1, 2, 2, 1, 1, 2, 2, 1, 2, 1, 1, 0], device=device)[codes]
    tet_of = torch.repeat_interleave(torch.arange(tets.shape[0], device=device), ntri)
    p = mv[mf]  # (F, 3, 3)
    n = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    side = ((verts[tets[tet_of]] - p[:, :1]) * n[:, None]).sum(-1)  # (F, 4)
    inside = sdf[tets[tet_of]] > 0
    assert bool((side[inside] < 0).all()) and bool((side[~inside] > 0).all())


# ----------------------------------------------------------------------------------------------------------------
# gradients


def test_gradcheck_sdf_deformation_verts(device):
    g = torch.Generator().manual_seed(5)
    verts, tets = tet_grid(3, device=device, dtype=torch.float64)
    s = torch.randn(verts.shape[0], generator=g, dtype=torch.float64)
    s = torch.where(s >= 0, s + 0.2, s - 0.2)  # |sdf| >= 0.2: the topology is fixed under the perturbation
    sdf = s.to(device).requires_grad_(True)
    deform = (0.05 * torch.randn(verts.shape[0], 3, generator=g, dtype=torch.float64)).to(device)
    deform.requires_grad_(True)
    vv = verts.clone().requires_grad_(True)
    assert marching_tets(vv, tets, sdf)[1].shape[0] > 10
    assert torch.autograd.gradcheck(lambda v, s_, d: marching_tets(v, tets, s_, d)[0], (vv, sdf, deform))
    assert torch.autograd.gradcheck(lambda s_: marching_tets(verts, tets, s_[:, None])[0], (sdf,))


def test_repeated_backward_keeps_gradients(device):
    verts, tets = tet_grid(4, device=device)
    sdf = (0.3 - verts.norm(dim=1)).requires_grad_(True)
    mv, _ = marching_tets(verts, tets, sdf)
    mv.sum().backward(retain_graph=True)
    first = sdf.grad.clone()
    assert first.abs().sum() > 0
    mv.sum().backward()
    torch.testing.assert_close(sdf.grad, 2 * first)


# ----------------------------------------------------------------------------------------------------------------
# bad input


def test_rejects_bad_input():
    verts, tets = tet_grid(2)
    sdf = torch.zeros(verts.shape[0])
    nv = verts.shape[0]
    with pytest.raises(ValueError, match=r"verts must have shape \(Nv, 3\), got \(27, 2\)"):
        marching_tets(verts[:, :2], tets, sdf)
    with pytest.raises(ValueError, match=r"tets must have shape \(Nt, 4\), got \(48, 3\)"):
        marching_tets(verts, tets[:, :3], sdf)
    with pytest.raises(TypeError, match="tets must have dtype int32, int64, got float32"):
        marching_tets(verts, tets.float(), sdf)
    with pytest.raises(ValueError, match=r"tets holds indices in \[0, 27\], outside \[0, 27\)"):
        marching_tets(verts, torch.cat([tets, torch.tensor([[0, 1, 2, nv]])]), sdf)
    with pytest.raises(ValueError, match=r"tets holds indices in \[-1, 26\], outside \[0, 27\)"):
        marching_tets(verts, torch.cat([tets, torch.tensor([[0, 1, 2, -1]])]), sdf)
    msg = r"sdf must have shape \(Nv,\) or \(Nv, 1\) with Nv = 27 \(rows of verts\), got "
    with pytest.raises(ValueError, match=msg + r"\(26,\)"):
        marching_tets(verts, tets, sdf[:-1])
    with pytest.raises(ValueError, match=msg + r"\(27, 2\)"):
        marching_tets(verts, tets, torch.zeros(nv, 2))
    with pytest.raises(ValueError, match=r"deformation must have shape \(27, 3\), got \(26, 3\)"):
        marching_tets(verts, tets, sdf, torch.zeros(nv - 1, 3))
    with pytest.raises(TypeError, match="sdf must have dtype float32, float64, got int64"):
        marching_tets(verts, tets, sdf.long())
    msg = "floating-point inputs must share one dtype, got verts is float32, sdf is "
    with pytest.raises(TypeError, match=msg + "float64"):
        marching_tets(verts, tets, sdf.double())
    with pytest.raises(TypeError, match=msg + "float32, deformation is float64"):
        marching_tets(verts, tets, sdf, torch.zeros(nv, 3, dtype=torch.float64))
    bad = sdf.clone()
    bad[3] = float("nan")
    with pytest.raises(ValueError, match="sdf contains NaN or Inf values"):
        marching_tets(verts, tets, bad)
    bad = verts.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="verts contains NaN or Inf values"):
        marching_tets(bad, tets, sdf)
    with pytest.raises(TypeError, match="sdf must be a torch.Tensor, got ndarray"):
        marching_tets(verts, tets, sdf.numpy())
    with pytest.raises(ValueError, match=r"sdf must have shape"):
        marching_tets_torch(verts, tets, sdf[:-1])
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="all inputs must be on one device"):
            marching_tets(verts.cuda(), tets, sdf)
