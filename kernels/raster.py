"""Differentiable rasterization kernels (nvdiffrast-style): z-buffer visibility, barycentrics, interpolation,
analytic edge antialiasing. Generic over float32 / float64 for the differentiable kernels.

Conventions (OpenGL clip space, as nvdiffrast): a world vertex v maps to clip = mvp @ (v, 1); NDC = clip.xyz / w;
pixel (x, y) has its centre at NDC ((x + 0.5) / W * 2 - 1, (y + 0.5) / H * 2 - 1), so image row 0 is the BOTTOM
of the view (y_ndc = -1). Both triangle orientations are drawn (no back-face culling). A triangle with any vertex
behind the near plane (z < -w or w <= 0) is dropped whole (no near-plane clipping).

Visibility packs quantised NDC depth and the face index into one int64 key and takes an ``atomic_min`` per pixel
(one thread per (view, triangle)), so ties resolve to the lowest face index: one pass, deterministic.
"""

from __future__ import annotations

from typing import Any

import warp as wp

EMPTY_KEY = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))
DEPTH_LEVELS = wp.constant(wp.float64(1073741824.0))  # 2^30 depth levels over NDC z in [-1, 1]


@wp.kernel
def project(
    verts: wp.array(dtype=Any),
    mvp: wp.array(dtype=Any),
    width: int,
    height: int,
    # outputs
    screen: wp.array2d(dtype=Any),
):
    """screen[b, v] = (pixel x, pixel y, NDC z, clip w) of vertex v in view b."""
    b, i = wp.tid()
    m = mvp[b]
    v = verts[i]
    one = type(v[0])(1.0)
    half = type(v[0])(0.5)
    cx = m[0, 0] * v[0] + m[0, 1] * v[1] + m[0, 2] * v[2] + m[0, 3]
    cy = m[1, 0] * v[0] + m[1, 1] * v[1] + m[1, 2] * v[2] + m[1, 3]
    cz = m[2, 0] * v[0] + m[2, 1] * v[1] + m[2, 2] * v[2] + m[2, 3]
    cw = m[3, 0] * v[0] + m[3, 1] * v[1] + m[3, 2] * v[2] + m[3, 3]
    px = (cx / cw + one) * half * type(v[0])(width) - half
    py = (cy / cw + one) * half * type(v[0])(height) - half
    screen[b, i] = type(screen[0, 0])(px, py, cz / cw, cw)


@wp.func
def _edge(ax: Any, ay: Any, bx: Any, by: Any, cx: Any, cy: Any):
    """Twice the signed area of (a, b, c)."""
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


@wp.func
def _area(s0: Any, s1: Any, s2: Any):
    return _edge(s0[0], s0[1], s1[0], s1[1], s2[0], s2[1])


@wp.kernel
def zbuffer(
    screen: wp.array2d(dtype=Any),
    faces: wp.array2d(dtype=wp.int32),
    # outputs
    keys: wp.array3d(dtype=wp.int64),
):
    """One thread per (view, triangle): atomic_min of (quantised depth, face index) over the covered pixels."""
    b, f = wp.tid()
    height = keys.shape[1]
    width = keys.shape[2]
    s0 = screen[b, faces[f, 0]]
    s1 = screen[b, faces[f, 1]]
    s2 = screen[b, faces[f, 2]]
    zero = type(s0[0])(0.0)
    one = type(s0[0])(1.0)
    if s0[3] <= zero or s1[3] <= zero or s2[3] <= zero or s0[2] < -one or s1[2] < -one or s2[2] < -one:
        return
    area = _area(s0, s1, s2)
    if area == zero:
        return
    xmin = wp.max(int(wp.ceil(wp.min(wp.min(s0[0], s1[0]), s2[0]))), 0)
    xmax = wp.min(int(wp.floor(wp.max(wp.max(s0[0], s1[0]), s2[0]))), width - 1)
    ymin = wp.max(int(wp.ceil(wp.min(wp.min(s0[1], s1[1]), s2[1]))), 0)
    ymax = wp.min(int(wp.floor(wp.max(wp.max(s0[1], s1[1]), s2[1]))), height - 1)
    inv = one / area
    for y in range(ymin, ymax + 1):
        py = type(s0[0])(y)
        for x in range(xmin, xmax + 1):
            px = type(s0[0])(x)
            l0 = _edge(s1[0], s1[1], s2[0], s2[1], px, py) * inv
            l1 = _edge(s2[0], s2[1], s0[0], s0[1], px, py) * inv
            l2 = _edge(s0[0], s0[1], s1[0], s1[1], px, py) * inv
            if l0 >= zero and l1 >= zero and l2 >= zero:
                z = l0 * s0[2] + l1 * s1[2] + l2 * s2[2]
                if z >= -one and z <= one:
                    q = wp.int64(wp.float64((z + one) * type(z)(0.5)) * wp.float64(DEPTH_LEVELS))
                    wp.atomic_min(keys, b, y, x, q * wp.int64(4294967296) + wp.int64(f))


@wp.kernel
def resolve_face_id(
    keys: wp.array3d(dtype=wp.int64),
    # outputs
    face_id: wp.array3d(dtype=wp.int32),
):
    b, y, x = wp.tid()
    k = keys[b, y, x]
    if k == EMPTY_KEY:
        face_id[b, y, x] = -1
    else:
        face_id[b, y, x] = int(k % wp.int64(4294967296))


@wp.kernel
def barycentrics(
    screen: wp.array2d(dtype=Any),
    faces: wp.array2d(dtype=wp.int32),
    face_id: wp.array3d(dtype=wp.int32),
    # outputs
    bary: wp.array3d(dtype=Any),
    depth: wp.array3d(dtype=Any),
):
    """Perspective-correct barycentrics and NDC depth at pixel centres, from the projected vertices (recorded on
    the tape, so they are differentiable w.r.t. the vertex positions and mvp)."""
    b, y, x = wp.tid()
    f = face_id[b, y, x]
    zero = type(depth[0, 0, 0])(0.0)
    if f < 0:
        bary[b, y, x] = type(bary[0, 0, 0])(zero, zero, zero)
        depth[b, y, x] = zero
        return
    s0 = screen[b, faces[f, 0]]
    s1 = screen[b, faces[f, 1]]
    s2 = screen[b, faces[f, 2]]
    px = type(zero)(x)
    py = type(zero)(y)
    inv = type(zero)(1.0) / _area(s0, s1, s2)
    l0 = _edge(s1[0], s1[1], s2[0], s2[1], px, py) * inv
    l1 = _edge(s2[0], s2[1], s0[0], s0[1], px, py) * inv
    l2 = _edge(s0[0], s0[1], s1[0], s1[1], px, py) * inv
    q0 = l0 / s0[3]
    q1 = l1 / s1[3]
    q2 = l2 / s2[3]
    r = q0 + q1 + q2
    bary[b, y, x] = type(bary[0, 0, 0])(q0 / r, q1 / r, q2 / r)
    depth[b, y, x] = l0 * s0[2] + l1 * s1[2] + l2 * s2[2]


@wp.kernel
def interpolate(
    attr: wp.array3d(dtype=Any),
    faces: wp.array2d(dtype=wp.int32),
    face_id: wp.array3d(dtype=wp.int32),
    bary: wp.array3d(dtype=Any),
    # outputs
    out: wp.array4d(dtype=Any),
):
    """out[b, y, x, :] = sum_i bary_i * attr[b or 0, faces[f, i], :]; zero on background."""
    b, y, x = wp.tid()
    f = face_id[b, y, x]
    if f < 0:
        for c in range(attr.shape[2]):
            out[b, y, x, c] = type(attr[0, 0, 0])(0.0)
        return
    ab = b
    if attr.shape[0] == 1:
        ab = 0
    w = bary[b, y, x]
    i0 = faces[f, 0]
    i1 = faces[f, 1]
    i2 = faces[f, 2]
    for c in range(attr.shape[2]):
        out[b, y, x, c] = w[0] * attr[ab, i0, c] + w[1] * attr[ab, i1, c] + w[2] * attr[ab, i2, c]


@wp.func
def _crossing(a: Any, c: Any, sgn: Any, ix: Any, iy: Any, ox: Any, oy: Any):
    """Where the segment from the inside point i to the outside point o leaves the half-plane of edge (a, c):
    t in [0, 1] along the segment, or 2 when it does not leave through this edge."""
    e_in = sgn * _edge(a[0], a[1], c[0], c[1], ix, iy)
    e_out = sgn * _edge(a[0], a[1], c[0], c[1], ox, oy)
    t = type(ix)(2.0)
    if e_in >= type(ix)(0.0) and e_out < type(ix)(0.0):
        t = e_in / (e_in - e_out)
    return t


@wp.func
def _pair_pixels(face_id: wp.array3d(dtype=wp.int32), depth: Any, b: int, y: int, x: int, d: int):
    """The pair (pixel, its right (d=0) or upper (d=1) neighbour), ordered (front face's pixel, other pixel).
    Returns front face, inside y, x, outside y, x; front face -1 when the pair needs no antialiasing."""
    ya = y
    xa = x
    yb = y + d
    xb = x + 1 - d
    fa = face_id[b, ya, xa]
    fb = face_id[b, yb, xb]
    if fa == fb:
        return -1, ya, xa, yb, xb
    # the front surface owns the silhouette edge; the background is infinitely far
    if fa >= 0 and (fb < 0 or depth[b, ya, xa] <= depth[b, yb, xb]):
        return fa, ya, xa, yb, xb
    return fb, yb, xb, ya, xa


@wp.func
def _silhouette_crossing(
    screen: Any,
    faces: wp.array2d(dtype=wp.int32),
    adjacency: wp.array2d(dtype=wp.int32),
    face_id: wp.array3d(dtype=wp.int32),
    depth: Any,
    b: int,
    y: int,
    x: int,
    d: int,
):
    """3 f + k for the silhouette edge k of the front face f crossed between pixel (y, x) and its right (d = 0) or
    upper (d = 1) neighbour, or -1."""
    f, iy, ix, oy, ox = _pair_pixels(face_id, depth, b, y, x, d)
    if f < 0:
        return -1
    s0 = screen[b, faces[f, 0]]
    s1 = screen[b, faces[f, 1]]
    s2 = screen[b, faces[f, 2]]
    sgn = wp.sign(_area(s0, s1, s2))
    pix = type(s0[0])(ix)
    piy = type(s0[0])(iy)
    pox = type(s0[0])(ox)
    poy = type(s0[0])(oy)
    # edge k joins vertices k and k + 1 (mod 3); take the first one the segment crosses
    t = _crossing(s0, s1, sgn, pix, piy, pox, poy)
    k = 0
    t1 = _crossing(s1, s2, sgn, pix, piy, pox, poy)
    if t1 < t:
        t = t1
        k = 1
    t2 = _crossing(s2, s0, sgn, pix, piy, pox, poy)
    if t2 < t:
        t = t2
        k = 2
    if t > type(t)(1.0):
        return -1
    g = adjacency[f, k]
    if g >= 0:
        # only silhouette edges (boundary, or between a front- and a back-facing triangle) are discontinuities
        if wp.sign(_area(screen[b, faces[g, 0]], screen[b, faces[g, 1]], screen[b, faces[g, 2]])) == sgn:
            return -1
    return 3 * f + k


@wp.kernel
def antialias_edges(
    screen: wp.array2d(dtype=Any),
    faces: wp.array2d(dtype=wp.int32),
    adjacency: wp.array2d(dtype=wp.int32),
    face_id: wp.array3d(dtype=wp.int32),
    depth: wp.array3d(dtype=Any),
    # outputs
    edge: wp.array4d(dtype=wp.int32),
):
    """Per pixel: the silhouette edges crossed towards the right and the upper neighbour (-1 for none). Not
    differentiated: it only selects the work for :func:`antialias_blend`."""
    b, y, x = wp.tid()
    e0 = -1
    e1 = -1
    if x + 1 < face_id.shape[2]:
        e0 = _silhouette_crossing(screen, faces, adjacency, face_id, depth, b, y, x, 0)
    if y + 1 < face_id.shape[1]:
        e1 = _silhouette_crossing(screen, faces, adjacency, face_id, depth, b, y, x, 1)
    edge[b, y, x, 0] = e0
    edge[b, y, x, 1] = e1


@wp.kernel
def antialias_blend(
    screen: wp.array2d(dtype=Any),
    faces: wp.array2d(dtype=wp.int32),
    face_id: wp.array3d(dtype=wp.int32),
    depth: wp.array3d(dtype=Any),
    edge: wp.array4d(dtype=wp.int32),
    active: wp.array(dtype=wp.int64),
    image: wp.array4d(dtype=Any),
    # outputs: the correction to add to image (zero-initialised)
    delta: wp.array4d(dtype=Any),
):
    """Blend across each selected silhouette crossing (``active`` holds flat indices into ``edge``);
    differentiable w.r.t. image and the projected vertices."""
    i = wp.tid()
    flat = active[i]
    h = wp.int64(face_id.shape[1])
    w = wp.int64(face_id.shape[2])
    d = int(flat % wp.int64(2))
    x = int((flat / wp.int64(2)) % w)
    y = int((flat / (wp.int64(2) * w)) % h)
    b = int(flat / (wp.int64(2) * w * h))
    e = edge[b, y, x, d]
    f = e / 3
    k = e - 3 * f
    ff, iy, ix, oy, ox = _pair_pixels(face_id, depth, b, y, x, d)
    sa = screen[b, faces[f, k]]
    sc = screen[b, faces[f, (k + 1) % 3]]
    sgn = wp.sign(_area(screen[b, faces[f, 0]], screen[b, faces[f, 1]], screen[b, faces[f, 2]]))
    t = _crossing(sa, sc, sgn, type(sa[0])(ix), type(sa[0])(iy), type(sa[0])(ox), type(sa[0])(oy))
    half = type(t)(0.5)
    if t > half:
        # the front face covers part of the outside pixel
        for c in range(image.shape[3]):
            wp.atomic_add(delta, b, oy, ox, c, (t - half) * (image[b, iy, ix, c] - image[b, oy, ox, c]))
    else:
        # the outside surface covers part of the inside pixel
        for c in range(image.shape[3]):
            wp.atomic_add(delta, b, iy, ix, c, (half - t) * (image[b, oy, ox, c] - image[b, iy, ix, c]))


@wp.kernel
def raycast_face_id(
    mesh: wp.uint64,
    inv_mvp: wp.array(dtype=wp.mat44f),
    # outputs
    face_id: wp.array3d(dtype=wp.int32),
):
    """Visibility by ray casting (cross-check of the z-buffer): the ray through each pixel centre, from the near
    to the far plane, against a ``wp.Mesh`` BVH."""
    b, y, x = wp.tid()
    height = face_id.shape[1]
    width = face_id.shape[2]
    nx = (float(x) + 0.5) / float(width) * 2.0 - 1.0
    ny = (float(y) + 0.5) / float(height) * 2.0 - 1.0
    m = inv_mvp[b]
    a = m * wp.vec4f(nx, ny, -1.0, 1.0)
    c = m * wp.vec4f(nx, ny, 1.0, 1.0)
    origin = wp.vec3f(a[0] / a[3], a[1] / a[3], a[2] / a[3])
    end = wp.vec3f(c[0] / c[3], c[1] / c[3], c[2] / c[3])
    d = end - origin
    length = wp.length(d)
    q = wp.mesh_query_ray(mesh, origin, d / length, length)
    if q.result:
        face_id[b, y, x] = q.face
    else:
        face_id[b, y, x] = -1


def launch_raycast(points: wp.array, indices: wp.array, inv_mvp: wp.array, face_id: wp.array) -> None:
    """Fill ``face_id`` by ray casting; ``points`` vec3f (V,), ``indices`` int32 (3 F,)."""
    mesh = wp.Mesh(points=points, indices=indices)
    wp.launch(raycast_face_id, dim=face_id.shape, inputs=[mesh.id, inv_mvp], outputs=[face_id])


def _overloads():
    for s, v3, v4, m44 in ((wp.float32, wp.vec3f, wp.vec4f, wp.mat44f), (wp.float64, wp.vec3d, wp.vec4d, wp.mat44d)):
        scr = wp.array2d(dtype=v4)
        wp.overload(project, {"verts": wp.array(dtype=v3), "mvp": wp.array(dtype=m44), "screen": scr})
        wp.overload(zbuffer, {"screen": scr})
        wp.overload(barycentrics, {"screen": scr, "bary": wp.array3d(dtype=v3), "depth": wp.array3d(dtype=s)})
        wp.overload(interpolate, {"attr": wp.array3d(dtype=s), "bary": wp.array3d(dtype=v3),
                                  "out": wp.array4d(dtype=s)})
        wp.overload(antialias_edges, {"screen": scr, "depth": wp.array3d(dtype=s)})
        wp.overload(antialias_blend, {"screen": scr, "depth": wp.array3d(dtype=s), "image": wp.array4d(dtype=s),
                                      "delta": wp.array4d(dtype=s)})


_overloads()


def launch_project(verts: wp.array, mvp: wp.array, height: int, width: int, screen: wp.array) -> None:
    """screen (B, V) vec4: pixel x, pixel y, NDC z, clip w of every vertex in every view."""
    wp.launch(project, dim=screen.shape, inputs=[verts, mvp, width, height], outputs=[screen])


def launch_visibility(screen: wp.array, faces: wp.array, keys: wp.array, face_id: wp.array) -> None:
    """Fill ``face_id`` (B, H, W) with the nearest face per pixel (-1 for background). ``keys`` is scratch."""
    keys.fill_(EMPTY_KEY)
    if faces.shape[0]:
        wp.launch(zbuffer, dim=(screen.shape[0], faces.shape[0]), inputs=[screen, faces], outputs=[keys])
    wp.launch(resolve_face_id, dim=keys.shape, inputs=[keys], outputs=[face_id])


def launch_barycentrics(screen, faces, face_id, bary, depth) -> None:
    wp.launch(barycentrics, dim=face_id.shape, inputs=[screen, faces, face_id], outputs=[bary, depth])


def launch_interpolate(attr, faces, face_id, bary, out) -> None:
    wp.launch(interpolate, dim=face_id.shape, inputs=[attr, faces, face_id, bary], outputs=[out])


def launch_antialias_edges(screen, faces, adjacency, face_id, depth, edge) -> None:
    """edge (B, H, W, 2) int32: the silhouette edge crossed towards the right / upper neighbour, or -1."""
    wp.launch(antialias_edges, dim=face_id.shape, inputs=[screen, faces, adjacency, face_id, depth], outputs=[edge])


def launch_antialias_blend(screen, faces, face_id, depth, edge, active, image, delta) -> None:
    """Accumulate the antialiasing correction into ``delta`` (zero-initialised) at the ``active`` flat indices of
    ``edge``; the result is image + delta."""
    if active.shape[0]:
        wp.launch(antialias_blend, dim=active.shape[0], inputs=[screen, faces, face_id, depth, edge, active, image],
                  outputs=[delta])
