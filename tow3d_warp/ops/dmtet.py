"""Differentiable marching tetrahedra (DMTet): a tet grid, the torch op over kernels/dmtet.py, and a torch reference.

Output ordering (identical in :func:`marching_tets` and :func:`marching_tets_torch`):

* vertices: one per unique crossed tet edge ``(a, b)``, ``a < b`` global vertex indices, sorted by
  ``(a, b)`` lexicographically (ascending key ``a * Nv + b``);
* faces: by tet index, then the case table's triangle order within the tet (0 then 1); the corners of a face
  follow the table's orientation, so normals (right-hand rule) point outward, from ``sdf > 0`` to ``sdf <= 0``,
  provided every input tet has positive signed volume (as :func:`tet_grid`'s do).
"""

from __future__ import annotations

import itertools

import torch
import warp as wp

from ..kernels import dmtet as K
from ._bridge import TapeProgram, apply_program, check_index, check_same_device, check_same_dtype, check_tensor
from ._bridge import on_device, scalar_type, vec_type

# ----------------------------------------------------------------------------------------------------------------
# the grid


def _kuhn_offsets() -> list[list[tuple[int, int, int]]]:
    """Six tets of the unit cube around its main diagonal (0,0,0)-(1,1,1), one per axis permutation, each with
    positive signed volume (odd permutations get their middle two vertices swapped)."""
    tets = []
    for perm in itertools.permutations(range(3)):
        path = [(0, 0, 0)]
        for axis in perm:
            p = list(path[-1])
            p[axis] = 1
            path.append(tuple(p))
        inversions = sum(1 for i in range(3) for j in range(i + 1, 3) if perm[i] > perm[j])
        if inversions % 2:
            path[1], path[2] = path[2], path[1]
        tets.append(path)
    return tets


def tet_grid(resolution: int, device=None, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """A regular, conforming tetrahedral grid of the unit cube ``[-0.5, 0.5]^3``.

    The cube is split into ``resolution`` cells per axis and every cell into 6 tets around its main diagonal
    (Kuhn / Freudenthal subdivision). Every cell uses the same split, so the face diagonals of neighbouring cells
    match and the grid is conforming (each interior triangle is shared by exactly two tets): marching tets on it
    gives closed meshes.

    Args:
        resolution: cells per axis, ``>= 1``.
        device: torch device of the result (default cpu).
        dtype: float dtype of the vertices.

    Returns:
        ``verts``: ``((resolution + 1)^3, 3)``, vertex ``(i, j, k)`` (x, y, z grid indices) at row
        ``(i * (R + 1) + j) * (R + 1) + k`` with position ``(i, j, k) / R - 0.5``;
        ``tets``: ``(6 * resolution^3, 4)`` int64, cell-major (6 consecutive tets per cell), every tet with
        positive signed volume ``det[v1 - v0, v2 - v0, v3 - v0] > 0``.
    """
    if isinstance(resolution, bool) or not isinstance(resolution, int):
        raise TypeError(f"resolution must be an int, got {type(resolution).__name__}")
    if resolution < 1:
        raise ValueError(f"resolution must be >= 1, got {resolution}")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"dtype must be float32 or float64, got {str(dtype).replace('torch.', '')}")
    device = torch.device("cpu" if device is None else device)
    r, n = resolution, resolution + 1
    coord = torch.arange(n, device=device, dtype=dtype) / r - 0.5
    gx, gy, gz = torch.meshgrid(coord, coord, coord, indexing="ij")
    verts = torch.stack([gx, gy, gz], -1).reshape(-1, 3)
    cell = torch.arange(r, device=device, dtype=torch.int64)
    base = ((cell[:, None, None] * n + cell[None, :, None]) * n + cell[None, None, :]).reshape(-1)
    offsets = torch.tensor(
        [[(dx * n + dy) * n + dz for dx, dy, dz in tet] for tet in _kuhn_offsets()], dtype=torch.int64, device=device
    )  # (6, 4)
    tets = (base[:, None, None] + offsets[None]).reshape(-1, 4)
    return verts, tets


# ----------------------------------------------------------------------------------------------------------------
# validation


def _check_inputs(verts, tets, sdf, deformation) -> tuple[torch.device, torch.Tensor]:
    check_tensor("verts", verts, shape=("Nv", 3))
    nv = verts.shape[0]
    check_tensor("tets", tets, shape=("Nt", 4), dtypes=(torch.int32, torch.int64), finite=False)
    check_tensor("sdf", sdf)
    if not (sdf.dim() == 1 or (sdf.dim() == 2 and sdf.shape[1] == 1)) or sdf.shape[0] != nv:
        raise ValueError(f"sdf must have shape (Nv,) or (Nv, 1) with Nv = {nv} (rows of verts), got {tuple(sdf.shape)}")
    if deformation is not None:
        check_tensor("deformation", deformation, shape=(nv, 3))
    device = check_same_device(verts=verts, tets=tets, sdf=sdf, deformation=deformation)
    check_same_dtype(verts=verts, sdf=sdf, deformation=deformation)
    check_index("tets", tets, nv)
    return device, sdf.reshape(-1)


# ----------------------------------------------------------------------------------------------------------------
# the Warp op


def _topology(tets: torch.Tensor, sdf: torch.Tensor, num_verts: int, device: torch.device):
    """Non-differentiable pass: (edges (M, 2) int32, faces (F, 3) int64), or None when no tet is crossed."""
    tets = tets.contiguous()
    sdf = sdf.detach().contiguous()
    with on_device(device):
        wtets = wp.from_torch(tets)
        wsdf = wp.from_torch(sdf, dtype=scalar_type(sdf.dtype))
        ntri = torch.empty(tets.shape[0], dtype=torch.int32, device=device)
        K.launch_classify(wtets, wsdf, wp.from_torch(ntri))
        active = torch.nonzero(ntri).reshape(-1)
        if active.numel() == 0:
            return None
        count = ntri[active]
        first = torch.cumsum(count, 0, dtype=torch.int32)
        num_faces = int(first[-1])
        first -= count
        active = active.to(torch.int32)
        keys = torch.empty(3 * num_faces, dtype=torch.int64, device=device)
        K.launch_emit(wtets, wsdf, wp.from_torch(active), wp.from_torch(first), num_verts, wp.from_torch(keys))
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    lo = torch.div(uniq, num_verts, rounding_mode="floor")
    edges = torch.stack([lo, uniq - lo * num_verts], 1).to(torch.int32)
    return edges, inverse.reshape(num_faces, 3)


class _InterpolateProgram(TapeProgram):
    """Zero crossings on the crossed edges; differentiated by Warp's automatic adjoint under the tape."""

    def __init__(self, edges: torch.Tensor):
        super().__init__()
        self.edges = edges  # kept alive with the tape (the Warp array is a zero-copy view)

    def run(self, verts: torch.Tensor, sdf: torch.Tensor, deformation: torch.Tensor | None = None):
        dtype = verts.dtype
        s, v3 = scalar_type(dtype), vec_type(3, dtype)
        wverts = self.input(verts, v3, verts.requires_grad)
        wsdf = self.input(sdf, s, sdf.requires_grad)
        wdef = None if deformation is None else self.input(deformation, v3, deformation.requires_grad)
        wedges = wp.from_torch(self.edges, dtype=wp.int32)
        wout, out = self.output((self.edges.shape[0], 3), v3, dtype, verts.device, grad=True)
        with self.tape:
            K.launch_interpolate(wverts, wdef, wsdf, wedges, wout)
        return (out,)


def marching_tets(
    verts: torch.Tensor, tets: torch.Tensor, sdf: torch.Tensor, deformation: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Extract the ``sdf = 0`` surface of a tet mesh by marching tetrahedra (DMTet), differentiably.

    Args:
        verts: ``(Nv, 3)`` float32 or float64 grid vertices, on cpu or cuda.
        tets: ``(Nt, 4)`` int32 or int64 vertex indices in ``[0, Nv)``, same device. Each tet must have positive
            signed volume for outward normals (as :func:`tet_grid` gives); a conforming grid gives closed meshes.
        sdf: ``(Nv,)`` or ``(Nv, 1)``, same dtype and device; ``sdf > 0`` is INSIDE, ``sdf <= 0`` outside.
        deformation: optional ``(Nv, 3)`` offsets added to ``verts`` before extraction (DMTet's deformation).

    Returns:
        ``mesh_verts``: ``(M, 3)``, one vertex per unique tet edge whose endpoints ``a, b`` lie on opposite sides,
        at the linear zero crossing ``p = (p_a s_b - p_b s_a) / (s_b - s_a)`` of ``p = verts (+ deformation)``;
        ``mesh_faces``: ``(F, 3)`` int64, 1 or 2 triangles per crossed tet, welded (shared vertices) and oriented
        with outward normals (from ``sdf > 0`` towards ``sdf <= 0``). Ordering: see the module docstring.
        With no crossed tet both are empty ``(0, 3)``. ``mesh_verts`` is differentiable w.r.t. ``sdf``,
        ``deformation`` and ``verts``; the topology (which edges and faces) is not.
    """
    device, sdf = _check_inputs(verts, tets, sdf, deformation)
    topo = _topology(tets, sdf, verts.shape[0], device)
    if topo is None:
        zero = 0 * sdf.sum() + 0 * verts.sum() + (0 if deformation is None else 0 * deformation.sum())
        return verts.new_zeros((0, 3)) + zero, torch.zeros((0, 3), dtype=torch.int64, device=device)
    edges, faces = topo
    extra = () if deformation is None else (deformation,)
    (mesh_verts,) = apply_program(_InterpolateProgram(edges), device, verts, sdf, *extra)
    return mesh_verts, faces


# ----------------------------------------------------------------------------------------------------------------
# torch reference


def marching_tets_torch(
    verts: torch.Tensor, tets: torch.Tensor, sdf: torch.Tensor, deformation: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pure-torch (vectorised, autograd) reference of :func:`marching_tets`: the same vertices and faces in the same
    order (see the module docstring)."""
    device, sdf = _check_inputs(verts, tets, sdf, deformation)
    pos = verts if deformation is None else verts + deformation
    num_verts = verts.shape[0]
    tets = tets.long()
    with torch.no_grad():
        inside = sdf[tets] > 0  # (Nt, 4)
        code = (inside.long() * torch.tensor([1, 2, 4, 8], device=device)).sum(1)
        tri_flat, edge_flat = K.flat_tables()
        tri_table = torch.tensor(tri_flat, dtype=torch.int64, device=device).reshape(16, 2, 3)
        edge_table = torch.tensor(edge_flat, dtype=torch.int64, device=device).reshape(6, 2)
        active = torch.nonzero((code != 0) & (code != 15)).reshape(-1)
        local = tri_table[code[active]]  # (A, 2, 3) local edge ids, -1 where no second triangle
        valid = local[:, :, 0] >= 0  # (A, 2)
        tet_of = active[:, None].expand(-1, 2)[valid]  # (F,) tet of each face, tet-major then triangle order
        face_edges = local[valid]  # (F, 3)
        ends = tets[tet_of[:, None, None], edge_table[face_edges]]  # (F, 3, 2) global endpoints
        a, b = ends.min(-1).values, ends.max(-1).values
        uniq, inverse = torch.unique(a * num_verts + b, sorted=True, return_inverse=True)
        ea = torch.div(uniq, num_verts, rounding_mode="floor")
        eb = uniq - ea * num_verts
    sa, sb = sdf[ea][:, None], sdf[eb][:, None]
    mesh_verts = (pos[ea] * sb - pos[eb] * sa) / (sb - sa)
    return mesh_verts, inverse.reshape(-1, 3)
