"""Mesh and point-cloud quality metrics: surface sampling, Chamfer-L1, Hausdorff, normal consistency, watertightness.

    from tow3d_warp.metrics import sample_surface, chamfer_l1, normal_consistency, watertight
    pa, na = sample_surface(mesh_a.verts, mesh_a.faces, 20_000, seed=0)
    pb, nb = sample_surface(verts_b, faces_b, 20_000, seed=1)
    cd = chamfer_l1(pa, pb)                        # world units (the shapes live in [-0.5, 0.5]^3)
    nc = normal_consistency(pa, na, pb, nb)        # in [0, 1], 1 = every nearest neighbour has a parallel normal
    closed = watertight(mesh_a.verts, mesh_a.faces)

Definitions (``A``, ``B`` point sets, ``d(a, B) = min_b ||a - b||_2``, Euclidean, not squared):

* ``chamfer_l1(A, B) = 1/2 (mean_a d(a, B) + mean_b d(b, A))``: the "Chamfer-L1" of Occupancy Networks
  (Mescheder et al. 2019, the mean of accuracy and completeness), as used by most later mesh-reconstruction work.
  Symmetric; 0 for identical sets. Some papers report the SUM of the two means (twice this value) or squared
  distances (``"Chamfer-L2"``); neither is computed here.
* ``hausdorff(A, B) = max(max_a d(a, B), max_b d(b, A))``: the symmetric Hausdorff distance of the sets.
* ``normal_consistency(A, nA, B, nB) = 1/2 (mean_a |<n_a, n_nn(a)>| + mean_b |<n_b, n_nn(b)>|)`` with ``nn(a)`` the
  nearest point of ``B`` (Euclidean) and unit normals (the inputs are normalised here): Occupancy Networks' "normal
  consistency". The absolute value makes it insensitive to flipped orientation.

Nearest neighbours are exact (brute force over blocks of ``chunk`` query points, float64, so memory stays at
``chunk * len(B)`` floats; see :func:`nn_distances`) on the inputs' device; the metrics are returned as Python
floats. :func:`surface_metrics` gives all three from one nearest-neighbour pass per direction. Cost: about 1-3 s
per direction for 20k x 20k points on one CPU core. Inputs may be torch tensors or anything ``torch.as_tensor`` takes (numpy arrays, lists).

Every function checks its inputs and raises ``ValueError`` (``TypeError`` for a wrong kind of object) with a message
naming the argument: wrong shapes, empty sets or meshes, NaN/Inf coordinates, out-of-range face indices, zero-area
meshes, zero normals.
"""

from __future__ import annotations

import numbers

import torch

__all__ = [
    "DEFAULT_CHUNK",
    "chamfer_l1",
    "component_labels",
    "connected_components",
    "hausdorff",
    "nn_distances",
    "normal_consistency",
    "sample_surface",
    "surface_metrics",
    "watertight",
]

#: query points per distance block: a block holds ``chunk * len(B)`` float64 distances (1024 x 20k points = 160 MB)
DEFAULT_CHUNK = 1024


# --------------------------------------------------------------------------------------------------------------
# input checks


def _as_tensor(name: str, x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    try:
        return torch.as_tensor(x)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"{name} must be a tensor or array-like, got {type(x).__name__}") from exc


def _points(name: str, x, *, allow_empty: bool = False) -> torch.Tensor:
    t = _as_tensor(name, x)
    if not (t.dtype.is_floating_point or t.dtype in (torch.int32, torch.int64)) or t.dtype == torch.bool:
        raise TypeError(f"{name} must hold real numbers, got dtype {str(t.dtype).replace('torch.', '')}")
    if t.dim() != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(t.shape)}")
    if t.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty (shape (0, 3)): at least one point is needed")
    t = t.to(torch.float64)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or Inf values")
    return t


def _faces(name: str, x, n_verts: int) -> torch.Tensor:
    t = _as_tensor(name, x)
    if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
        raise TypeError(f"{name} must be an integer tensor, got dtype {str(t.dtype).replace('torch.', '')}")
    if t.dim() != 2 or t.shape[1] != 3:
        raise ValueError(f"{name} must have shape (F, 3), got {tuple(t.shape)}")
    if t.shape[0] == 0:
        raise ValueError(f"{name} is empty (shape (0, 3)): the mesh has no triangle")
    t = t.to(torch.int64)
    lo, hi = int(t.min()), int(t.max())
    if lo < 0 or hi >= n_verts:
        raise ValueError(f"{name} indices must lie in [0, {n_verts}) (the number of vertices), got {lo}..{hi}")
    return t


def _mesh(verts, faces) -> tuple[torch.Tensor, torch.Tensor]:
    v = _points("verts", verts)
    return v, _faces("faces", faces, v.shape[0]).to(v.device)


def _chunk(chunk) -> int:
    if isinstance(chunk, bool) or not isinstance(chunk, numbers.Integral) or chunk < 1:
        raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
    return int(chunk)


def _same_device(**named) -> None:
    devices = {k: v.device for k, v in named.items()}
    if len(set(devices.values())) > 1:
        raise ValueError("inputs must be on one device, got " + ", ".join(f"{k} on {d}" for k, d in devices.items()))


# --------------------------------------------------------------------------------------------------------------
# sampling


def sample_surface(verts, faces, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` points uniformly distributed over the surface area of a triangle mesh, with their face normals.

    Faces are drawn with probability proportional to their area (with replacement), then a point uniformly inside
    each drawn face (barycentrics ``(1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2)``). Deterministic: all random
    numbers come from ``torch.Generator().manual_seed(seed)`` on the CPU, so a seed gives the same points on
    every machine and device.

    Args:
        verts: ``(V, 3)`` vertex positions (float; any device).
        faces: ``(F, 3)`` integer vertex indices in ``[0, V)``, ``F >= 1``.
        n: number of points, ``>= 1``.
        seed: non-negative int.

    Returns:
        ``(points (n, 3), normals (n, 3))`` in ``verts``' floating dtype (float32 for integer input) and device.
        ``normals`` are the unit normals of the faces the points lie on, oriented by the right-hand rule of the
        face's vertex order (outward for a counter-clockwise-from-outside mesh).

    Raises:
        ValueError: wrong shapes, no faces, indices out of range, NaN/Inf vertices, ``n < 1``, a negative seed, or a
            mesh of zero total area (every face degenerate).
    """
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    src = _as_tensor("verts", verts)
    out_dtype = src.dtype if src.dtype.is_floating_point else torch.float32
    v, f = _mesh(verts, faces)
    tri = v[f]  # (F, 3, 3) float64
    cross = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    double_area = cross.norm(dim=1)
    total = float(double_area.sum())
    if not total > 0:
        raise ValueError("the mesh has zero surface area (every face is degenerate): no surface points to sample")
    g = torch.Generator().manual_seed(int(seed))
    face = torch.multinomial(double_area.cpu() / total, int(n), replacement=True, generator=g)
    r = torch.rand((int(n), 2), generator=g, dtype=torch.float64)
    s = r[:, :1].sqrt()
    w = torch.cat([1 - s, s * (1 - r[:, 1:]), s * r[:, 1:]], dim=1).to(v.device)
    face = face.to(v.device)
    points = (w[:, :, None] * tri[face]).sum(dim=1)
    normals = cross[face] / double_area[face].clamp_min(1e-300)[:, None]
    return points.to(out_dtype), normals.to(out_dtype)


# --------------------------------------------------------------------------------------------------------------
# nearest neighbours and point-set distances


def nn_distances(a_pts, b_pts, *, chunk: int = DEFAULT_CHUNK) -> tuple[torch.Tensor, torch.Tensor]:
    """For every point of ``a_pts (N, 3)`` its Euclidean distance to the nearest point of ``b_pts (M, 3)`` and that
    point's index: ``(dist (N,) float64, index (N,) int64)`` on the inputs' device.

    Brute force over blocks of ``chunk`` query points: squared distances ``|a|^2 + |b|^2 - 2 a.b`` by one matrix
    product per block (the :func:`torch.cdist` "mm" formulation) in float64 after centring both sets at their
    common mean select the nearest point; its distance is then recomputed directly as ``|a - b|`` (so identical
    points give exactly 0). The selection can differ from the true nearest neighbour only among points whose
    squared distances agree to float64 rounding (~1e-16 for unit-box coordinates)."""
    a = _points("a_pts", a_pts)
    b = _points("b_pts", b_pts)
    _same_device(a_pts=a, b_pts=b)
    chunk = _chunk(chunk)
    centre = torch.cat([a, b]).mean(dim=0)
    a, b = a - centre, b - centre
    bt = b.t().contiguous()
    b2 = b.square().sum(dim=1)[None, :]
    idx = []
    for block in a.split(chunk):
        d2 = torch.addmm(b2, block, bt, alpha=-2.0).add_(block.square().sum(dim=1, keepdim=True))
        idx.append(d2.argmin(dim=1))
    idx = torch.cat(idx)
    return (a - b[idx]).norm(dim=1), idx


def surface_metrics(a_pts, a_nrm, b_pts, b_nrm, *, chunk: int = DEFAULT_CHUNK) -> dict:
    """All three point-set metrics from one nearest-neighbour pass in each direction:
    ``{"chamfer_l1", "hausdorff", "normal_consistency", "accuracy", "completeness"}`` (floats), where
    ``accuracy = mean_a d(a, B)`` and ``completeness = mean_b d(b, A)`` (so ``chamfer_l1`` is their mean).
    Arguments as for :func:`normal_consistency`; ``a`` is conventionally the reconstruction, ``b`` the target."""
    a = _points("a_pts", a_pts)
    b = _points("b_pts", b_pts)
    na = _unit_normals("a_nrm", a_nrm, a.shape[0], "a_pts")
    nb = _unit_normals("b_nrm", b_nrm, b.shape[0], "b_pts")
    _same_device(a_pts=a, a_nrm=na, b_pts=b, b_nrm=nb)
    d_ab, i_ab = nn_distances(a, b, chunk=chunk)
    d_ba, i_ba = nn_distances(b, a, chunk=chunk)
    c_ab = (na * nb[i_ab]).sum(dim=1).abs().clamp(max=1.0)
    c_ba = (nb * na[i_ba]).sum(dim=1).abs().clamp(max=1.0)
    acc, comp = float(d_ab.mean()), float(d_ba.mean())
    return {
        "chamfer_l1": 0.5 * (acc + comp),
        "hausdorff": max(float(d_ab.max()), float(d_ba.max())),
        "normal_consistency": 0.5 * (float(c_ab.mean()) + float(c_ba.mean())),
        "accuracy": acc,
        "completeness": comp,
    }


def chamfer_l1(a_pts, b_pts, *, chunk: int = DEFAULT_CHUNK) -> float:
    """Chamfer-L1 distance ``1/2 (mean_a min_b |a - b| + mean_b min_a |a - b|)`` (Euclidean distances, not
    squared; Occupancy Networks' definition, see the module docstring). Symmetric, in the points' units.

    Args:
        a_pts: ``(N, 3)``, ``N >= 1``, finite.
        b_pts: ``(M, 3)``, ``M >= 1``, finite, same device.
        chunk: query points per cdist block (memory ``chunk * max(N, M)`` float64).
    """
    d_ab, _ = nn_distances(a_pts, b_pts, chunk=chunk)
    d_ba, _ = nn_distances(b_pts, a_pts, chunk=chunk)
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def hausdorff(a_pts, b_pts, *, chunk: int = DEFAULT_CHUNK) -> float:
    """Symmetric Hausdorff distance ``max(max_a min_b |a - b|, max_b min_a |a - b|)`` of two point sets
    (``(N, 3)`` and ``(M, 3)``, non-empty, finite, one device)."""
    d_ab, _ = nn_distances(a_pts, b_pts, chunk=chunk)
    d_ba, _ = nn_distances(b_pts, a_pts, chunk=chunk)
    return max(float(d_ab.max()), float(d_ba.max()))


def _unit_normals(name: str, nrm, n_points: int, pts_name: str) -> torch.Tensor:
    t = _points(name, nrm)
    if t.shape[0] != n_points:
        raise ValueError(f"{name} must have one normal per point of {pts_name}: shape ({n_points}, 3), "
                         f"got {tuple(t.shape)}")
    length = t.norm(dim=1)
    if bool((length <= 1e-12).any()):
        raise ValueError(f"{name} contains {int((length <= 1e-12).sum())} zero-length normal(s)")
    return t / length[:, None]


def normal_consistency(a_pts, a_nrm, b_pts, b_nrm, *, chunk: int = DEFAULT_CHUNK) -> float:
    """Normal consistency in ``[0, 1]``: ``1/2 (mean_a |<n_a, n_nn(a)>| + mean_b |<n_b, n_nn(b)>|)``, where
    ``nn(a)`` is the nearest point of ``b_pts`` (Euclidean) and the normals are normalised first. The absolute
    value ignores orientation (a flipped surface still scores 1).

    Args:
        a_pts, a_nrm: ``(N, 3)`` points and their normals (non-zero), e.g. from :func:`sample_surface`.
        b_pts, b_nrm: ``(M, 3)`` likewise; all on one device.
    """
    return surface_metrics(a_pts, a_nrm, b_pts, b_nrm, chunk=chunk)["normal_consistency"]


# --------------------------------------------------------------------------------------------------------------
# topology


def watertight(verts, faces) -> bool:
    """Whether a triangle mesh is closed and consistently oriented: every edge is shared by exactly two faces,
    which traverse it in opposite directions (each directed edge ``(i, j)`` occurs exactly once, and so does
    ``(j, i)``). Vertices are compared by index (no welding of coincident positions); a face that repeats a
    vertex makes the mesh not watertight. The vertex positions only serve the checks (shape, finiteness, index
    range).

    Equivalent to trimesh's ``is_watertight and is_winding_consistent`` on the same (unprocessed) faces.

    Raises:
        ValueError: wrong shapes, no faces, indices out of range or NaN/Inf vertices.
    """
    v, f = _mesh(verts, faces)
    if bool(((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])).any()):
        return False
    n = v.shape[0]
    src = f.reshape(-1)
    dst = f.roll(-1, dims=1).reshape(-1)
    directed = src * n + dst
    uniq, counts = torch.unique(directed, return_counts=True)
    if bool((counts != 1).any()):
        return False  # a directed edge used twice: inconsistent winding or more than two faces on an edge
    reverse = dst * n + src
    # every directed edge needs its reverse: the sets of directed and reversed edges must coincide
    return bool(torch.isin(reverse, uniq).all())


def component_labels(faces: torch.Tensor, n_verts: int) -> torch.Tensor:
    """(n_verts,) int64 label per vertex of its connected piece (faces sharing a vertex index are connected; the
    label is the piece's smallest vertex index); vertices referenced by no face keep their own index."""
    f = faces.long()
    label = torch.arange(int(n_verts), device=f.device)
    e0 = torch.cat([f[:, 0], f[:, 1], f[:, 2]])
    e1 = torch.cat([f[:, 1], f[:, 2], f[:, 0]])
    while True:
        # hook: each vertex takes the smallest label among its edges' ends, then pointer jumping to the roots
        m = torch.minimum(label[e0], label[e1])
        new = label.clone()
        new.scatter_reduce_(0, e0, m, reduce="amin")
        new.scatter_reduce_(0, e1, m, reduce="amin")
        while True:
            jumped = new[new]
            if torch.equal(jumped, new):
                break
            new = jumped
        if torch.equal(new, label):
            return label
        label = new


def connected_components(verts, faces) -> int:
    """Number of connected pieces of a triangle mesh: faces are connected when they share a vertex (by index).
    Vertices referenced by no face are ignored. Raises ValueError like :func:`watertight`."""
    v, f = _mesh(verts, faces)
    label = component_labels(f, v.shape[0])
    return int(torch.unique(label[torch.unique(f.reshape(-1))]).numel())
