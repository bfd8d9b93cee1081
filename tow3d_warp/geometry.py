"""Small mesh-geometry utilities in torch: closest points on a triangle mesh, farthest-point sampling,
lattices of offsets. Device-generic (the device is that of the inputs)."""

from __future__ import annotations

import math

import torch

__all__ = ["closest_points_on_mesh", "farthest_point_sampling", "lattice_offsets", "nearest_vertices"]


def _closest_on_triangles(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Closest point on each triangle (a, b, c) to p; all (..., 3), broadcast. Region test after Ericson,
    Real-Time Collision Detection, 5.1.5 (vertex, edge and face regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    tiny = torch.finfo(p.dtype).tiny
    # face region (default)
    denom = (va + vb + vc).clamp_min(tiny)
    v, w = vb / denom, vc / denom
    out = a + ab * v.unsqueeze(-1) + ac * w.unsqueeze(-1)
    # edge regions
    e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    t_bc = ((d4 - d3) / ((d4 - d3) + (d5 - d6)).clamp_min(tiny)).unsqueeze(-1)
    out = torch.where(e_bc.unsqueeze(-1), b + (c - b) * t_bc, out)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    t_ac = (d2 / (d2 - d6).clamp_min(tiny)).unsqueeze(-1)
    out = torch.where(e_ac.unsqueeze(-1), a + ac * t_ac, out)
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    t_ab = (d1 / (d1 - d3).clamp_min(tiny)).unsqueeze(-1)
    out = torch.where(e_ab.unsqueeze(-1), a + ab * t_ab, out)
    # vertex regions
    out = torch.where(((d6 >= 0) & (d5 <= d6)).unsqueeze(-1), c, out)
    out = torch.where(((d3 >= 0) & (d4 <= d3)).unsqueeze(-1), b, out)
    out = torch.where(((d1 <= 0) & (d2 <= 0)).unsqueeze(-1), a, out)
    return out


def closest_points_on_mesh(points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor,
                           chunk: int = 1 << 22) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact closest surface points of a triangle mesh, by brute force over all faces (meant for a few handle
    points; cost O(P F)).

    Args:
        points: (P, 3); verts: (V, 3); faces: (F, 3) integer.

    Returns:
        (closest (P, 3), distance (P,), face index (P,) int64), in the dtype of ``verts``.
    """
    if faces.shape[0] == 0:
        raise ValueError("the mesh is empty (no faces)")
    p = points.to(verts.dtype)
    f = faces.long()
    a, b, c = verts[f[:, 0]], verts[f[:, 1]], verts[f[:, 2]]
    per = max(1, chunk // max(1, f.shape[0]))
    best_pt, best_d, best_f = [], [], []
    for s in range(0, p.shape[0], per):
        q = p[s:s + per, None, :]
        cp = _closest_on_triangles(q, a[None], b[None], c[None])  # (p, F, 3)
        d2 = ((cp - q) ** 2).sum(-1)
        dmin, idx = d2.min(1)
        best_pt.append(cp[torch.arange(cp.shape[0], device=cp.device), idx])
        best_d.append(dmin.sqrt())
        best_f.append(idx)
    return torch.cat(best_pt), torch.cat(best_d), torch.cat(best_f)


def nearest_vertices(points: torch.Tensor, verts: torch.Tensor, chunk: int = 1 << 24) -> tuple[torch.Tensor, torch.Tensor]:
    """Index (P,) int64 and distance (P,) of the nearest vertex of ``verts`` (V, 3) to each point (P, 3).

    The search ranks vertices by |v|^2 - 2 p.v from one matrix product (several times faster than pairwise
    differences), so two vertices whose distances differ by less than the product's rounding (about 1e-7 of
    the squared coordinates in float32) may be told apart wrongly; the returned distance is the exact one."""
    if verts.shape[0] == 0:
        raise ValueError("no vertices to search")
    v = verts
    vv = (v * v).sum(1)
    per = max(1, chunk // v.shape[0])
    idx = []
    for s in range(0, points.shape[0], per):
        p = points[s:s + per].to(v.dtype)
        idx.append(torch.addmm(vv[None, :], p, v.t(), alpha=-2.0).argmin(1))
    idx = torch.cat(idx)
    return idx, (v[idx] - points.to(v.dtype)).norm(dim=1)


def farthest_point_sampling(points: torch.Tensor, m: int, start: int = 0) -> torch.Tensor:
    """Indices (min(m, N),) int64 of a greedy farthest-point subset of ``points`` (N, 3), starting at ``start``."""
    n = points.shape[0]
    if n == 0:
        raise ValueError("no points to sample from")
    m = min(int(m), n)
    p = points.detach()
    out = torch.empty(m, dtype=torch.long, device=p.device)
    d = torch.full((n,), math.inf, dtype=p.dtype, device=p.device)
    cur = int(start) % n
    for i in range(m):
        out[i] = cur
        d = torch.minimum(d, ((p - p[cur]) ** 2).sum(-1))
        cur = int(torch.argmax(d))
    return out


def lattice_offsets(radius_steps: int, spacing: float, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """The cubic lattice {-r..r}^3 * spacing as ((2r + 1)^3, 3) offsets; the centre (0, 0, 0) comes first."""
    r = int(radius_steps)
    t = torch.arange(-r, r + 1, dtype=dtype, device=device) * float(spacing)
    g = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    centre = (2 * r + 1) ** 3 // 2
    order = torch.cat([torch.tensor([centre]), torch.arange(centre), torch.arange(centre + 1, g.shape[0])])
    return g[order.to(g.device)]
