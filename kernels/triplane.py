"""Bilinear tri-plane sampling with zero padding (GET3D convention), forward and hand-written adjoints.

Planes are channel-last ``(3, R, R, C)``: plane 0 is sampled at (x, y), plane 1 at (y, z), plane 2 at (x, z);
the first coordinate of each pair indexes width (the last spatial axis), the second height. The three samples
are summed. Kernels are generic over float32 / float64.

Thread mappings: ``*_point`` kernels run one thread per point and loop over channels (best on the
single-threaded CPU backend); ``*_pc`` kernels run one thread per (point, channel) so that neighbouring threads
touch neighbouring channels (coalesced on CUDA).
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
def _tap(planes: wp.array4d(dtype=Any), e: int, y: int, x: int, c: int, size: int):
    """planes[e, y, x, c] or zero outside the plane."""
    if x < 0 or x >= size or y < 0 or y >= size:
        return type(planes[0, 0, 0, 0])(0.0)
    return planes[e, y, x, c]


@wp.func
def _plane_uv(p: Any, e: int):
    """(width, height) coordinates and their axes for plane e."""
    if e == 0:
        return p[0], p[1], 0, 1
    if e == 1:
        return p[1], p[2], 1, 2
    return p[0], p[2], 0, 2


@wp.kernel
def triplane_forward_point(
    planes: wp.array4d(dtype=Any),
    points: wp.array(dtype=Any),
    align: int,
    # outputs
    out: wp.array2d(dtype=Any),
):
    i = wp.tid()
    size = planes.shape[1]
    nch = planes.shape[3]
    p = points[i]
    one = type(p[0])(1.0)
    for c in range(nch):
        out[i, c] = type(p[0])(0.0)
    for e in range(3):
        u, v, au, av = _plane_uv(p, e)
        fx, dx = _pixel(u, size, align)
        fy, dy = _pixel(v, size, align)
        x0f = wp.floor(fx)
        y0f = wp.floor(fy)
        x0 = int(x0f)
        y0 = int(y0f)
        wx1 = fx - x0f
        wy1 = fy - y0f
        wx0 = one - wx1
        wy0 = one - wy1
        for c in range(nch):
            val = (
                wy0 * (wx0 * _tap(planes, e, y0, x0, c, size) + wx1 * _tap(planes, e, y0, x0 + 1, c, size))
                + wy1 * (wx0 * _tap(planes, e, y0 + 1, x0, c, size) + wx1 * _tap(planes, e, y0 + 1, x0 + 1, c, size))
            )
            out[i, c] = out[i, c] + val


@wp.kernel
def triplane_forward_pc(
    planes: wp.array4d(dtype=Any),
    points: wp.array(dtype=Any),
    align: int,
    # outputs
    out: wp.array2d(dtype=Any),
):
    i, c = wp.tid()
    size = planes.shape[1]
    p = points[i]
    one = type(p[0])(1.0)
    acc = type(p[0])(0.0)
    for e in range(3):
        u, v, au, av = _plane_uv(p, e)
        fx, dx = _pixel(u, size, align)
        fy, dy = _pixel(v, size, align)
        x0f = wp.floor(fx)
        y0f = wp.floor(fy)
        x0 = int(x0f)
        y0 = int(y0f)
        wx1 = fx - x0f
        wy1 = fy - y0f
        wx0 = one - wx1
        wy0 = one - wy1
        acc += wy0 * (wx0 * _tap(planes, e, y0, x0, c, size) + wx1 * _tap(planes, e, y0, x0 + 1, c, size))
        acc += wy1 * (wx0 * _tap(planes, e, y0 + 1, x0, c, size) + wx1 * _tap(planes, e, y0 + 1, x0 + 1, c, size))
    out[i, c] = acc


@wp.func
def _scatter(adj_planes: wp.array4d(dtype=Any), e: int, y: int, x: int, c: int, size: int, g: Any):
    if x >= 0 and x < size and y >= 0 and y < size:
        wp.atomic_add(adj_planes, e, y, x, c, g)


@wp.kernel
def triplane_adjoint_point(
    planes: wp.array4d(dtype=Any),
    points: wp.array(dtype=Any),
    align: int,
    adj_out: wp.array2d(dtype=Any),
    want_planes: int,
    want_points: int,
    # outputs
    adj_planes: wp.array4d(dtype=Any),
    adj_points: wp.array(dtype=Any),
):
    """One thread per point: scatter into the plane gradient, and reduce the point gradient over channels."""
    i = wp.tid()
    size = planes.shape[1]
    nch = planes.shape[3]
    p = points[i]
    zero = type(p[0])(0.0)
    one = type(p[0])(1.0)
    gp = p * zero
    for e in range(3):
        u, v, au, av = _plane_uv(p, e)
        fx, dx = _pixel(u, size, align)
        fy, dy = _pixel(v, size, align)
        x0f = wp.floor(fx)
        y0f = wp.floor(fy)
        x0 = int(x0f)
        y0 = int(y0f)
        wx1 = fx - x0f
        wy1 = fy - y0f
        wx0 = one - wx1
        wy0 = one - wy1
        gx = zero
        gy = zero
        for c in range(nch):
            g = adj_out[i, c]
            if want_planes != 0:
                _scatter(adj_planes, e, y0, x0, c, size, g * wy0 * wx0)
                _scatter(adj_planes, e, y0, x0 + 1, c, size, g * wy0 * wx1)
                _scatter(adj_planes, e, y0 + 1, x0, c, size, g * wy1 * wx0)
                _scatter(adj_planes, e, y0 + 1, x0 + 1, c, size, g * wy1 * wx1)
            if want_points != 0:
                v00 = _tap(planes, e, y0, x0, c, size)
                v01 = _tap(planes, e, y0, x0 + 1, c, size)
                v10 = _tap(planes, e, y0 + 1, x0, c, size)
                v11 = _tap(planes, e, y0 + 1, x0 + 1, c, size)
                gx += g * (wy0 * (v01 - v00) + wy1 * (v11 - v10))
                gy += g * (wx0 * (v10 - v00) + wx1 * (v11 - v01))
        if want_points != 0:
            gp[au] = gp[au] + gx * dx
            gp[av] = gp[av] + gy * dy
    if want_points != 0:
        adj_points[i] = adj_points[i] + gp


@wp.kernel
def triplane_adjoint_planes_pc(
    points: wp.array(dtype=Any),
    align: int,
    adj_out: wp.array2d(dtype=Any),
    # outputs
    adj_planes: wp.array4d(dtype=Any),
):
    """One thread per (point, channel): scatter into the plane gradient (coalesced atomics on CUDA)."""
    i, c = wp.tid()
    size = adj_planes.shape[1]
    p = points[i]
    one = type(p[0])(1.0)
    g = adj_out[i, c]
    for e in range(3):
        u, v, au, av = _plane_uv(p, e)
        fx, dx = _pixel(u, size, align)
        fy, dy = _pixel(v, size, align)
        x0f = wp.floor(fx)
        y0f = wp.floor(fy)
        x0 = int(x0f)
        y0 = int(y0f)
        wx1 = fx - x0f
        wy1 = fy - y0f
        wx0 = one - wx1
        wy0 = one - wy1
        _scatter(adj_planes, e, y0, x0, c, size, g * wy0 * wx0)
        _scatter(adj_planes, e, y0, x0 + 1, c, size, g * wy0 * wx1)
        _scatter(adj_planes, e, y0 + 1, x0, c, size, g * wy1 * wx0)
        _scatter(adj_planes, e, y0 + 1, x0 + 1, c, size, g * wy1 * wx1)


def _overloads():
    for scalar, vec in ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d)):
        a4 = wp.array4d(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        pts = wp.array(dtype=vec)
        wp.overload(triplane_forward_point, {"planes": a4, "points": pts, "out": a2})
        wp.overload(triplane_forward_pc, {"planes": a4, "points": pts, "out": a2})
        wp.overload(
            triplane_adjoint_point,
            {"planes": a4, "points": pts, "adj_out": a2, "adj_planes": a4, "adj_points": pts},
        )
        wp.overload(triplane_adjoint_planes_pc, {"points": pts, "adj_out": a2, "adj_planes": a4})


_overloads()


def launch_forward(planes: wp.array, points: wp.array, align: bool, out: wp.array, per_channel: bool) -> None:
    """out[N, C] = sum of the three bilinear plane samples at each point."""
    n, c = out.shape
    if per_channel:
        wp.launch(triplane_forward_pc, dim=(n, c), inputs=[planes, points, int(align)], outputs=[out])
    else:
        wp.launch(triplane_forward_point, dim=n, inputs=[planes, points, int(align)], outputs=[out])


def launch_adjoint(
    planes: wp.array,
    points: wp.array,
    align: bool,
    adj_out: wp.array,
    adj_planes: wp.array | None,
    adj_points: wp.array | None,
    per_channel: bool,
) -> None:
    """Accumulate d(loss)/d(planes) and, if ``adj_points`` is given, d(loss)/d(points)."""
    n, c = adj_out.shape
    if per_channel and adj_planes is not None:
        wp.launch(triplane_adjoint_planes_pc, dim=(n, c), inputs=[points, int(align), adj_out], outputs=[adj_planes])
        if adj_points is None:
            return
        want_planes = 0
    else:
        want_planes = int(adj_planes is not None)
    dummy_planes = adj_planes if adj_planes is not None else planes
    dummy_points = adj_points if adj_points is not None else points
    wp.launch(
        triplane_adjoint_point,
        dim=n,
        inputs=[planes, points, int(align), adj_out, want_planes, int(adj_points is not None)],
        outputs=[dummy_planes, dummy_points],
    )
