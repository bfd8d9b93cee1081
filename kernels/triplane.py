"""Bilinear tri-plane sampling with zero padding (GET3D convention), forward and hand-written adjoints.

Planes are channel-last ``(3, R, R, C)`` and passed flattened (one contiguous 1-D array): plane 0 is sampled at
(x, y), plane 1 at (y, z), plane 2 at (x, z); the first coordinate of each pair indexes width (the last spatial
axis), the second height. The three samples are summed. Kernels are generic over float32 / float64.

Each point's 12 bilinear weights and texel offsets are computed once (taps outside a plane get weight 0 and a
valid offset, so zero padding costs no branch in the channel loop). Thread mappings: ``*_point`` kernels run one
thread per point and loop over channels, 16 or 4 float32 channels per load where C allows (measured 2.5-4x faster
than one channel per load on the single-threaded CPU backend); ``*_pc`` kernels run one thread per (point, channel),
so neighbouring threads touch neighbouring channels (coalesced on CUDA).
"""

from __future__ import annotations

from typing import Any

import warp as wp


@wp.func
def _pixel(u: Any, size: int, align: int):
    """Continuous pixel coordinate of a normalised coordinate in [-1, 1] and d(pixel)/du."""
    one = type(u)(1.0)
    half = type(u)(0.5)
    s = type(u)(size)
    if align != 0:
        return (u + one) * half * (s - one), half * (s - one)
    return ((u + one) * s - one) * half, half * s


@wp.func
def _corners(u: Any, v: Any, size: int, nch: int, base: int, align: int):
    """Bilinear weights (w00, w01, w10, w11), flat offsets of the four texels around (u, v) in the plane starting at
    ``base``, and the fractional parts and pixel-coordinate derivatives (for the point gradient)."""
    fx, dx = _pixel(u, size, align)
    fy, dy = _pixel(v, size, align)
    x0f = wp.floor(fx)
    y0f = wp.floor(fy)
    x0 = int(x0f)
    y0 = int(y0f)
    one = type(u)(1.0)
    zero = type(u)(0.0)
    wx1 = fx - x0f
    wy1 = fy - y0f
    wx0 = one - wx1
    wy0 = one - wy1
    w00 = wy0 * wx0
    w01 = wy0 * wx1
    w10 = wy1 * wx0
    w11 = wy1 * wx1
    x1 = x0 + 1
    y1 = y0 + 1
    vx0 = x0 >= 0 and x0 < size
    vx1 = x1 >= 0 and x1 < size
    vy0 = y0 >= 0 and y0 < size
    vy1 = y1 >= 0 and y1 < size
    o = wp.vec4i(base, base, base, base)
    if vy0 and vx0:
        o[0] = base + (y0 * size + x0) * nch
    else:
        w00 = zero
    if vy0 and vx1:
        o[1] = base + (y0 * size + x1) * nch
    else:
        w01 = zero
    if vy1 and vx0:
        o[2] = base + (y1 * size + x0) * nch
    else:
        w10 = zero
    if vy1 and vx1:
        o[3] = base + (y1 * size + x1) * nch
    else:
        w11 = zero
    return wp.vector(w00, w01, w10, w11), o, wx1, wy1, dx, dy


@wp.func
def _three_planes(p: Any, size: int, nv: int, align: int):
    """Weights and offsets of the four taps in each plane: (x, y), (y, z), (x, z)."""
    plane = size * size * nv
    w0, o0, fx0, fy0, dx0, dy0 = _corners(p[0], p[1], size, nv, 0, align)
    w1, o1, fx1, fy1, dx1, dy1 = _corners(p[1], p[2], size, nv, plane, align)
    w2, o2, fx2, fy2, dx2, dy2 = _corners(p[0], p[2], size, nv, 2 * plane, align)
    return w0, o0, w1, o1, w2, o2


@wp.func
def _bilerp(flat: wp.array(dtype=Any), w: Any, o: wp.vec4i, c: int):
    return w[0] * flat[o[0] + c] + w[1] * flat[o[1] + c] + w[2] * flat[o[2] + c] + w[3] * flat[o[3] + c]


@wp.kernel
def triplane_forward_point(
    flat: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    size: int,
    nv: int,
    align: int,
    # outputs
    out: wp.array2d(dtype=Any),
):
    """One thread per point. ``flat`` elements are scalars or vectors of L channels (``nv`` = C / L per texel):
    the vector form lets the CPU backend move L channels per load."""
    i = wp.tid()
    p = points[i]
    w0, o0, w1, o1, w2, o2 = _three_planes(p, size, nv, align)
    for c in range(nv):
        out[i, c] = _bilerp(flat, w0, o0, c) + _bilerp(flat, w1, o1, c) + _bilerp(flat, w2, o2, c)


@wp.kernel
def triplane_forward_pc(
    flat: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    size: int,
    nch: int,
    align: int,
    # outputs
    out: wp.array2d(dtype=Any),
):
    i, c = wp.tid()
    p = points[i]
    w0, o0, w1, o1, w2, o2 = _three_planes(p, size, nch, align)
    out[i, c] = _bilerp(flat, w0, o0, c) + _bilerp(flat, w1, o1, c) + _bilerp(flat, w2, o2, c)


@wp.func
def _scatter(adj: wp.array(dtype=Any), w: Any, o: wp.vec4i, c: int, g: Any):
    zero = type(w[0])(0.0)
    if w[0] != zero:
        wp.atomic_add(adj, o[0] + c, w[0] * g)
    if w[1] != zero:
        wp.atomic_add(adj, o[1] + c, w[1] * g)
    if w[2] != zero:
        wp.atomic_add(adj, o[2] + c, w[2] * g)
    if w[3] != zero:
        wp.atomic_add(adj, o[3] + c, w[3] * g)


@wp.func
def _tap_value(flat: wp.array(dtype=Any), w: Any, o: wp.vec4i, k: int, c: int):
    """Texel value of corner k (zero outside the plane, where the weight was zeroed)."""
    if w[k] == type(w[k])(0.0):
        return w[k]
    return flat[o[k] + c]


@wp.func
def _point_grad(flat: wp.array(dtype=Any), w: Any, o: wp.vec4i, fx: Any, fy: Any, c: int, g: Any):
    """d(sample)/d(pixel x), d(sample)/d(pixel y) of one plane and channel, times the upstream gradient g."""
    one = type(g)(1.0)
    v00 = _tap_value(flat, w, o, 0, c)
    v01 = _tap_value(flat, w, o, 1, c)
    v10 = _tap_value(flat, w, o, 2, c)
    v11 = _tap_value(flat, w, o, 3, c)
    gx = g * ((one - fy) * (v01 - v00) + fy * (v11 - v10))
    gy = g * ((one - fx) * (v10 - v00) + fx * (v11 - v01))
    return gx, gy


@wp.kernel
def triplane_adjoint_planes_point(
    points: wp.array(dtype=Any),
    size: int,
    nv: int,
    align: int,
    adj_out: wp.array2d(dtype=Any),
    # outputs
    adj_flat: wp.array(dtype=Any),
):
    """One thread per point: scatter the upstream gradient into the plane gradient (scalar or vector elements)."""
    i = wp.tid()
    p = points[i]
    w0, o0, w1, o1, w2, o2 = _three_planes(p, size, nv, align)
    for c in range(nv):
        g = adj_out[i, c]
        _scatter(adj_flat, w0, o0, c, g)
        _scatter(adj_flat, w1, o1, c, g)
        _scatter(adj_flat, w2, o2, c, g)


@wp.kernel
def triplane_adjoint_points(
    flat: wp.array(dtype=Any),
    points: wp.array(dtype=Any),
    size: int,
    nch: int,
    align: int,
    adj_out: wp.array2d(dtype=Any),
    # outputs
    adj_points: wp.array(dtype=Any),
):
    """One thread per point: the point gradient, reduced over channels (scalar elements)."""
    i = wp.tid()
    p = points[i]
    plane = size * size * nch
    zero = type(p[0])(0.0)
    w0, o0, fx0, fy0, dx0, dy0 = _corners(p[0], p[1], size, nch, 0, align)
    w1, o1, fx1, fy1, dx1, dy1 = _corners(p[1], p[2], size, nch, plane, align)
    w2, o2, fx2, fy2, dx2, dy2 = _corners(p[0], p[2], size, nch, 2 * plane, align)
    # plane 0 is (x, y), plane 1 (y, z), plane 2 (x, z)
    gx = zero
    gy = zero
    gz = zero
    for c in range(nch):
        g = adj_out[i, c]
        a0, b0 = _point_grad(flat, w0, o0, fx0, fy0, c, g)
        a1, b1 = _point_grad(flat, w1, o1, fx1, fy1, c, g)
        a2, b2 = _point_grad(flat, w2, o2, fx2, fy2, c, g)
        gx += a0 * dx0 + a2 * dx2
        gy += b0 * dy0 + a1 * dx1
        gz += b1 * dy1 + b2 * dy2
    q = adj_points[i]
    q[0] = q[0] + gx
    q[1] = q[1] + gy
    q[2] = q[2] + gz
    adj_points[i] = q


@wp.kernel
def triplane_adjoint_planes_pc(
    points: wp.array(dtype=Any),
    size: int,
    nch: int,
    align: int,
    adj_out: wp.array2d(dtype=Any),
    # outputs
    adj_flat: wp.array(dtype=Any),
):
    """One thread per (point, channel): scatter into the plane gradient (coalesced atomics on CUDA)."""
    i, c = wp.tid()
    p = points[i]
    g = adj_out[i, c]
    w0, o0, w1, o1, w2, o2 = _three_planes(p, size, nch, align)
    _scatter(adj_flat, w0, o0, c, g)
    _scatter(adj_flat, w1, o1, c, g)
    _scatter(adj_flat, w2, o2, c, g)


VECTOR_WIDTHS = (16, 4)  # channel chunks the CPU kernels load at once (float32); other C fall back to scalars
PC_WIDTH = 4  # channels per thread in the per-(point, channel) CUDA kernels (float32)


def _overloads():
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        pts = wp.array(dtype=vec)
        wp.overload(triplane_forward_point, {"flat": a1, "points": pts, "out": a2})
        wp.overload(triplane_forward_pc, {"flat": a1, "points": pts, "out": a2})
        wp.overload(triplane_adjoint_planes_point, {"points": pts, "adj_out": a2, "adj_flat": a1})
        wp.overload(triplane_adjoint_points, {"flat": a1, "points": pts, "adj_out": a2, "adj_points": pts})
        wp.overload(triplane_adjoint_planes_pc, {"points": pts, "adj_out": a2, "adj_flat": a1})
    for width in VECTOR_WIDTHS:
        v = wp.types.vector(width, wp.float32)
        wp.overload(triplane_forward_point, {"flat": wp.array(dtype=v), "points": wp.array(dtype=wp.vec3f),
                                             "out": wp.array2d(dtype=v)})
        wp.overload(triplane_adjoint_planes_point, {"points": wp.array(dtype=wp.vec3f),
                                                    "adj_out": wp.array2d(dtype=v), "adj_flat": wp.array(dtype=v)})
    v4 = wp.vec4f
    wp.overload(triplane_forward_pc, {"flat": wp.array(dtype=v4), "points": wp.array(dtype=wp.vec3f),
                                      "out": wp.array2d(dtype=v4)})
    wp.overload(triplane_adjoint_planes_pc, {"points": wp.array(dtype=wp.vec3f), "adj_out": wp.array2d(dtype=v4),
                                             "adj_flat": wp.array(dtype=v4)})


_overloads()


def vector_width(nch: int, is_float32: bool) -> int:
    """Channels per element for the per-point CPU kernels: the widest of VECTOR_WIDTHS dividing C, else 1."""
    if is_float32:
        for width in VECTOR_WIDTHS:
            if nch % width == 0:
                return width
    return 1


def as_chunks(a: wp.array, width: int) -> wp.array:
    """View a contiguous float32 array with trailing dimension divisible by ``width`` as vectors of ``width``."""
    if width == 1:
        return a
    v = wp.types.vector(width, wp.float32)
    shape = a.shape[:-1] + (a.shape[-1] // width,) if a.ndim > 1 else (a.shape[0] // width,)
    return wp.array(ptr=a.ptr, dtype=v, shape=shape, device=a.device, copy=False)


def launch_forward(flat: wp.array, points: wp.array, size: int, align: bool, out: wp.array, per_channel: bool):
    """out[N, C] = sum of the three bilinear plane samples at each point; ``flat`` is the (3 R R C) planes."""
    n, c = out.shape
    if per_channel:
        # one thread per (point, chunk of 4 channels) when C allows: 16-byte loads, a quarter of the weight math
        width = PC_WIDTH if (flat.dtype == wp.float32 and c % PC_WIDTH == 0) else 1
        wp.launch(triplane_forward_pc, dim=(n, c // width), inputs=[as_chunks(flat, width), points, size, c // width,
                                                                    int(align)], outputs=[as_chunks(out, width)])
        return
    width = vector_width(c, flat.dtype == wp.float32)
    wp.launch(triplane_forward_point, dim=n, inputs=[as_chunks(flat, width), points, size, c // width, int(align)],
              outputs=[as_chunks(out, width)])


def launch_adjoint(
    flat: wp.array,
    points: wp.array,
    size: int,
    align: bool,
    adj_out: wp.array,
    adj_flat: wp.array | None,
    adj_points: wp.array | None,
    per_channel: bool,
) -> None:
    """Accumulate d(loss)/d(planes) into ``adj_flat`` and, if given, d(loss)/d(points) into ``adj_points``."""
    n, c = adj_out.shape
    if adj_flat is not None:
        if per_channel:
            # scalar atomics: vector atomics measured 2x slower on an H100 (docs/PERFORMANCE.md)
            wp.launch(triplane_adjoint_planes_pc, dim=(n, c), inputs=[points, size, c, int(align), adj_out],
                      outputs=[adj_flat])
        else:
            width = vector_width(c, flat.dtype == wp.float32)
            wp.launch(triplane_adjoint_planes_point, dim=n,
                      inputs=[points, size, c // width, int(align), as_chunks(adj_out, width)],
                      outputs=[as_chunks(adj_flat, width)])
    if adj_points is not None:
        wp.launch(triplane_adjoint_points, dim=n, inputs=[flat, points, size, c, int(align), adj_out],
                  outputs=[adj_points])
