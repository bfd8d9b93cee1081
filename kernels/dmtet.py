"""Marching tetrahedra (DMTet surface extraction): the case table and the Warp kernels, no torch.

Conventions (shared with ``tow3d_warp.ops.dmtet``):

* a vertex is INSIDE when its sdf is ``> 0``; ``sdf <= 0`` is outside (an exact zero counts as outside);
* the six local edges of a tet ``(v0, v1, v2, v3)`` are numbered ``EDGES`` = (0,1) (0,2) (0,3) (1,2) (1,3) (2,3);
* the case code of a tet is ``sum(inside[i] << i)``; ``TRI_TABLE[code]`` lists 0, 1 or 2 triangles, each as three
  local edge ids, ordered so that the triangle normal (right-hand rule) points from inside to outside when the
  tet has positive signed volume ``det[v1 - v0, v2 - v0, v3 - v0] > 0``. The table is derived (and its
  orientation checked) below rather than typed in.

Passes (the topology is not differentiable, the vertex positions are):

1. ``mt_classify``: one thread per tet, the number of triangles it emits;
2. (compaction and prefix sum of the counts, done by the caller);
3. ``mt_emit``: one thread per active tet, writes for each triangle corner the key ``min(a, b) * Nv + max(a, b)``
   of the global edge ``(a, b)`` it lies on (the caller de-duplicates the keys into output vertices);
4. ``mt_interpolate`` / ``mt_interpolate_deformed``: one thread per unique crossed edge, the linear zero
   crossing ``p = (p_a s_b - p_b s_a) / (s_b - s_a)`` with ``p = verts (+ deformation)``. Written to be
   differentiated by Warp's automatic adjoint under a ``wp.Tape``.

Kernels are generic over float32 / float64 values and int32 / int64 tet indices.
"""

from __future__ import annotations

from typing import Any

import warp as wp

EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _edge_id(a: int, b: int) -> int:
    return EDGES.index((min(a, b), max(a, b)))


def _build_tri_table() -> tuple[tuple[tuple[int, int, int], ...], ...]:
    """The 16-case table, oriented on the reference tet (positive volume) and checked there."""
    ref = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def sub(p, q):
        return tuple(a - b for a, b in zip(p, q))

    def cross(p, q):
        return (p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0])

    def dot(p, q):
        return sum(a * b for a, b in zip(p, q))

    def mid(e):
        a, b = EDGES[e]
        return tuple(0.5 * (x + y) for x, y in zip(ref[a], ref[b]))

    table = []
    for code in range(16):
        ins = [v for v in range(4) if (code >> v) & 1]
        outs = [v for v in range(4) if not (code >> v) & 1]
        if len(ins) in (0, 4):
            tris = []
        elif len(ins) in (1, 3):
            lone = ins[0] if len(ins) == 1 else outs[0]
            tris = [[_edge_id(lone, v) for v in range(4) if v != lone]]
        else:  # a quad on edges ac, ad, bd, bc (cyclic), split along the diagonal ac-bd
            (a, b), (c, d) = ins, outs
            ac, ad, bd, bc = _edge_id(a, c), _edge_id(a, d), _edge_id(b, d), _edge_id(b, c)
            tris = [[ac, ad, bd], [ac, bd, bc]]
        for tri in tris:
            p0, p1, p2 = (mid(e) for e in tri)
            n = cross(sub(p1, p0), sub(p2, p0))
            if dot(n, sub(ref[outs[0]], p0)) < 0.0:
                tri[1], tri[2] = tri[2], tri[1]
            p0, p1, p2 = (mid(e) for e in tri)
            n = cross(sub(p1, p0), sub(p2, p0))
            if not (all(dot(n, sub(ref[v], p0)) > 0 for v in outs) and all(dot(n, sub(ref[v], p0)) < 0 for v in ins)):
                raise RuntimeError(f"marching-tets table: case {code} triangle {tri} does not separate the tet")
        table.append(tuple(tuple(t) for t in tris))
    return tuple(table)


TRI_TABLE = _build_tri_table()
NUM_TRI = tuple(len(t) for t in TRI_TABLE)


def flat_tables() -> tuple[list[int], list[int]]:
    """(tri_table, edge_table) as flat int lists: tri_table[code * 6 + k * 3 + j] (-1: no triangle k),
    edge_table[2 * e + {0, 1}] the local endpoints of edge e."""
    tri = []
    for tris in TRI_TABLE:
        rows = [list(t) for t in tris] + [[-1, -1, -1]] * (2 - len(tris))
        tri += [e for row in rows for e in row]
    edge = [v for e in EDGES for v in e]
    return tri, edge


# ----------------------------------------------------------------------------------------------------------------
# kernels


@wp.func
def _case(tets: wp.array2d(dtype=Any), sdf: wp.array(dtype=Any), t: int):
    """Case code of tet t: bit i set when its vertex i is inside (sdf > 0)."""
    s0 = sdf[int(tets[t, 0])]
    zero = type(s0)(0.0)
    code = int(0)
    if s0 > zero:
        code = code + 1
    if sdf[int(tets[t, 1])] > zero:
        code = code + 2
    if sdf[int(tets[t, 2])] > zero:
        code = code + 4
    if sdf[int(tets[t, 3])] > zero:
        code = code + 8
    return code


@wp.func
def _num_tri(code: int):
    """0 triangles for codes 0 and 15, 2 when two vertices are inside, else 1."""
    n = (code & 1) + ((code >> 1) & 1) + ((code >> 2) & 1) + ((code >> 3) & 1)
    if n == 0 or n == 4:
        return 0
    if n == 2:
        return 2
    return 1


@wp.kernel
def mt_classify(
    tets: wp.array2d(dtype=Any),
    sdf: wp.array(dtype=Any),
    # outputs
    ntri: wp.array(dtype=wp.int32),
):
    t = wp.tid()
    ntri[t] = _num_tri(_case(tets, sdf, t))


@wp.kernel
def mt_emit(
    tets: wp.array2d(dtype=Any),
    sdf: wp.array(dtype=Any),
    active: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    tri_table: wp.array(dtype=wp.int32),
    edge_table: wp.array(dtype=wp.int32),
    num_verts: wp.int64,
    # outputs
    keys: wp.array(dtype=wp.int64),
):
    """keys[3 f + j]: edge key of corner j of triangle f; the triangles of active tet i start at first[i]."""
    i = wp.tid()
    t = active[i]
    code = _case(tets, sdf, t)
    f = first[i]
    for k in range(2):
        if tri_table[code * 6 + k * 3] >= 0:
            for j in range(3):
                e = tri_table[code * 6 + k * 3 + j]
                a = wp.int64(tets[t, edge_table[2 * e]])
                b = wp.int64(tets[t, edge_table[2 * e + 1]])
                keys[3 * f + j] = wp.min(a, b) * num_verts + wp.max(a, b)
            f = f + 1


@wp.func
def _crossing(pa: Any, pb: Any, sa: Any, sb: Any):
    return (pa * sb - pb * sa) / (sb - sa)


@wp.kernel
def mt_interpolate(
    verts: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    edges: wp.array2d(dtype=wp.int32),
    # outputs
    out: wp.array(dtype=Any),
):
    i = wp.tid()
    a = edges[i, 0]
    b = edges[i, 1]
    out[i] = _crossing(verts[a], verts[b], sdf[a], sdf[b])


@wp.kernel
def mt_interpolate_deformed(
    verts: wp.array(dtype=Any),
    deformation: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    edges: wp.array2d(dtype=wp.int32),
    # outputs
    out: wp.array(dtype=Any),
):
    i = wp.tid()
    a = edges[i, 0]
    b = edges[i, 1]
    out[i] = _crossing(verts[a] + deformation[a], verts[b] + deformation[b], sdf[a], sdf[b])


def _overloads():
    for scalar in (wp.float32, wp.float64):
        s1 = wp.array(dtype=scalar)
        for index in (wp.int32, wp.int64):
            t2 = wp.array2d(dtype=index)
            wp.overload(mt_classify, {"tets": t2, "sdf": s1})
            wp.overload(mt_emit, {"tets": t2, "sdf": s1})
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        s1, v1 = wp.array(dtype=scalar), wp.array(dtype=vec)
        wp.overload(mt_interpolate, {"verts": v1, "sdf": s1, "out": v1})
        wp.overload(mt_interpolate_deformed, {"verts": v1, "deformation": v1, "sdf": s1, "out": v1})


_overloads()

_TABLES: dict[str, tuple[wp.array, wp.array]] = {}


def _tables(device) -> tuple[wp.array, wp.array]:
    key = str(device)
    if key not in _TABLES:
        tri, edge = flat_tables()
        _TABLES[key] = (wp.array(tri, dtype=wp.int32, device=device), wp.array(edge, dtype=wp.int32, device=device))
    return _TABLES[key]


def launch_classify(tets: wp.array, sdf: wp.array, ntri: wp.array) -> None:
    """ntri[t] = number of triangles tet t emits (0, 1 or 2)."""
    wp.launch(mt_classify, dim=tets.shape[0], inputs=[tets, sdf], outputs=[ntri])


def launch_emit(
    tets: wp.array, sdf: wp.array, active: wp.array, first: wp.array, num_verts: int, keys: wp.array
) -> None:
    """Edge keys of every triangle corner of the ``active`` tets (their triangles start at ``first``)."""
    tri_table, edge_table = _tables(keys.device)
    wp.launch(
        mt_emit,
        dim=active.shape[0],
        inputs=[tets, sdf, active, first, tri_table, edge_table, wp.int64(num_verts)],
        outputs=[keys],
    )


def launch_interpolate(
    verts: wp.array, deformation: wp.array | None, sdf: wp.array, edges: wp.array, out: wp.array
) -> None:
    """out[i] = zero crossing on edge ``edges[i]`` of ``verts (+ deformation)``; launch it under a tape."""
    if deformation is None:
        wp.launch(mt_interpolate, dim=edges.shape[0], inputs=[verts, sdf, edges], outputs=[out])
    else:
        wp.launch(mt_interpolate_deformed, dim=edges.shape[0], inputs=[verts, deformation, sdf, edges], outputs=[out])
