"""Rasterizer: visibility vs trimesh's ray caster, Warp vs torch reference (values and float64 gradients),
antialiasing silhouette gradients on a fitting problem, cameras, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from tow3d_warp.ops import antialias, interpolate, look_at, orbit_cameras, perspective, rasterize, render
from tow3d_warp.ops.raster import (
    Fragments,
    antialias_torch,
    edge_adjacency,
    interpolate_torch,
    rasterize_torch,
)


def _chair() -> trimesh.Trimesh:
    """A low-poly chair: seat, back and four legs (overlapping boxes, not watertight as a whole)."""
    parts = [trimesh.creation.box((0.5, 0.06, 0.5), trimesh.transformations.translation_matrix((0, 0.0, 0)))]
    parts.append(trimesh.creation.box((0.5, 0.5, 0.06), trimesh.transformations.translation_matrix((0, 0.28, -0.22))))
    for sx in (-1, 1):
        for sz in (-1, 1):
            t = trimesh.transformations.translation_matrix((0.21 * sx, -0.25, 0.21 * sz))
            parts.append(trimesh.creation.box((0.06, 0.45, 0.06), t))
    m = trimesh.util.concatenate(parts)
    return trimesh.Trimesh(m.vertices, m.faces, process=False)


def _pixel_rays(mvp: np.ndarray, h: int, w: int):
    """Ray origin/direction through every pixel centre (row 0 at the bottom), from the inverse of mvp."""
    inv = np.linalg.inv(mvp)
    ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    nx = (xs + 0.5) / w * 2 - 1
    ny = (ys + 0.5) / h * 2 - 1
    near = np.stack([nx, ny, -np.ones_like(nx), np.ones_like(nx)], -1).reshape(-1, 4) @ inv.T
    far = np.stack([nx, ny, np.ones_like(nx), np.ones_like(nx)], -1).reshape(-1, 4) @ inv.T
    near = near[:, :3] / near[:, 3:]
    far = far[:, :3] / far[:, 3:]
    d = far - near
    return near, d / np.linalg.norm(d, axis=1, keepdims=True)


def test_visibility_matches_trimesh_ray_caster(device):
    mesh = _chair()
    mvp, _ = orbit_cameras(4, radius=1.6, elevation_deg=25.0, azimuth_offset_deg=15.0, dtype=torch.float64)
    verts = torch.tensor(mesh.vertices, dtype=torch.float64, device=device)
    faces = torch.tensor(mesh.faces, device=device)
    h = w = 48
    frags = rasterize(verts, faces, mvp.to(device), (h, w))
    caster = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    for b in range(mvp.shape[0]):
        m = mvp[b].numpy()
        origins, dirs = _pixel_rays(m, h, w)
        tri = caster.intersects_first(origins, dirs)  # -1 for a miss
        fid = frags.face_id[b].reshape(-1).cpu().numpy()
        hit_agree = np.mean((tri >= 0) == (fid >= 0))
        assert hit_agree > 0.99, f"view {b}: coverage agrees on {hit_agree:.4f} of pixels"
        both = (tri >= 0) & (fid >= 0)
        assert both.sum() > 200
        same = tri[both] == fid[both]
        assert same.mean() > 0.98, f"view {b}: face ids agree on {same.mean():.4f} of covered pixels"
        # depth: project trimesh's hit points and compare NDC z/w where both see the same face
        locs, ray_idx, tri_idx = caster.intersects_location(origins, dirs, multiple_hits=False)
        hit_pt = np.full((h * w, 3), np.nan)
        hit_pt[ray_idx] = locs
        sel = np.nonzero(both)[0][same]
        hom = np.concatenate([hit_pt[sel], np.ones((len(sel), 1))], 1) @ m.T
        z_ref = hom[:, 2] / hom[:, 3]
        z = frags.depth[b].reshape(-1).cpu().numpy()[sel]
        np.testing.assert_allclose(z, z_ref, atol=1e-6)


def _random_scene(dtype, device, n_views=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.35)
    verts = torch.tensor(mesh.vertices, dtype=dtype) + 0.02 * torch.randn(len(mesh.vertices), 3, generator=g,
                                                                          dtype=dtype)
    faces = torch.tensor(mesh.faces)
    colors = torch.rand(len(mesh.vertices), 3, generator=g, dtype=dtype)
    mvp, _ = orbit_cameras(n_views, radius=1.2, elevation_deg=30.0, dtype=dtype)
    return verts.to(device), faces.to(device), colors.to(device), mvp.to(device)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rasterize_matches_torch_reference(device, dtype):
    verts, faces, _, mvp = _random_scene(dtype, device)
    frags = rasterize(verts, faces, mvp, (40, 56))
    ref = rasterize_torch(verts, faces, mvp, (40, 56))
    assert frags.face_id.dtype == torch.int32 and frags.face_id.shape == (3, 40, 56)
    assert frags.bary.shape == (3, 40, 56, 3) and frags.depth.shape == (3, 40, 56)
    assert (frags.face_id == ref.face_id).float().mean() > 0.999
    same = rasterize_torch(verts, faces, mvp, (40, 56), face_id=frags.face_id)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(frags.bary, same.bary, atol=tol, rtol=0)
    torch.testing.assert_close(frags.depth, same.depth, atol=tol, rtol=0)
    m = frags.mask
    torch.testing.assert_close(frags.bary[m].sum(-1), torch.ones_like(frags.depth[m]), atol=tol, rtol=0)
    assert bool((frags.bary[~m] == 0).all())


def test_interpolate_and_antialias_gradients_match_float64_reference(device):
    verts, faces, colors, mvp = _random_scene(torch.float64, device)
    verts.requires_grad_(True)
    colors.requires_grad_(True)
    topo = edge_adjacency(faces)
    frags = rasterize(verts, faces, mvp, 48)
    img = interpolate(colors, faces, frags)
    rgba = torch.cat([img, frags.mask.to(img.dtype)[..., None]], -1)
    out = antialias(rgba, frags, verts, faces, mvp, topo)

    ref_frags = rasterize_torch(verts, faces, mvp, 48, face_id=frags.face_id)
    ref_img = interpolate_torch(colors, faces, ref_frags)
    ref_rgba = torch.cat([ref_img, ref_frags.mask.to(img.dtype)[..., None]], -1)
    ref_out = antialias_torch(ref_rgba, ref_frags, verts, faces, mvp, topo)
    torch.testing.assert_close(img, ref_img, atol=1e-12, rtol=0)
    torch.testing.assert_close(out, ref_out, atol=1e-12, rtol=0)
    assert (out - rgba).abs().max() > 0.05, "antialiasing changed nothing"

    up = torch.randn(out.shape[::-1], dtype=torch.float64, device=device).permute(3, 2, 1, 0)  # non-contiguous
    g = torch.autograd.grad(out, (verts, colors), up)
    g_ref = torch.autograd.grad(ref_out, (verts, colors), up)
    for a, b in zip(g, g_ref):
        assert a.abs().max() > 0
        torch.testing.assert_close(a, b, atol=1e-9 * float(b.abs().max()), rtol=1e-9)


def test_gradcheck_rasterize_interpolate(device):
    """float64 gradcheck through rasterize -> interpolate w.r.t. vertex positions and attributes."""
    verts = torch.tensor([[-0.5, -0.4, 0.0], [0.6, -0.3, 0.1], [0.0, 0.55, -0.1], [0.7, 0.6, 0.2]],
                         dtype=torch.float64, device=device, requires_grad=True)
    faces = torch.tensor([[0, 1, 2], [1, 3, 2]], device=device)
    attr = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [0.2, 0.9]], dtype=torch.float64, device=device,
                        requires_grad=True)
    proj = perspective(40.0, dtype=torch.float64) @ look_at((0.1, 0.2, 2.5), (0, 0, 0), dtype=torch.float64)
    mvp = proj[None].to(device)

    def f(v, a):
        return interpolate(a, faces, rasterize(v, faces, mvp, 9))

    assert torch.autograd.gradcheck(f, (verts, attr))


def test_antialias_moves_silhouette_to_fit_a_mask(device):
    """Fit a triangle's 2D offset to a target silhouette using only antialias gradients of the coverage."""
    base = torch.tensor([[-0.4, -0.3, 0.0], [0.4, -0.35, 0.0], [0.0, 0.4, 0.0]], device=device)
    faces = torch.tensor([[0, 1, 2]], device=device)
    mvp = (perspective(45.0) @ look_at((0.0, 0.0, 2.0), (0.0, 0.0, 0.0)))[None].to(device)
    true_offset = torch.tensor([0.12, -0.08, 0.0], device=device)

    def coverage(v):
        frags = rasterize(v, faces, mvp, 64)
        alpha = frags.mask.to(v.dtype)[..., None]
        return antialias(alpha, frags, v, faces, mvp)

    target = coverage(base + true_offset).detach()
    offset = torch.zeros(3, device=device, requires_grad=True)
    opt = torch.optim.Adam([offset], lr=0.01)
    first = None
    for _ in range(80):
        opt.zero_grad()
        loss = (coverage(base + offset * torch.tensor([1.0, 1.0, 0.0], device=device)) - target).square().mean()
        loss.backward()
        first = first if first is not None else float(loss.detach())
        opt.step()
    assert float(loss.detach()) < 0.05 * first
    torch.testing.assert_close(offset.detach()[:2], true_offset[:2], atol=0.01, rtol=0)


def test_render_rgba(device):
    verts, faces, colors, mvp = _random_scene(torch.float32, device, n_views=2)
    img = render(verts, faces, colors, mvp, 32)
    assert img.shape == (2, 32, 32, 4)
    frags = rasterize(verts, faces, mvp, 32)
    interior = frags.mask.clone()
    interior[:, 1:-1, 1:-1] &= frags.mask[:, :-2, 1:-1] & frags.mask[:, 2:, 1:-1]
    interior[:, 1:-1, 1:-1] &= frags.mask[:, 1:-1, :-2] & frags.mask[:, 1:-1, 2:]
    assert bool((img[..., 3][interior] == 1).all())
    assert bool((img[..., 3] >= 0).all() and (img[..., 3] <= 1 + 1e-6).all())
    assert float(img[..., 3][~frags.mask].max()) > 0, "no antialiased coverage outside the hard mask"


def test_camera_helpers():
    eye = torch.tensor([0.3, 0.8, 2.0])
    view = look_at(eye, (0.0, 0.1, 0.0))
    torch.testing.assert_close(view[:3, :3] @ view[:3, :3].T, torch.eye(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(view @ torch.cat([eye, torch.ones(1)]), torch.tensor([0.0, 0.0, 0.0, 1.0]),
                               atol=1e-6, rtol=0)
    c = view @ torch.tensor([0.0, 0.1, 0.0, 1.0])  # the centre lies on -z
    torch.testing.assert_close(c[:2], torch.zeros(2), atol=1e-6, rtol=0)
    assert float(c[2]) < 0
    p = perspective(60.0, 1.5, 0.5, 20.0)
    for z, ndc in ((-0.5, -1.0), (-20.0, 1.0)):
        q = p @ torch.tensor([0.0, 0.0, z, 1.0])
        assert math.isclose(float(q[2] / q[3]), ndc, abs_tol=1e-5)
    # a point at the top edge of the vertical field of view maps to y_ndc = 1
    q = p @ torch.tensor([0.0, math.tan(math.radians(30.0)) * 4.0, -4.0, 1.0])
    assert math.isclose(float(q[1] / q[3]), 1.0, abs_tol=1e-5)
    mvp, eyes = orbit_cameras(6, radius=1.2)
    assert mvp.shape == (6, 4, 4) and torch.allclose(eyes.norm(dim=1), torch.full((6,), 1.2))


def test_edge_adjacency_of_a_closed_mesh():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    faces = torch.tensor(mesh.faces)
    adj = edge_adjacency(faces)
    assert bool((adj >= 0).all())
    for f in range(len(mesh.faces)):
        for k in range(3):
            g = int(adj[f, k])
            a, b = mesh.faces[f][k], mesh.faces[f][(k + 1) % 3]
            assert {a, b} <= set(mesh.faces[g]) and g != f


def test_rejects_bad_input():
    verts = torch.zeros(4, 3)
    faces = torch.tensor([[0, 1, 2]])
    mvp = torch.eye(4)[None]
    with pytest.raises(ValueError, match=r"faces holds indices in \[0, 7\], outside \[0, 4\)"):
        rasterize(verts, torch.tensor([[0, 1, 7]]), mvp, 8)
    with pytest.raises(ValueError, match=r"mvp must have shape \(B, 4, 4\), got \(4, 4\)"):
        rasterize(verts, faces, torch.eye(4), 8)
    with pytest.raises(TypeError, match="faces must have dtype int32, int64, got float32"):
        rasterize(verts, faces.float(), mvp, 8)
    with pytest.raises(TypeError, match="floating-point inputs must share one dtype"):
        rasterize(verts.double(), faces, mvp, 8)
    bad = verts.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="verts contains NaN or Inf values"):
        rasterize(bad, faces, mvp, 8)
    with pytest.raises(ValueError, match=r"resolution must be positive, got \(0, 8\)"):
        rasterize(verts, faces, mvp, (0, 8))
    frags = rasterize(verts, faces, mvp, 8)
    with pytest.raises(TypeError, match="fragments must be a Fragments from rasterize"):
        interpolate(torch.zeros(4, 2), faces, {"face_id": frags.face_id})
    with pytest.raises(ValueError, match=r"attributes hold 3 views, fragments 1"):
        interpolate(torch.zeros(3, 4, 2), faces, frags)
    with pytest.raises(ValueError, match=r"image is \(1, 8, 9\) \(B, H, W\), fragments \(1, 8, 8\)"):
        antialias(torch.zeros(1, 8, 9, 3), frags, verts, faces, mvp)
    assert isinstance(frags, Fragments)
    with pytest.raises(Exception):
        frags.face_id = None  # frozen


def test_raycast_visibility_cross_checks_zbuffer(device):
    from tow3d_warp.ops import visibility_raycast

    mesh = _chair()
    verts = torch.tensor(mesh.vertices, dtype=torch.float32, device=device)
    faces = torch.tensor(mesh.faces, device=device)
    mvp, _ = orbit_cameras(3, radius=1.6, elevation_deg=25.0, azimuth_offset_deg=15.0, device=device)
    zbuf = rasterize(verts, faces, mvp, 64).face_id
    rays = visibility_raycast(verts, faces, mvp, 64)
    assert rays.shape == zbuf.shape and rays.dtype == torch.int32
    assert ((rays >= 0) == (zbuf >= 0)).float().mean() > 0.99
    both = (rays >= 0) & (zbuf >= 0)
    assert (rays[both] == zbuf[both]).float().mean() > 0.98
