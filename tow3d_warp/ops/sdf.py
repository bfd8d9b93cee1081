"""Signed distance to a triangle mesh (need not be watertight): the torch op over kernels/sdf.py and its pure-torch
reference.

Sign convention: POSITIVE INSIDE. The side comes from the generalised winding number w(p) (Jacobson et al. 2013):
inside where w > 0.5, so open meshes (a box with a missing face, furniture without a floor) still get a sensible
sign. Colours are the barycentric interpolation of per-vertex colours at the closest point.

``sign="solid"`` additionally fills closed cavities (points from which almost no ray escapes, see kernels/sdf.py):
the right sign for training solid shapes from models built of two-sided thin panels (car bodies).

Forward only: no gradients flow to ``verts``, ``points`` or ``vertex_colors`` (the outputs are plain tensors). The
op is meant for building training targets from fixed meshes. (Where a point gradient is wanted, it is
``sign * (p - closest) / |p - closest|`` away from the medial axis.)
"""

from __future__ import annotations

import math
import numbers

import torch
import warp as wp

from ..kernels import sdf as K
from ._bridge import check_index, check_same_device, check_same_dtype, check_tensor, on_device, vec_type

MAX_DIST = 1.0e30  # closest-point search radius: unbounded for any sane coordinates


def _check_mesh(verts, faces, vertex_colors):
    check_tensor("verts", verts, shape=("V", 3))
    check_index("faces", faces, verts.shape[0], shape=("F", 3))
    if faces.shape[0] == 0:
        raise ValueError("faces must hold at least one triangle, got shape (0, 3)")
    if vertex_colors is not None:
        check_tensor("vertex_colors", vertex_colors, shape=(verts.shape[0], 3))
    device = check_same_device(verts=verts, faces=faces, vertex_colors=vertex_colors)
    check_same_dtype(verts=verts, vertex_colors=vertex_colors)
    return device


def _check_sign(sign) -> str:
    if sign not in ("winding", "solid"):
        raise ValueError(f"sign must be 'winding' or 'solid', got {sign!r}")
    return sign


def _check_float(name: str, value, lo: float, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    value = float(value)
    if value < lo or (hi is not None and value > hi):
        upper = "" if hi is None else f" and <= {hi}"
        raise ValueError(f"{name} must be >= {lo}{upper}, got {value!r}")
    return value


class MeshSDF:
    """A mesh prepared for repeated signed-distance queries: the ``wp.Mesh`` BVH (with its winding-number data) is
    built once here and reused by every call.

    Args:
        verts: ``(V, 3)`` float32 or float64, on cpu or cuda.
        faces: ``(F, 3)`` int32 or int64 vertex indices, ``F >= 1``, same device. Orientation matters for the sign
            (outward-facing triangles, counter-clockwise seen from outside); watertightness does not.
        vertex_colors: optional ``(V, 3)``, same dtype and device as ``verts``.
        accuracy: beta of Warp's fast winding number (larger is more exact and slower; Warp's default 2.0).
        threshold: inside where the winding number exceeds this (0.5).
        sign: ``"winding"`` (the generalised winding number alone) or ``"solid"`` (also inside where fewer than
            ``SOLID_MIN_ESCAPES`` of ``SOLID_RAYS`` fixed rays escape the mesh: closed cavities are filled).
    """

    def __init__(self, verts: torch.Tensor, faces: torch.Tensor, vertex_colors: torch.Tensor | None = None, *,
                 accuracy: float = 2.0, threshold: float = 0.5, sign: str = "winding"):
        self.device = _check_mesh(verts, faces, vertex_colors)
        self.accuracy = _check_float("accuracy", accuracy, 0.0)
        self.threshold = _check_float("threshold", threshold, 0.0, 1.0)
        self.sign = _check_sign(sign)
        self.dtype = verts.dtype
        v3 = vec_type(3, self.dtype)
        # owned, contiguous, detached copies: the wp arrays below are zero-copy views of these
        self._verts = verts.detach().contiguous().clone()
        self._verts32 = self._verts if self.dtype == torch.float32 else self._verts.to(torch.float32)
        self._faces = faces.detach().to(torch.int32).contiguous().clone()
        self._colors = None if vertex_colors is None else vertex_colors.detach().contiguous().clone()
        with on_device(self.device):
            self._wverts = wp.from_torch(self._verts, dtype=v3)
            self._wverts32 = wp.from_torch(self._verts32, dtype=wp.vec3f)
            self._wfaces = wp.from_torch(self._faces, dtype=wp.vec3i)
            self._windices = wp.from_torch(self._faces.reshape(-1))
            self._wcolors = None if self._colors is None else wp.from_torch(self._colors, dtype=v3)
            self.mesh = K.build_mesh(self._wverts32, self._windices)
            self._dirs = None
            if self.sign == "solid":
                self._dirs_t = torch.tensor(K.fibonacci_directions(K.SOLID_RAYS), dtype=torch.float32,
                                            device=self.device)
                self._dirs = wp.from_torch(self._dirs_t, dtype=wp.vec3f)

    @property
    def has_colors(self) -> bool:
        return self._colors is not None

    def __call__(self, points: torch.Tensor):
        """``(sdf (N,), closest (N, 3), rgb (N, 3) or None)`` for ``(N, 3)`` points of the mesh's dtype and device."""
        check_tensor("points", points, shape=("N", 3))
        check_same_device(verts=self._verts, points=points)
        check_same_dtype(verts=self._verts, points=points)
        n = points.shape[0]
        dt, device = self.dtype, self.device
        sdf = torch.empty((n,), dtype=dt, device=device)
        closest = torch.empty((n, 3), dtype=dt, device=device)
        rgb = torch.empty((n, 3), dtype=dt, device=device) if self.has_colors else None
        if n == 0:
            return sdf, closest, rgb
        p = points.detach().contiguous()
        p32 = p if dt == torch.float32 else p.to(torch.float32)
        face = torch.empty((n,), dtype=torch.int32, device=device)
        inside = torch.empty((n,), dtype=torch.float32, device=device)
        v3 = vec_type(3, dt)
        with on_device(device):
            wp32 = wp.from_torch(p32, dtype=wp.vec3f)
            winside = wp.from_torch(inside)
            K.launch_query(self.mesh, wp32, MAX_DIST, self.accuracy, self.threshold, wp.from_torch(face), winside)
            if self._dirs is not None:
                K.launch_fill_hidden(self.mesh, wp32, self._dirs, winside)
            K.launch_evaluate(self._wverts, self._wfaces, wp.from_torch(p, dtype=v3), wp.from_torch(face),
                              winside, self._wcolors, wp.from_torch(sdf), wp.from_torch(closest, dtype=v3),
                              None if rgb is None else wp.from_torch(rgb, dtype=v3))
        if bool((face < 0).any()):
            raise ValueError("the mesh has no usable triangle: every face is degenerate (a sliver), so no closest "
                             "point exists")
        return sdf, closest, rgb


def mesh_sdf(
    verts: torch.Tensor,
    faces: torch.Tensor,
    points: torch.Tensor,
    vertex_colors: torch.Tensor | None = None,
    *,
    accuracy: float = 2.0,
    threshold: float = 0.5,
    sign: str = "winding",
):
    """Signed distance from points to a triangle mesh, positive inside; the mesh need not be watertight.

    Args:
        verts: ``(V, 3)`` float32 or float64, on cpu or cuda.
        faces: ``(F, 3)`` int32 or int64, ``F >= 1``, outward-oriented (the sign needs it, closedness it does not).
        points: ``(N, 3)``, same dtype and device as ``verts``.
        vertex_colors: optional ``(V, 3)`` per-vertex attributes (any 3 channels), same dtype and device.
        accuracy: beta of Warp's fast winding number (2.0, Warp's default; larger is more exact, slower).
        threshold: a point is inside where its generalised winding number exceeds this (0.5).
        sign: ``"winding"`` (default) or ``"solid"``: also inside where almost no ray escapes the mesh (fills closed
            cavities; see :class:`MeshSDF`).

    Returns:
        ``(sdf, closest, rgb)``: ``(N,)`` signed distances (positive inside), ``(N, 3)`` closest surface points, and
        ``(N, 3)`` colours interpolated barycentrically at the closest points (``None`` without ``vertex_colors``).
        Same dtype and device as ``verts``. Forward only: nothing is differentiable.

    Closest faces come from a float32 BVH (``wp.Mesh``), the distance and closest point are then recomputed exactly
    on that face in the input dtype. Sliver faces (``|n| / sum |e|^2 < 1e-6``) are skipped for the distance (Warp's
    rule). To query one mesh many times, build a :class:`MeshSDF` once.
    """
    check_tensor("points", points, shape=("N", 3))  # before the BVH is built
    return MeshSDF(verts, faces, vertex_colors, accuracy=accuracy, threshold=threshold, sign=sign)(points)


# ----------------------------------------------------------------------------------------------------------------
# pure-torch reference


def _closest_on_triangles_torch(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Barycentric weights ``(n, F, 3)`` of the closest point on each triangle (Ericson's regions, vectorised; the
    first region that applies wins, as in the branchy version). ``p`` is ``(n, 1, 3)``, ``a, b, c``
    are ``(1, F, 3)``."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    def safe(num, den):
        return num / torch.where(den == 0, torch.ones_like(den), den)

    s = safe(torch.ones_like(va), va + vb + vc)
    v, u = vb * s, vc * s
    w = torch.stack([1 - v - u, v, u], -1)  # interior
    zero, one = torch.zeros_like(d1), torch.ones_like(d1)
    t_bc = safe(d4 - d3, (d4 - d3) + (d5 - d6))
    t_ac = safe(d2, d2 - d6)
    t_ab = safe(d1, d1 - d3)
    regions = [  # lowest priority first: later entries overwrite earlier ones
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), (zero, 1 - t_bc, t_bc)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), (1 - t_ac, zero, t_ac)),
        ((d6 >= 0) & (d5 <= d6), (zero, zero, one)),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), (1 - t_ab, t_ab, zero)),
        ((d3 >= 0) & (d4 <= d3), (zero, one, zero)),
        ((d1 <= 0) & (d2 <= 0), (one, zero, zero)),
    ]
    for mask, weights in regions:
        w = torch.where(mask[..., None], torch.stack(weights, -1), w)
    return w


def winding_number_torch(verts: torch.Tensor, faces: torch.Tensor, points: torch.Tensor,
                         chunk_size: int | None = None) -> torch.Tensor:
    """Exact generalised winding number ``(N,)`` of each point: the sum over faces of the signed solid angle, divided
    by 4 pi. Solid angle of triangle (a, b, c) seen from p (Van Oosterom & Strackee 1983), with A = a - p etc.:
    ``tan(Omega / 2) = A . (B x C) / (|A||B||C| + (A.B)|C| + (B.C)|A| + (C.A)|B|)``, evaluated with atan2 so the
    angle lands in (-2 pi, 2 pi]. 1 inside a closed outward-oriented mesh, 0 outside."""
    tri = verts[faces.long()]  # (F, 3, 3)
    f = tri.shape[0]
    n = points.shape[0]
    if chunk_size is None:
        chunk_size = max(1, (1 << 15) // max(f, 1))
    out = torch.empty((n,), dtype=verts.dtype, device=verts.device)
    for start in range(0, n, chunk_size):
        p = points[start:start + chunk_size, None, :]  # (n, 1, 3)
        a, b, c = tri[None, :, 0] - p, tri[None, :, 1] - p, tri[None, :, 2] - p
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[start:start + chunk_size] = (2 * torch.atan2(det, den)).sum(-1) / (4 * math.pi)
    return out


def mesh_sdf_torch(
    verts: torch.Tensor,
    faces: torch.Tensor,
    points: torch.Tensor,
    vertex_colors: torch.Tensor | None = None,
    *,
    threshold: float = 0.5,
    chunk_size: int | None = None,
):
    """Pure-torch reference of :func:`mesh_sdf`: brute force over all point-triangle pairs (chunked over points) and
    the exact winding number (:func:`winding_number_torch`). O(N F) time; same validation, outputs and sliver rule as
    :func:`mesh_sdf`, with the exact winding number where Warp uses the fast approximation, so signs can differ where
    the winding number is within the approximation error of ``threshold``."""
    device = _check_mesh(verts, faces, vertex_colors)
    check_tensor("points", points, shape=("N", 3))
    check_same_device(verts=verts, points=points)
    check_same_dtype(verts=verts, points=points)
    threshold = _check_float("threshold", threshold, 0.0, 1.0)
    verts, points = verts.detach(), points.detach()
    fl = faces.long()
    tri = verts[fl]  # (F, 3, 3)
    e0, e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 2] - tri[:, 1]
    normal = torch.cross(e0, e1, dim=-1).norm(dim=-1)
    usable = normal / ((e0 * e0).sum(-1) + (e1 * e1).sum(-1) + (e2 * e2).sum(-1)) >= K.SLIVER_RATIO
    if not bool(usable.any()):
        raise ValueError("the mesh has no usable triangle: every face is degenerate (a sliver), so no closest "
                         "point exists")
    keep = torch.nonzero(usable).squeeze(1)
    tri_k = tri[keep]
    n, f = points.shape[0], tri_k.shape[0]
    if chunk_size is None:
        chunk_size = max(1, (1 << 15) // f)
    closest = torch.empty((n, 3), dtype=verts.dtype, device=device)
    rgb = None if vertex_colors is None else torch.empty((n, 3), dtype=verts.dtype, device=device)
    col = None if vertex_colors is None else vertex_colors.detach()[fl[keep]]  # (F', 3, 3)
    a, b, c = tri_k[None, :, 0], tri_k[None, :, 1], tri_k[None, :, 2]
    for start in range(0, n, chunk_size):
        p = points[start:start + chunk_size]
        w = _closest_on_triangles_torch(p[:, None, :], a, b, c)  # (n, F', 3)
        q = w[..., 0:1] * a + w[..., 1:2] * b + w[..., 2:3] * c  # (n, F', 3)
        best = ((q - p[:, None, :]) ** 2).sum(-1).argmin(dim=1)  # (n,)
        rows = torch.arange(p.shape[0], device=device)
        closest[start:start + chunk_size] = q[rows, best]
        if rgb is not None:
            wb = w[rows, best]  # (n, 3)
            rgb[start:start + chunk_size] = (wb[:, :, None] * col[best]).sum(1)
    dist = (points - closest).norm(dim=-1)
    wn = winding_number_torch(verts, faces, points)
    sdf = torch.where(wn > threshold, dist, -dist)
    return sdf, closest, rgb
