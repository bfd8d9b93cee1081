"""Signed distance to a triangle mesh that need not be watertight (forward only, no adjoints).

Two passes:

1. ``sdf_query`` (float32, ``wp.Mesh`` BVH): the closest face of each point and the side it lies on, from
   ``wp.mesh_query_point_sign_winding_number``: the generalised winding number, evaluated with the fast
   (Barnes-Hut, dipole-approximated) solid-angle sum of Barill et al. 2018 at ``accuracy`` beta; a point is inside
   where the winding number is > ``threshold`` (Warp's rule). The mesh must be built with
   ``support_winding_number=True`` (:func:`build_mesh` does). Warp skips sliver faces in the closest-point search
   (``|n| / (|e0|^2 + |e1|^2 + |e2|^2) < 1e-6``, n the unnormalised face normal).
   Optionally (``sign="solid"``), ``sdf_fill_hidden`` then also calls inside every point from which (almost) no
   ray escapes: of ``SOLID_RAYS`` fixed directions (a Fibonacci sphere), fewer than ``SOLID_MIN_ESCAPES`` miss the
   mesh (``wp.mesh_query_ray``, either face side). That fills closed cavities, such as a car cabin behind its
   windows inside a body of two-sided thin panels, which the winding number rightly calls outside; two escapes
   rather than one keep a ray slipping through a crack between triangles from opening a cavity.
2. ``sdf_evaluate`` (generic over float32 / float64): the exact closest point on that face, recomputed in the input
   precision (Ericson's region test), the signed distance (positive inside), and the barycentric interpolation of
   per-vertex colours at the closest point.

``wp.Mesh`` holds float32 points only; float64 inputs therefore choose their closest face in float32 (ties within
float32 rounding may pick a neighbouring face at the same distance) and get distances, closest points and colours in
float64.
"""

from __future__ import annotations

from typing import Any

import warp as wp

SLIVER_RATIO = 1.0e-6  # Warp's sliver rule (native/mesh.h), mirrored by the torch reference
NO_FACE = -1
SOLID_RAYS = 64
SOLID_MIN_ESCAPES = 2
RAY_LENGTH = 1.0e6


@wp.kernel
def sdf_query(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3f),
    max_dist: float,
    accuracy: float,
    threshold: float,
    # outputs
    face: wp.array(dtype=wp.int32),
    inside: wp.array(dtype=wp.float32),
):
    """Closest face (or ``NO_FACE``) and +1 inside / -1 outside per point."""
    i = wp.tid()
    q = wp.mesh_query_point_sign_winding_number(mesh, points[i], max_dist, accuracy, threshold)
    if q.result:
        face[i] = q.face
        # Warp's sign is < 0 inside; ours is positive inside
        if q.sign < 0.0:
            inside[i] = 1.0
        else:
            inside[i] = -1.0
    else:
        face[i] = NO_FACE
        inside[i] = 0.0


@wp.kernel
def sdf_fill_hidden(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3f),
    dirs: wp.array(dtype=wp.vec3f),
    min_escapes: int,
    max_t: float,
    # in/out
    inside: wp.array(dtype=wp.float32),
):
    """Mark outside points from which fewer than ``min_escapes`` of the rays along ``dirs`` escape as inside."""
    i = wp.tid()
    if inside[i] >= 0.0:  # inside already, or no face found
        return
    p = points[i]
    escapes = int(0)
    for k in range(dirs.shape[0]):
        q = wp.mesh_query_ray(mesh, p, dirs[k], max_t)
        if not q.result:
            escapes += 1
            if escapes >= min_escapes:
                return
    inside[i] = 1.0


def fibonacci_directions(n: int) -> list[tuple[float, float, float]]:
    """``n`` nearly uniform unit vectors (golden-angle spiral; none axis-aligned)."""
    import math

    golden = math.pi * (3.0 - math.sqrt(5.0))
    out = []
    for k in range(n):
        z = 1.0 - (2.0 * k + 1.0) / n
        r = math.sqrt(max(0.0, 1.0 - z * z))
        out.append((r * math.cos(golden * k), z, r * math.sin(golden * k)))
    return out


@wp.func
def closest_on_triangle(a: Any, b: Any, c: Any, p: Any):
    """Barycentric weights (wa, wb, wc) of the point of triangle abc closest to p (Ericson, Real-Time Collision
    Detection, 5.1.5). Faces reaching here are not slivers (pass 1 skips those), so no denominator is zero."""
    zero = type(p[0])(0.0)
    one = type(p[0])(1.0)
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    w = wp.vector(one, zero, zero)
    if d1 <= zero and d2 <= zero:
        w = wp.vector(one, zero, zero)
    elif d3 >= zero and d4 <= d3:
        w = wp.vector(zero, one, zero)
    elif vc <= zero and d1 >= zero and d3 <= zero:
        t = d1 / (d1 - d3)
        w = wp.vector(one - t, t, zero)
    elif d6 >= zero and d5 <= d6:
        w = wp.vector(zero, zero, one)
    elif vb <= zero and d2 >= zero and d6 <= zero:
        t = d2 / (d2 - d6)
        w = wp.vector(one - t, zero, t)
    elif va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        w = wp.vector(zero, one - t, t)
    else:
        s = one / (va + vb + vc)
        v = vb * s
        u = vc * s
        w = wp.vector(one - v - u, v, u)
    return w


@wp.kernel
def sdf_evaluate(
    verts: wp.array(dtype=Any),
    faces: wp.array(dtype=wp.vec3i),
    points: wp.array(dtype=Any),
    face: wp.array(dtype=wp.int32),
    inside: wp.array(dtype=wp.float32),
    colors: wp.array(dtype=Any),
    has_colors: int,
    # outputs
    sdf: wp.array(dtype=Any),
    closest: wp.array(dtype=Any),
    rgb: wp.array(dtype=Any),
):
    """Signed distance (positive inside), closest point and interpolated colour on the face found by ``sdf_query``.
    Points without a face (a mesh of slivers only) get NaN; the op reports them."""
    i = wp.tid()
    f = face[i]
    p = points[i]
    if f == NO_FACE:
        nan = type(p[0])(wp.nan)
        sdf[i] = nan
        closest[i] = p * nan
        if has_colors != 0:
            rgb[i] = p * nan
        return
    tri = faces[f]
    a = verts[tri[0]]
    b = verts[tri[1]]
    c = verts[tri[2]]
    w = closest_on_triangle(a, b, c, p)
    q = w[0] * a + w[1] * b + w[2] * c
    closest[i] = q
    sdf[i] = type(p[0])(inside[i]) * wp.length(p - q)
    if has_colors != 0:
        rgb[i] = w[0] * colors[tri[0]] + w[1] * colors[tri[1]] + w[2] * colors[tri[2]]


def _overloads():
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        v = wp.array(dtype=vec)
        wp.overload(sdf_evaluate, {"verts": v, "points": v, "colors": v, "sdf": wp.array(dtype=scalar),
                                   "closest": v, "rgb": v})


_overloads()


def build_mesh(points: wp.array, indices: wp.array) -> wp.Mesh:
    """A BVH with the solid-angle data the winding-number sign needs; ``points`` vec3f (V,), ``indices`` int32 (3F,).
    The mesh refers to both arrays (zero copy): keep them alive while it is used."""
    return wp.Mesh(points=points, indices=indices, support_winding_number=True)


def launch_query(mesh: wp.Mesh, points: wp.array, max_dist: float, accuracy: float, threshold: float,
                 face: wp.array, inside: wp.array) -> None:
    """Fill ``face`` (int32) and ``inside`` (float32, +1 inside / -1 outside) for vec3f ``points``."""
    wp.launch(sdf_query, dim=points.shape[0], inputs=[mesh.id, points, float(max_dist), float(accuracy),
                                                      float(threshold)], outputs=[face, inside])


def launch_fill_hidden(mesh: wp.Mesh, points: wp.array, dirs: wp.array, inside: wp.array,
                       min_escapes: int = SOLID_MIN_ESCAPES) -> None:
    """``sign="solid"``: turn hidden outside points of ``inside`` (from :func:`launch_query`) to inside."""
    wp.launch(sdf_fill_hidden, dim=points.shape[0], inputs=[mesh.id, points, dirs, int(min_escapes), RAY_LENGTH],
              outputs=[inside])


def launch_evaluate(verts: wp.array, faces: wp.array, points: wp.array, face: wp.array, inside: wp.array,
                    colors: wp.array | None, sdf: wp.array, closest: wp.array, rgb: wp.array | None) -> None:
    """Signed distances, closest points and (when ``colors`` is given) colours, in the dtype of ``verts``."""
    has = colors is not None
    if not has:  # typed empty stand-ins keep one overload per dtype
        colors = wp.empty(0, dtype=verts.dtype, device=verts.device)
        rgb = wp.empty(0, dtype=verts.dtype, device=verts.device)
    wp.launch(sdf_evaluate, dim=points.shape[0], inputs=[verts, faces, points, face, inside, colors, int(has)],
              outputs=[sdf, closest, rgb])
