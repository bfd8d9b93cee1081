"""As-rigid-as-possible (ARAP) terms over a point graph: local rotations, fixed-rotation energy and its adjoint.

A point graph is ``rest`` / ``deformed`` positions ``(N,)`` vec3, ``neighbors`` ``(N, k)`` int32 and ``weights``
``(N, k)``. Point i owns the directed edges (i, neighbors[i, jj]) with weight weights[i, jj]; its rotation R_i
minimises ``sum_j w_ij |(d_i - d_j) - R_i (r_i - r_j)|^2``.

Rotation convention: ``wp.svd3(S)`` returns U, sigma, V with ``S = U diag(sigma) V^T``, U and V proper rotations
(det +1) and the last singular value carrying the sign of det(S) (a signed SVD: seen on 20k random covariances,
and what tests/test_arap.py::test_rotations_fix_reflections relies on).
With ``S_i = sum_j w_ij e_ij f_ij^T`` (e rest edge, f deformed edge) the maximiser of tr(R S_i) over SO(3) is
therefore ``R_i = V U^T`` with no reflection fix; the kernel still checks det(R) and flips the column of the
smallest singular value if rounding ever makes it negative.

Accuracy: float32 ``svd3`` (4 Jacobi sweeps) gave rotations off by up to 4e-2 from numpy's on well-posed random
covariances (pairwise singular-value sums above 1e-2 of the largest); one Newton step on SO(3) afterwards
(``polish=1``, what the float32 launch uses) brings that to 2.4e-5 for 20% more time; running svd3 in float64
instead gave 2.2e-6 at twice the time. float64 (8 sweeps) needs no polish.

All kernels run one thread per point and are generic over float32 / float64. The adjoint scatters into the
neighbours' gradients with atomics (plain adds on the single-threaded CPU backend).
"""

from __future__ import annotations

from typing import Any

import warp as wp

# hand-written adjoints only: no generated adjoint code to compile
wp.set_module_options({"enable_backward": False})


@wp.func
def _zero_mat(p: Any):
    """A 3x3 zero matrix of p's scalar type."""
    z = p * type(p[0])(0.0)
    return wp.outer(z, z)


@wp.func
def _newton_polish(s: Any, r: Any):
    """One Newton step of max tr(R S) over SO(3) from R = r: R <- exp([w]) r, w solving the 3x3 Newton system.

    With M = (r S)^T the gradient is t = (M12 - M21, M20 - M02, M01 - M10) and the Hessian -(tr(M) I - sym(M)),
    whose eigenvalues at the optimum are the pairwise sums of singular values. Skips (returns r) when the
    Hessian is near singular (rotation not unique) or the step is not small (r was not close).
    """
    m = wp.transpose(r * s)
    t = wp.vector(m[1, 2] - m[2, 1], m[2, 0] - m[0, 2], m[0, 1] - m[1, 0])
    half = type(m[0, 0])(0.5)
    h = wp.identity(n=3, dtype=type(m[0, 0])) * wp.trace(m) - (m + wp.transpose(m)) * half
    tr_h = wp.trace(h)
    if not (wp.determinant(h) > type(m[0, 0])(1.0e-9) * tr_h * tr_h * tr_h):
        return r
    w = -(wp.inverse(h) * t)
    if not (wp.length(w) < type(m[0, 0])(0.1)):
        return r
    # exp([w]) via the normalised quaternion (w/2, 1): exact rotation, O(|w|^3) from exp, far below the step size
    q = wp.normalize(wp.quaternion(w[0] * half, w[1] * half, w[2] * half, type(m[0, 0])(1.0)))
    return wp.quat_to_matrix(q) * r


@wp.kernel
def arap_rotations_kernel(
    rest: wp.array(dtype=Any),
    deformed: wp.array(dtype=Any),
    neighbors: wp.array2d(dtype=wp.int32),
    weights: wp.array2d(dtype=Any),
    polish: int,
    # outputs
    rotations: wp.array(dtype=Any),
):
    i = wp.tid()
    k = neighbors.shape[1]
    ri = rest[i]
    di = deformed[i]
    zero = type(ri[0])(0.0)
    s = _zero_mat(ri)
    for jj in range(k):
        j = neighbors[i, jj]
        s += weights[i, jj] * wp.outer(ri - rest[j], di - deformed[j])
    if wp.ddot(s, s) == zero:
        # every rotation is optimal (no weight, or collapsed edges); svd3 would return an arbitrary one
        rotations[i] = wp.identity(n=3, dtype=type(zero))
        return
    u = _zero_mat(ri)
    v = _zero_mat(ri)
    sigma = ri * zero
    wp.svd3(s, u, sigma, v)
    r = v * wp.transpose(u)
    if wp.determinant(r) < zero:
        # not reached with svd3's signed SVD; kept so a rounding accident cannot return a reflection
        for a in range(3):
            u[a, 2] = -u[a, 2]
        r = v * wp.transpose(u)
    for it in range(polish):
        r = _newton_polish(s, r)
    rotations[i] = r


@wp.kernel
def arap_energy_kernel(
    rest: wp.array(dtype=Any),
    deformed: wp.array(dtype=Any),
    neighbors: wp.array2d(dtype=wp.int32),
    weights: wp.array2d(dtype=Any),
    rotations: wp.array(dtype=Any),
    # outputs
    energy: wp.array(dtype=Any),
):
    """energy[i] = sum_jj w_ij |(d_i - d_j) - R_i (r_i - r_j)|^2."""
    i = wp.tid()
    k = neighbors.shape[1]
    ri = rest[i]
    di = deformed[i]
    rot = rotations[i]
    acc = type(ri[0])(0.0)
    for jj in range(k):
        j = neighbors[i, jj]
        res = (di - deformed[j]) - rot * (ri - rest[j])
        acc += weights[i, jj] * wp.dot(res, res)
    energy[i] = acc


@wp.kernel
def arap_energy_adjoint_kernel(
    rest: wp.array(dtype=Any),
    deformed: wp.array(dtype=Any),
    neighbors: wp.array2d(dtype=wp.int32),
    weights: wp.array2d(dtype=Any),
    rotations: wp.array(dtype=Any),
    adj_energy: wp.array(dtype=Any),
    want_rest: int,
    want_deformed: int,
    want_weights: int,
    want_rotations: int,
    # outputs
    adj_rest: wp.array(dtype=Any),
    adj_deformed: wp.array(dtype=Any),
    adj_weights: wp.array2d(dtype=Any),
    adj_rotations: wp.array(dtype=Any),
):
    """Accumulate the gradients of sum_i adj_energy[i] * energy[i] into the requested adjoint arrays."""
    i = wp.tid()
    k = neighbors.shape[1]
    ri = rest[i]
    di = deformed[i]
    rot = rotations[i]
    g = adj_energy[i]
    two = type(ri[0])(2.0)
    gd = ri * type(ri[0])(0.0)
    gr = gd
    grot = _zero_mat(ri)
    for jj in range(k):
        j = neighbors[i, jj]
        e = ri - rest[j]
        res = (di - deformed[j]) - rot * e
        w = weights[i, jj]
        c = (two * g * w) * res  # d energy_i / d(d_i - d_j)
        if want_deformed != 0:
            gd += c
            wp.atomic_sub(adj_deformed, j, c)
        if want_rest != 0:
            q = wp.transpose(rot) * c  # d energy_i / d(r_i - r_j) = -R^T c
            gr -= q
            wp.atomic_add(adj_rest, j, q)
        if want_weights != 0:
            adj_weights[i, jj] = adj_weights[i, jj] + g * wp.dot(res, res)
        if want_rotations != 0:
            grot -= wp.outer(c, e)
    if want_deformed != 0:
        wp.atomic_add(adj_deformed, i, gd)
    if want_rest != 0:
        wp.atomic_add(adj_rest, i, gr)
    if want_rotations != 0:
        adj_rotations[i] = adj_rotations[i] + grot


@wp.kernel
def arap_rhs_kernel(
    rest: wp.array(dtype=Any),
    neighbors: wp.array2d(dtype=wp.int32),
    weights: wp.array2d(dtype=Any),
    rotations: wp.array(dtype=Any),
    # outputs
    rhs: wp.array(dtype=Any),
):
    """Global-step right-hand side: rhs[i] += sum_j w_ij R_i e_ij and rhs[j] -= w_ij R_i e_ij (rhs pre-filled)."""
    i = wp.tid()
    k = neighbors.shape[1]
    ri = rest[i]
    rot = rotations[i]
    acc = ri * type(ri[0])(0.0)
    for jj in range(k):
        j = neighbors[i, jj]
        v = weights[i, jj] * (rot * (ri - rest[j]))
        acc += v
        wp.atomic_sub(rhs, j, v)
    wp.atomic_add(rhs, i, acc)


def _overloads():
    """Instantiate every kernel for float32 and float64; returns {kernel name: {scalar type: overload}}.

    The launch helpers launch the concrete overload directly: resolving a generic kernel from its arguments costs
    about as much Python time per launch as a small kernel's whole run on the CPU.
    """
    table: dict[str, dict] = {"rotations": {}, "energy": {}, "adjoint": {}, "rhs": {}}
    for scalar, vec, mat in ((wp.float32, wp.vec3f, wp.mat33f), (wp.float64, wp.vec3d, wp.mat33d)):
        pts = wp.array(dtype=vec)
        w2 = wp.array2d(dtype=scalar)
        rots = wp.array(dtype=mat)
        e1 = wp.array(dtype=scalar)
        table["rotations"][scalar] = wp.overload(
            arap_rotations_kernel, {"rest": pts, "deformed": pts, "weights": w2, "rotations": rots}
        )
        table["rhs"][scalar] = wp.overload(
            arap_rhs_kernel, {"rest": pts, "weights": w2, "rotations": rots, "rhs": pts}
        )
        table["energy"][scalar] = wp.overload(
            arap_energy_kernel, {"rest": pts, "deformed": pts, "weights": w2, "rotations": rots, "energy": e1}
        )
        table["adjoint"][scalar] = wp.overload(
            arap_energy_adjoint_kernel,
            {
                "rest": pts,
                "deformed": pts,
                "weights": w2,
                "rotations": rots,
                "adj_energy": e1,
                "adj_rest": pts,
                "adj_deformed": pts,
                "adj_weights": w2,
                "adj_rotations": rots,
            },
        )
    return table


_KERNELS = _overloads()


def _scalar(points: wp.array):
    return points.dtype._wp_scalar_type_


def launch_rotations(
    rest: wp.array, deformed: wp.array, neighbors: wp.array, weights: wp.array, rotations: wp.array
) -> None:
    """rotations[i] = best rotation of point i's edges (local ARAP step). Not differentiated."""
    scalar = _scalar(rest)
    wp.launch(
        _KERNELS["rotations"][scalar],
        dim=rest.shape[0],
        inputs=[rest, deformed, neighbors, weights, int(scalar == wp.float32)],  # polish float32 only
        outputs=[rotations],
        record_tape=False,
    )


def launch_energy(
    rest: wp.array,
    deformed: wp.array,
    neighbors: wp.array,
    weights: wp.array,
    rotations: wp.array,
    energy: wp.array,
) -> None:
    """energy[i] = point i's ARAP energy under the given (fixed) rotations."""
    wp.launch(
        _KERNELS["energy"][_scalar(rest)],
        dim=rest.shape[0],
        inputs=[rest, deformed, neighbors, weights, rotations],
        outputs=[energy],
        record_tape=False,
    )


def launch_energy_adjoint(
    rest: wp.array,
    deformed: wp.array,
    neighbors: wp.array,
    weights: wp.array,
    rotations: wp.array,
    adj_energy: wp.array,
    adj_rest: wp.array | None,
    adj_deformed: wp.array | None,
    adj_weights: wp.array | None,
    adj_rotations: wp.array | None,
) -> None:
    """Accumulate d(loss)/d(input) for each input whose adjoint array is given (None: not computed)."""
    wp.launch(
        _KERNELS["adjoint"][_scalar(rest)],
        dim=rest.shape[0],
        inputs=[
            rest,
            deformed,
            neighbors,
            weights,
            rotations,
            adj_energy,
            int(adj_rest is not None),
            int(adj_deformed is not None),
            int(adj_weights is not None),
            int(adj_rotations is not None),
        ],
        outputs=[
            adj_rest if adj_rest is not None else rest,
            adj_deformed if adj_deformed is not None else deformed,
            adj_weights if adj_weights is not None else weights,
            adj_rotations if adj_rotations is not None else rotations,
        ],
        record_tape=False,
    )


def launch_rhs(rest: wp.array, neighbors: wp.array, weights: wp.array, rotations: wp.array, rhs: wp.array) -> None:
    """Add the ARAP part of the global step's right-hand side, sum_j w_ij (R_i e_ij) on i and minus it on j."""
    wp.launch(
        _KERNELS["rhs"][_scalar(rest)],
        dim=rest.shape[0],
        inputs=[rest, neighbors, weights, rotations],
        outputs=[rhs],
        record_tape=False,
    )
