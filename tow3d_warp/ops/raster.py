"""Differentiable rasterization (nvdiffrast-style) over kernels/raster.py, with pure-torch references.

``rasterize`` -> :class:`Fragments` -> ``interpolate`` (attributes) -> ``antialias`` (silhouette gradients).
``render`` strings them together for a vertex-coloured mesh. Conventions are those of kernels/raster.py:
OpenGL clip space, pixel centres at half-integers, image row 0 at the bottom of the view (flip rows to display).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import warp as wp

from ..kernels import raster as K
from ._bridge import (
    TapeProgram,
    apply_program,
    check_index,
    check_same_device,
    check_same_dtype,
    check_tensor,
    mat_type,
    on_device,
    scalar_type,
    vec_type,
)


@dataclass(frozen=True)
class Fragments:
    """What ``rasterize`` found at each pixel of each view.

    Attributes:
        face_id: ``(B, H, W)`` int32, index of the visible face, -1 for background.
        bary: ``(B, H, W, 3)`` perspective-correct barycentrics of the visible face (weights of its vertices
            0, 1, 2); differentiable w.r.t. the vertex positions and ``mvp``; 0 on background.
        depth: ``(B, H, W)`` NDC depth z/w in [-1, 1] (smaller is nearer); differentiable; 0 on background.
    """

    face_id: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        """``(B, H, W)`` bool, True where a face is visible."""
        return self.face_id >= 0

    @property
    def resolution(self) -> tuple[int, int]:
        return int(self.face_id.shape[1]), int(self.face_id.shape[2])


# ----------------------------------------------------------------------------------------------------------------
# validation


def _resolution(resolution) -> tuple[int, int]:
    if isinstance(resolution, int):
        resolution = (resolution, resolution)
    try:
        h, w = (int(r) for r in resolution)
    except (TypeError, ValueError):
        raise TypeError(f"resolution must be an int or (H, W), got {resolution!r}") from None
    if h < 1 or w < 1:
        raise ValueError(f"resolution must be positive, got {(h, w)}")
    return h, w


def _check_mesh(verts, faces, mvp):
    check_tensor("verts", verts, shape=("V", 3))
    check_index("faces", faces, verts.shape[0], shape=("F", 3))
    check_tensor("mvp", mvp, shape=("B", 4, 4))
    device = check_same_device(verts=verts, faces=faces, mvp=mvp)
    check_same_dtype(verts=verts, mvp=mvp)
    return device


def _check_fragments(fragments, device, batch=None):
    if not isinstance(fragments, Fragments):
        raise TypeError(f"fragments must be a Fragments from rasterize(), got {type(fragments).__name__}")
    if fragments.face_id.device != device:
        raise ValueError(f"fragments are on {fragments.face_id.device}, the other inputs on {device}")
    if batch is not None and fragments.face_id.shape[0] != batch:
        raise ValueError(f"fragments hold {fragments.face_id.shape[0]} views, mvp has {batch}")


# ----------------------------------------------------------------------------------------------------------------
# rasterize


class _RasterProgram(TapeProgram):
    def __init__(self, resolution):
        super().__init__()
        self.resolution = resolution

    def run(self, verts, faces, mvp):
        dt = verts.dtype
        device = verts.device
        h, w = self.resolution
        b = mvp.shape[0]
        wv = self.input(verts, vec_type(3, dt), verts.requires_grad)
        wf = self.input(faces, wp.int32, False)
        wm = self.input(mvp, mat_type(4, dt), mvp.requires_grad)
        wfid, fid = self.output((b, h, w), wp.int32, torch.int32, device, grad=False, zero=False)
        wbary, bary = self.output((b, h, w, 3), vec_type(3, dt), dt, device, grad=True, zero=False)
        wdepth, depth = self.output((b, h, w), scalar_type(dt), dt, device, grad=True, zero=False)
        screen = self.scratch((b, verts.shape[0], 4), vec_type(4, dt), dt, device, zero=False)
        keys = wp.empty((b, h, w), dtype=wp.int64)
        with self.recording():
            K.launch_project(wv, wm, h, w, screen)
        K.launch_visibility(screen, wf, keys, wfid)
        with self.recording():
            K.launch_barycentrics(screen, wf, wfid, wbary, wdepth)
        return fid, bary, depth


def visibility_raycast(verts: torch.Tensor, faces: torch.Tensor, mvp: torch.Tensor, resolution) -> torch.Tensor:
    """Face ids ``(B, H, W)`` int32 by casting a ray through each pixel centre against a ``wp.Mesh`` BVH (float32).

    The z-buffer in :func:`rasterize` was chosen over this by measurement (docs/PERFORMANCE.md); this stays as an
    independent cross-check of visibility."""
    device = _check_mesh(verts, faces, mvp)
    h, w = _resolution(resolution)
    out = torch.empty((mvp.shape[0], h, w), dtype=torch.int32, device=device)
    with on_device(device):
        points = wp.from_torch(verts.detach().to(torch.float32).contiguous(), dtype=wp.vec3f)
        indices = wp.from_torch(faces.detach().to(torch.int32).reshape(-1).contiguous())
        inv = wp.from_torch(torch.linalg.inv(mvp.detach().to(torch.float64)).to(torch.float32).contiguous(),
                            dtype=wp.mat44f)
        K.launch_raycast(points, indices, inv, wp.from_torch(out))
    return out


def rasterize(verts: torch.Tensor, faces: torch.Tensor, mvp: torch.Tensor, resolution) -> Fragments:
    """Rasterize one mesh into ``B`` views.

    Args:
        verts: ``(V, 3)`` float32/float64 world-space positions (cpu or cuda).
        faces: ``(F, 3)`` int32/int64 vertex indices.
        mvp: ``(B, 4, 4)`` world-to-clip matrices (OpenGL convention), same dtype and device as ``verts``.
        resolution: ``H`` (square) or ``(H, W)``.

    Returns:
        :class:`Fragments`. Visibility is a z-buffer (nearest face per pixel centre, ties to the lower face index);
        ``bary`` and ``depth`` are re-evaluated from ``verts`` and ``mvp`` and carry their gradients.
    """
    device = _check_mesh(verts, faces, mvp)
    h, w = _resolution(resolution)
    faces32 = faces.to(torch.int32)
    fid, bary, depth = apply_program(_RasterProgram((h, w)), device, verts, faces32, mvp)
    return Fragments(face_id=fid, bary=bary, depth=depth)


# ----------------------------------------------------------------------------------------------------------------
# interpolate


class _InterpolateProgram(TapeProgram):
    def run(self, attr, faces, face_id, bary):
        dt = attr.dtype
        b, h, w = face_id.shape
        wa = self.input(attr, scalar_type(dt), attr.requires_grad)
        wf = self.input(faces, wp.int32, False)
        wfid = self.input(face_id, wp.int32, False)
        wb = self.input(bary, vec_type(3, dt), bary.requires_grad)
        wout, out = self.output((b, h, w, attr.shape[2]), scalar_type(dt), dt, attr.device, grad=True, zero=False)
        with self.recording():
            K.launch_interpolate(wa, wf, wfid, wb, wout)
        return (out,)


def interpolate(attributes: torch.Tensor, faces: torch.Tensor, fragments: Fragments) -> torch.Tensor:
    """Interpolate per-vertex attributes over the visible faces.

    Args:
        attributes: ``(V, C)`` or ``(B, V, C)`` float32/float64 (per view when batched).
        faces: ``(F, 3)`` the faces given to ``rasterize``.
        fragments: from ``rasterize``.

    Returns:
        ``(B, H, W, C)``, zero on background; differentiable w.r.t. ``attributes`` and, through
        ``fragments.bary``, the vertex positions.
    """
    check_tensor("attributes", attributes)
    if attributes.dim() not in (2, 3):
        raise ValueError(f"attributes must have shape (V, C) or (B, V, C), got {tuple(attributes.shape)}")
    attr = attributes if attributes.dim() == 3 else attributes.unsqueeze(0)
    device = attributes.device
    _check_fragments(fragments, device)
    b = fragments.face_id.shape[0]
    if attr.shape[0] not in (1, b):
        raise ValueError(f"attributes hold {attr.shape[0]} views, fragments {b}")
    check_index("faces", faces, attr.shape[1], shape=("F", 3))
    check_same_device(attributes=attributes, faces=faces)
    check_same_dtype(attributes=attributes, bary=fragments.bary)
    (out,) = apply_program(_InterpolateProgram(), device, attr, faces.to(torch.int32), fragments.face_id,
                           fragments.bary)
    return out


# ----------------------------------------------------------------------------------------------------------------
# antialias


def edge_adjacency(faces: torch.Tensor) -> torch.Tensor:
    """``(F, 3)`` int32: the face across edge k (vertices k, k+1 mod 3) of each face; -1 on boundary and
    non-manifold edges. Compute once per topology and pass it to ``antialias`` as ``topology``."""
    check_tensor("faces", faces, shape=("F", 3), dtypes=(torch.int32, torch.int64), finite=False)
    f = faces.to(torch.int64)
    nf = f.shape[0]
    adj = torch.full((nf, 3), -1, dtype=torch.int64, device=f.device)
    if nf == 0:
        return adj.to(torch.int32)
    e = torch.stack([f, f.roll(-1, dims=1)], -1).reshape(-1, 2)  # (3F, 2), edge k of face i at 3 i + k
    key = e.min(1).values * (int(f.max()) + 1) + e.max(1).values
    uniq, inv, counts = torch.unique(key, return_inverse=True, return_counts=True)
    manifold = counts[inv] == 2
    order = torch.argsort(inv[manifold], stable=True)
    slots = torch.nonzero(manifold).squeeze(1)[order].reshape(-1, 2)  # pairs of half-edges on one edge
    flat = adj.view(-1)
    flat[slots[:, 0]] = slots[:, 1] // 3
    flat[slots[:, 1]] = slots[:, 0] // 3
    return adj.to(torch.int32)


class _AntialiasProgram(TapeProgram):
    def run(self, image, verts, faces, adjacency, mvp, face_id, depth):
        dt = image.dtype
        device = image.device
        b, h, w, _ = image.shape
        s = scalar_type(dt)
        wi = self.input(image, s, image.requires_grad)
        wv = self.input(verts, vec_type(3, dt), verts.requires_grad)
        wf = self.input(faces, wp.int32, False)
        wadj = self.input(adjacency, wp.int32, False)
        wm = self.input(mvp, mat_type(4, dt), mvp.requires_grad)
        wfid = self.input(face_id, wp.int32, False)
        wd = self.input(depth, s, False)
        wdelta, delta = self.output(tuple(image.shape), s, dt, device, grad=True)
        screen = self.scratch((b, verts.shape[0], 4), vec_type(4, dt), dt, device, zero=False)
        edge = torch.empty((b, h, w, 2), dtype=torch.int32, device=device)
        wedge = wp.from_torch(edge)
        with self.recording():
            K.launch_project(wv, wm, h, w, screen)
        K.launch_antialias_edges(screen, wf, wadj, wfid, wd, wedge)
        # compact the few pixel pairs with a silhouette crossing, so the differentiated kernel touches only them
        active = torch.nonzero(edge.reshape(-1) >= 0).reshape(-1)
        with self.recording():
            K.launch_antialias_blend(screen, wf, wfid, wd, wedge, wp.from_torch(active), wi, wdelta)
        return (delta,)


def antialias(image: torch.Tensor, fragments: Fragments, verts: torch.Tensor, faces: torch.Tensor,
              mvp: torch.Tensor, topology: torch.Tensor | None = None) -> torch.Tensor:
    """Analytic edge antialiasing of a rendered image, giving silhouette gradients w.r.t. vertex positions.

    For each pair of horizontally or vertically adjacent pixels that see different surfaces, the silhouette edge of
    the nearer face is intersected with the segment between the two pixel centres; the pixel on the far side of the
    midpoint takes the other pixel's colour in proportion to how far the edge lies past it (nvdiffrast's scheme).
    Only silhouette edges count: mesh boundaries, and edges between a front- and a back-facing triangle in that
    view (neighbours from ``topology``).

    Args:
        image: ``(B, H, W, C)`` float32/float64, e.g. ``interpolate`` output.
        fragments: the ``rasterize`` result the image was made from.
        verts, faces, mvp: what was given to ``rasterize``.
        topology: ``edge_adjacency(faces)``, computed here when not given (pass it to skip the work).

    Returns:
        ``(B, H, W, C)`` antialiased image, differentiable w.r.t. ``image``, ``verts`` and ``mvp``.
    """
    check_tensor("image", image, shape=("B", "H", "W", "C"))
    device = _check_mesh(verts, faces, mvp)
    _check_fragments(fragments, device, mvp.shape[0])
    check_same_device(image=image, verts=verts)
    check_same_dtype(image=image, verts=verts)
    if tuple(image.shape[:3]) != tuple(fragments.face_id.shape):
        raise ValueError(f"image is {tuple(image.shape[:3])} (B, H, W), fragments {tuple(fragments.face_id.shape)}")
    if topology is None:
        topology = edge_adjacency(faces)
    elif tuple(topology.shape) != (faces.shape[0], 3):
        raise ValueError(f"topology must have shape ({faces.shape[0]}, 3) from edge_adjacency(faces), "
                         f"got {tuple(topology.shape)}")
    (delta,) = apply_program(_AntialiasProgram(), device, image, verts, faces.to(torch.int32),
                             topology.to(torch.int32), mvp, fragments.face_id, fragments.depth.detach())
    return image + delta


# ----------------------------------------------------------------------------------------------------------------
# render


def render(verts: torch.Tensor, faces: torch.Tensor, colors: torch.Tensor, mvp: torch.Tensor, resolution,
           antialiased: bool = True, topology: torch.Tensor | None = None) -> torch.Tensor:
    """RGBA images ``(B, H, W, 4)`` of a vertex-coloured mesh, colour premultiplied by coverage, transparent
    background, row 0 at the bottom. ``colors`` is ``(V, 3)``. Differentiable w.r.t. ``verts`` and ``colors``."""
    check_tensor("colors", colors, shape=(verts.shape[0] if isinstance(verts, torch.Tensor) else None, 3))
    frags = rasterize(verts, faces, mvp, resolution)
    rgb = interpolate(colors, faces, frags)
    alpha = frags.mask.to(rgb.dtype).unsqueeze(-1)
    rgba = torch.cat([rgb, alpha], -1)
    if antialiased:
        rgba = antialias(rgba, frags, verts, faces, mvp, topology)
    return rgba


# ----------------------------------------------------------------------------------------------------------------
# pure-torch references (slow, for tests and profiling)


def _screen_torch(verts, mvp, h, w):
    """(B, V, 2) pixel coordinates, (B, V) NDC z, (B, V) clip w."""
    hom = torch.cat([verts, torch.ones_like(verts[:, :1])], 1)  # (V, 4)
    clip = torch.einsum("bij,vj->bvi", mvp, hom)
    cw = clip[..., 3]
    px = (clip[..., 0] / cw + 1) * 0.5 * w - 0.5
    py = (clip[..., 1] / cw + 1) * 0.5 * h - 0.5
    return torch.stack([px, py], -1), clip[..., 2] / cw, cw, clip[..., 2]


def _edge_t(a, b, c):
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


def rasterize_torch(verts, faces, mvp, resolution, face_id=None, chunk: int = 4096) -> Fragments:
    """Reference of :func:`rasterize`. Visibility by brute force over triangle chunks (or taken from ``face_id``);
    barycentrics and depth by torch autograd."""
    h, w = _resolution(resolution)
    faces = faces.to(torch.int64)
    b = mvp.shape[0]
    scr, zn, cw, cz = _screen_torch(verts, mvp, h, w)
    ys, xs = torch.meshgrid(torch.arange(h, device=verts.device), torch.arange(w, device=verts.device), indexing="ij")
    pix = torch.stack([xs, ys], -1).to(verts.dtype).reshape(1, -1, 1, 2)  # (1, P, 1, 2)
    if face_id is None:
        with torch.no_grad():
            best = torch.full((b, h * w), float("inf"), dtype=verts.dtype, device=verts.device)
            fid = torch.full((b, h * w), -1, dtype=torch.int64, device=verts.device)
            for s in range(0, faces.shape[0], chunk):
                fc = faces[s:s + chunk]
                p = scr[:, fc]  # (B, Fc, 3, 2)
                z = zn[:, fc]
                ok = (cw[:, fc] > 0).all(-1) & (cz[:, fc] >= -cw[:, fc]).all(-1)  # (B, Fc)
                area = _edge_t(p[:, :, 0], p[:, :, 1], p[:, :, 2])  # (B, Fc)
                ok &= area != 0
                pa = [p[:, None, :, i] for i in range(3)]  # (B, 1, Fc, 2)
                l0 = _edge_t(pa[1], pa[2], pix) / area[:, None]
                l1 = _edge_t(pa[2], pa[0], pix) / area[:, None]
                l2 = _edge_t(pa[0], pa[1], pix) / area[:, None]
                zz = l0 * z[:, None, :, 0] + l1 * z[:, None, :, 1] + l2 * z[:, None, :, 2]
                inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0) & ok[:, None] & (zz >= -1) & (zz <= 1)
                zz = torch.where(inside, zz, torch.full_like(zz, float("inf")))
                zmin, arg = zz.min(-1)  # first minimum = lowest face index
                better = zmin < best
                best = torch.where(better, zmin, best)
                fid = torch.where(better, arg + s, fid)
            face_id = fid.reshape(b, h, w).to(torch.int32)
    fid = face_id.to(torch.int64).reshape(b, -1)
    valid = fid >= 0
    f = faces[fid.clamp(min=0)]  # (B, P, 3)
    bi = torch.arange(b, device=verts.device)[:, None, None]
    p = scr[bi, f]  # (B, P, 3, 2)
    pixc = pix.reshape(1, -1, 2)
    area = _edge_t(p[..., 0, :], p[..., 1, :], p[..., 2, :])
    area = torch.where(valid, area, torch.ones_like(area))
    l0 = _edge_t(p[..., 1, :], p[..., 2, :], pixc) / area
    l1 = _edge_t(p[..., 2, :], p[..., 0, :], pixc) / area
    l2 = _edge_t(p[..., 0, :], p[..., 1, :], pixc) / area
    ww = cw[bi, f]
    q = torch.stack([l0, l1, l2], -1) / ww
    bary = q / q.sum(-1, keepdim=True)
    z = zn[bi, f]
    depth = l0 * z[..., 0] + l1 * z[..., 1] + l2 * z[..., 2]
    bary = torch.where(valid[..., None], bary, torch.zeros_like(bary)).reshape(b, h, w, 3)
    depth = torch.where(valid, depth, torch.zeros_like(depth)).reshape(b, h, w)
    return Fragments(face_id=face_id, bary=bary, depth=depth)


def interpolate_torch(attributes, faces, fragments: Fragments) -> torch.Tensor:
    """Reference of :func:`interpolate`."""
    attr = attributes if attributes.dim() == 3 else attributes.unsqueeze(0)
    b, h, w = fragments.face_id.shape
    attr = attr.expand(b, -1, -1)
    fid = fragments.face_id.to(torch.int64).reshape(b, -1)
    valid = fid >= 0
    f = faces.to(torch.int64)[fid.clamp(min=0)]  # (B, P, 3)
    vals = attr[torch.arange(b, device=attr.device)[:, None, None], f]  # (B, P, 3, C)
    out = (vals * fragments.bary.reshape(b, -1, 3, 1)).sum(2)
    out = torch.where(valid[..., None], out, torch.zeros_like(out))
    return out.reshape(b, h, w, -1)


def antialias_torch(image, fragments: Fragments, verts, faces, mvp, topology=None) -> torch.Tensor:
    """Reference of :func:`antialias`, vectorised over pixel pairs."""
    if topology is None:
        topology = edge_adjacency(faces)
    b, h, w, nc = image.shape
    faces = faces.to(torch.int64)
    adj = topology.to(torch.int64)
    scr, _, _, _ = _screen_torch(verts, mvp, h, w)
    fid = fragments.face_id.to(torch.int64)
    depth = fragments.depth.detach()
    out = image.clone()
    ys, xs = torch.meshgrid(torch.arange(h, device=image.device), torch.arange(w, device=image.device), indexing="ij")
    bb = torch.arange(b, device=image.device)[:, None, None].expand(b, h, w)
    ys, xs = ys.expand(b, h, w), xs.expand(b, h, w)
    deltas = []
    for dy, dx in ((0, 1), (1, 0)):
        sl_a = (slice(None), slice(0, h - dy), slice(0, w - dx))
        sl_b = (slice(None), slice(dy, h), slice(dx, w))
        fa, fb = fid[sl_a].reshape(-1), fid[sl_b].reshape(-1)
        da, db = depth[sl_a].reshape(-1), depth[sl_b].reshape(-1)
        bi = bb[sl_a].reshape(-1)
        ya, xa = ys[sl_a].reshape(-1), xs[sl_a].reshape(-1)
        yb, xb = ys[sl_b].reshape(-1), xs[sl_b].reshape(-1)
        diff = fa != fb
        a_front = (fa >= 0) & ((fb < 0) | (da <= db))
        f = torch.where(a_front, fa, fb)
        iy, ix = torch.where(a_front, ya, yb), torch.where(a_front, xa, xb)
        oy, ox = torch.where(a_front, yb, ya), torch.where(a_front, xb, xa)
        sel = diff.nonzero().squeeze(1)
        f, bi, iy, ix, oy, ox = (t[sel] for t in (f, bi, iy, ix, oy, ox))
        p = scr[bi[:, None], faces[f]]  # (P, 3, 2)
        sgn = torch.sign(_edge_t(p[:, 0], p[:, 1], p[:, 2]))
        pin = torch.stack([ix, iy], -1).to(image.dtype)
        pout = torch.stack([ox, oy], -1).to(image.dtype)
        ts = []
        for k in range(3):
            a, c = p[:, k], p[:, (k + 1) % 3]
            e_in, e_out = sgn * _edge_t(a, c, pin), sgn * _edge_t(a, c, pout)
            crosses = (e_in >= 0) & (e_out < 0)
            t = torch.where(crosses, e_in / torch.where(crosses, e_in - e_out, torch.ones_like(e_in)),
                            torch.full_like(e_in, 2.0))
            ts.append(t)
        ts = torch.stack(ts, -1)
        t, k = ts.min(-1)  # first minimum, as the kernel's strict comparisons
        g = adj[f, k]
        pg = scr[bi[:, None], faces[g.clamp(min=0)]]
        same_facing = (g >= 0) & (torch.sign(_edge_t(pg[:, 0], pg[:, 1], pg[:, 2])) == sgn)
        keep = (t <= 1.0) & ~same_facing
        t, bi, iy, ix, oy, ox = t[keep], bi[keep], iy[keep], ix[keep], oy[keep], ox[keep]
        c_in, c_out = image[bi, iy, ix], image[bi, oy, ox]
        far = (t > 0.5)[:, None]
        d_out = torch.where(far, (t - 0.5)[:, None] * (c_in - c_out), torch.zeros_like(c_in))
        d_in = torch.where(far, torch.zeros_like(c_in), (0.5 - t)[:, None] * (c_out - c_in))
        deltas += [(bi, oy, ox, d_out), (bi, iy, ix, d_in)]
    for bi, y, x, d in deltas:
        out = out.index_put((bi, y, x), d, accumulate=True)
    return out
