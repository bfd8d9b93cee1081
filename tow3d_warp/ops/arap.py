"""As-rigid-as-possible deformation of a point graph: the torch ops over kernels/arap.py, and pure-torch references.

A point graph is ``N`` points with ``k`` neighbours each: ``neighbors (N, k)`` int32 (from :func:`knn` or any
other rule) and optional non-negative ``weights (N, k)`` (None: all ones). Point i owns the directed edges
(i, j = neighbors[i, jj]), with rest edge ``e_ij = r_i - r_j`` and deformed edge ``f_ij = d_i - d_j``; the ARAP
energy is

    E(d) = sum_i sum_jj w_ij |f_ij - R_i e_ij|^2,    R_i = argmin over SO(3) (the local step).

Because every R_i is optimal for the current d, dE/dd with R held fixed equals the full gradient (envelope
theorem), so :func:`arap_energy` computes rotations without differentiating them.

| function | what | differentiable |
|---|---|---|
| :func:`knn` | k nearest other points (torch) | no |
| :func:`arap_rotations` | local step (Warp, ``wp.svd3``) | no (detached) |
| :func:`arap_energy` | energy, given or optimal rotations (Warp, own adjoint) | rest, deformed, weights, rotations |
| :func:`arap_solve` | local-global iterations, soft targets and anchors | no (detached) |
| :class:`ArapSolver` | ``arap_solve`` with the matrix factored once, for repeated solves | no (detached) |
| :func:`arap_rotations_torch`, :func:`arap_energy_torch` | pure-torch references | energy: torch autograd |
"""

from __future__ import annotations

import math
import numbers

import torch
import warp as wp

from ..kernels import arap as K
from ._bridge import TapeProgram, apply_program, check_index, check_same_device, check_same_dtype, check_tensor
from ._bridge import scalar_type

# Warp's own vec3 / mat33 classes: launches type-check arguments, and an identical but distinct class (as
# wp.types.vector(3, ...) returns) takes the slow structural comparison on every launch
_VEC3 = {torch.float32: wp.vec3f, torch.float64: wp.vec3d}
_MAT33 = {torch.float32: wp.mat33f, torch.float64: wp.mat33d}

_DENSE_MAX_POINTS = 4000  # arap_solve(solver="auto") factors a dense N x N matrix up to this size, else runs CG


# ----------------------------------------------------------------------------------------------------------------
# validation


def _check_graph(rest, deformed, neighbors, weights, rotations=None, deformed_name="deformed"):
    """Validate a point graph; returns (device, dtype, neighbors as contiguous int32)."""
    check_tensor("rest", rest, shape=("N", 3))
    n = rest.shape[0]
    if deformed is not None:
        check_tensor(deformed_name, deformed, shape=(n, 3))
    check_tensor("neighbors", neighbors, dtypes=(torch.int32, torch.int64), shape=(n, "k"), finite=False)
    k = neighbors.shape[1]
    if weights is not None:
        check_tensor("weights", weights, shape=(n, k))
    if rotations is not None:
        check_tensor("rotations", rotations, shape=(n, 3, 3))
    tensors = dict(rest=rest, neighbors=neighbors)
    floats = dict(rest=rest)
    for name, t in ((deformed_name, deformed), ("weights", weights), ("rotations", rotations)):
        if t is not None:
            tensors[name] = t
            floats[name] = t
    device = check_same_device(**tensors)
    dtype = check_same_dtype(**floats)
    check_index("neighbors", neighbors, n)
    return device, dtype, neighbors.to(torch.int32).contiguous()


def _check_k(k, n: int) -> int:
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise TypeError(f"k must be an int, got {type(k).__name__}")
    k = int(k)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if k >= n:
        raise ValueError(
            f"k must be smaller than the number of points (neighbours exclude the point itself), got k={k} for N={n}"
        )
    return k


def _ones(rest: torch.Tensor, k: int) -> torch.Tensor:
    return torch.ones((rest.shape[0], k), dtype=rest.dtype, device=rest.device)


# ----------------------------------------------------------------------------------------------------------------
# knn


def knn(points: torch.Tensor, k: int, chunk_size: int | None = None) -> torch.Tensor:
    """The ``k`` nearest other points of every point (the point itself is excluded), nearest first.

    Args:
        points: ``(N, 3)`` float32 or float64 on any device torch supports.
        k: ``1 <= k < N``.
        chunk_size: rows of the distance matrix computed at once (default: about 16M distances per chunk).

    Returns:
        ``(N, k)`` int32 indices into ``points``, on the same device. Distances are computed directly (not by the
        |a|^2 - 2ab + |b|^2 expansion, which reorders close neighbours in float32); ties are ordered arbitrarily.
        O(N^2) time, meant for structure-point sets of up to a few ten thousand points.
    """
    check_tensor("points", points, shape=("N", 3))
    n = points.shape[0]
    k = _check_k(k, n)
    if chunk_size is None:
        chunk_size = max(1, (1 << 24) // n)
    elif isinstance(chunk_size, bool) or not isinstance(chunk_size, numbers.Integral) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    p = points.detach()
    out = torch.empty((n, k), dtype=torch.int32, device=p.device)
    for start in range(0, n, chunk_size):
        stop = min(n, start + chunk_size)
        d2 = torch.cdist(p[start:stop], p, compute_mode="donot_use_mm_for_euclid_dist")
        rows = torch.arange(stop - start, device=p.device)
        d2[rows, rows + start] = math.inf
        out[start:stop] = torch.topk(d2, k, dim=1, largest=False, sorted=True).indices.to(torch.int32)
    return out


# ----------------------------------------------------------------------------------------------------------------
# Warp ops


class _RotationsProgram(TapeProgram):
    def run(self, rest, deformed, neighbors, weights):
        dtype = rest.dtype
        v3, m3 = _VEC3[dtype], _MAT33[dtype]
        wrest = self.input(rest, v3, False)
        wdef = self.input(deformed, v3, False)
        wnbr = self.input(neighbors, wp.int32, False)
        wweights = self.input(weights, scalar_type(dtype), False)
        wrot, rot = self.output((rest.shape[0], 3, 3), m3, dtype, rest.device, grad=False, zero=False)
        K.launch_rotations(wrest, wdef, wnbr, wweights, wrot)
        return (rot,)


class _EnergyProgram(TapeProgram):
    """Per-point ARAP energies; the rotations are an input, or computed here (not differentiated) when absent."""

    def run(self, rest, deformed, neighbors, weights, rotations=None):
        dtype = rest.dtype
        s, v3, m3 = scalar_type(dtype), _VEC3[dtype], _MAT33[dtype]
        n = rest.shape[0]
        want_rest, want_def, want_w = rest.requires_grad, deformed.requires_grad, weights.requires_grad
        want_rot = rotations is not None and rotations.requires_grad
        wrest = self.input(rest, v3, want_rest)
        wdef = self.input(deformed, v3, want_def)
        wnbr = self.input(neighbors, wp.int32, False)
        wweights = self.input(weights, s, want_w)
        if rotations is None:
            wrot = wp.empty(n, dtype=m3)
            K.launch_rotations(wrest, wdef, wnbr, wweights, wrot)
        else:
            wrot = self.input(rotations, m3, want_rot)
        wout, out = self.output((n,), s, dtype, rest.device, grad=True, zero=False)
        K.launch_energy(wrest, wdef, wnbr, wweights, wrot, wout)

        def adjoint():
            K.launch_energy_adjoint(
                wrest,
                wdef,
                wnbr,
                wweights,
                wrot,
                wout.grad,
                wrest.grad if want_rest else None,
                wdef.grad if want_def else None,
                wweights.grad if want_w else None,
                wrot.grad if want_rot else None,
            )

        self.record_adjoint(adjoint)
        return (out,)


class _RhsProgram(TapeProgram):
    """rhs_data + the ARAP part of the global step's right-hand side (arap_solve only; not differentiated)."""

    def __init__(self, rhs_data: torch.Tensor):
        super().__init__()
        self.rhs_data = rhs_data

    def run(self, rest, neighbors, weights, rotations):
        dtype = rest.dtype
        wrest = self.input(rest, _VEC3[dtype], False)
        wnbr = self.input(neighbors, wp.int32, False)
        wweights = self.input(weights, scalar_type(dtype), False)
        wrot = self.input(rotations, _MAT33[dtype], False)
        wrhs, rhs = self.output(tuple(self.rhs_data.shape), _VEC3[dtype], dtype, rest.device, grad=False, zero=False)
        rhs.copy_(self.rhs_data)
        K.launch_rhs(wrest, wnbr, wweights, wrot, wrhs)
        return (rhs,)


def arap_rotations(
    rest: torch.Tensor, deformed: torch.Tensor, neighbors: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Best rotation of every point's edges (the ARAP local step).

    ``R_i = V U^T`` from ``S_i = sum_j w_ij (r_i - r_j)(d_i - d_j)^T = U diag(s) V^T``, with the reflection fixed
    (det R_i = +1). A point whose covariance vanishes (no neighbours, zero weights, collapsed edges) gets the
    identity; where S_i has repeated singular values the rotation is not unique and any optimum may be returned.

    Args:
        rest: ``(N, 3)`` float32 or float64, on cpu or cuda.
        deformed: ``(N, 3)``, same dtype and device.
        neighbors: ``(N, k)`` int32 or int64 indices in ``[0, N)``, same device.
        weights: ``(N, k)`` edge weights, same dtype and device, or None for ones.

    Returns:
        ``(N, 3, 3)`` rotations, same dtype and device; detached (not differentiable).
    """
    device, _, nbr = _check_graph(rest, deformed, neighbors, weights)
    n, k = nbr.shape
    if n == 0 or k == 0:
        return torch.eye(3, dtype=rest.dtype, device=device).expand(n, 3, 3).clone()
    w = weights if weights is not None else _ones(rest, k)
    (rot,) = apply_program(_RotationsProgram(), device, rest.detach(), deformed.detach(), nbr, w.detach())
    return rot


def arap_energy(
    rest: torch.Tensor,
    deformed: torch.Tensor,
    neighbors: torch.Tensor,
    weights: torch.Tensor | None = None,
    rotations: torch.Tensor | None = None,
) -> torch.Tensor:
    """ARAP energy ``sum_i sum_j w_ij |(d_i - d_j) - R_i (r_i - r_j)|^2`` (no 1/2, no normalisation).

    Args:
        rest, deformed: ``(N, 3)`` float32 or float64, on cpu or cuda.
        neighbors: ``(N, k)`` int32 or int64 indices in ``[0, N)``.
        weights: ``(N, k)`` or None (ones).
        rotations: ``(N, 3, 3)`` or None: then the optimal rotations of :func:`arap_rotations` are computed in
            the same Warp program and held fixed, which gives the exact gradient of ``min_R E`` (R optimal).

    Returns:
        A scalar tensor, same dtype and device. Gradients flow to ``deformed``, ``rest``, ``weights`` and a given
        ``rotations``, each only when it requires grad (hand-written Warp adjoint).
    """
    device, _, nbr = _check_graph(rest, deformed, neighbors, weights, rotations)
    n, k = nbr.shape
    if n == 0 or k == 0:
        zero = deformed.sum() * 0 + rest.sum() * 0
        return zero if weights is None else zero + weights.sum() * 0
    w = weights if weights is not None else _ones(rest, k)
    args = (rest, deformed, nbr, w) if rotations is None else (rest, deformed, nbr, w, rotations)
    (per_point,) = apply_program(_EnergyProgram(), device, *args)
    return per_point.sum()


# ----------------------------------------------------------------------------------------------------------------
# pure-torch references


def arap_rotations_torch(
    rest: torch.Tensor, deformed: torch.Tensor, neighbors: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Pure-torch reference of :func:`arap_rotations` (``torch.linalg.svd`` with the reflection fix); detached."""
    _, _, nbr = _check_graph(rest, deformed, neighbors, weights)
    nbr = nbr.long()
    with torch.no_grad():
        e = rest[:, None, :] - rest[nbr]  # (N, k, 3)
        f = deformed[:, None, :] - deformed[nbr]
        w = torch.ones(nbr.shape, dtype=rest.dtype, device=rest.device) if weights is None else weights
        cov = torch.einsum("nk,nka,nkb->nab", w, e, f)
        u, _, vh = torch.linalg.svd(cov)
        v = vh.transpose(-1, -2)
        sign = torch.sign(torch.linalg.det(v @ u.transpose(-1, -2)))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        v = torch.cat([v[..., :2], v[..., 2:] * sign[:, None, None]], dim=-1)  # flip the smallest singular axis
        return v @ u.transpose(-1, -2)


def arap_energy_torch(
    rest: torch.Tensor,
    deformed: torch.Tensor,
    neighbors: torch.Tensor,
    weights: torch.Tensor | None = None,
    rotations: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pure-torch reference of :func:`arap_energy` (torch autograd; optimal rotations are detached constants)."""
    _, _, nbr = _check_graph(rest, deformed, neighbors, weights, rotations)
    if rotations is None:
        rotations = arap_rotations_torch(rest, deformed, nbr, None if weights is None else weights.detach())
    nbr = nbr.long()
    e = rest[:, None, :] - rest[nbr]
    f = deformed[:, None, :] - deformed[nbr]
    res = f - torch.einsum("nab,nkb->nka", rotations, e)
    sq = (res * res).sum(-1)
    return sq.sum() if weights is None else (weights * sq).sum()


# ----------------------------------------------------------------------------------------------------------------
# local-global solver


def _components(n: int, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """Connected-component label (smallest member index) of each point of an undirected edge list."""
    labels = torch.arange(n, device=src.device)
    while True:
        new = labels.clone()
        new.scatter_reduce_(0, dst, labels[src], reduce="amin")
        new.scatter_reduce_(0, src, labels[dst], reduce="amin")
        new = new[new]  # pointer jumping: labels are member indices, so this stays inside the component
        if torch.equal(new, labels):
            return labels
        labels = new


def _pcg(matvec, diag, rhs, x0, tol: float, max_iter: int):
    """Jacobi-preconditioned conjugate gradients for an SPD system, the 3 right-hand-side columns at once.

    Stops when the Jacobi-scaled residual ``|D^-1/2 r|`` of every column is below ``tol`` times that of the
    right-hand side: the unscaled residual would be dominated by the stiff target rows (lambda >> weights) and
    stop far too early for the free points.
    """
    inv = 1.0 / diag[:, None]
    sq = inv.sqrt()
    tiny = torch.finfo(rhs.dtype).tiny
    x = x0.clone()
    r = rhs - matvec(x)
    z = r * inv
    p = z.clone()
    rz = (r * z).sum(0)
    stop = (tol * (rhs * sq).norm(dim=0)).clamp_min(tiny)
    for _ in range(max_iter):
        if bool(((r * sq).norm(dim=0) <= stop).all()):
            break
        ap = matvec(p)
        alpha = rz / (p * ap).sum(0).clamp_min(tiny)
        x += alpha * p
        r -= alpha * ap
        z = r * inv
        rz_new = (r * z).sum(0)
        p = z + (rz_new / rz.clamp_min(tiny)) * p
        rz = rz_new
    return x


def _scalar(name: str, value, *, lo: float, strict: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value < lo or (strict and value == lo):
        raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} {lo:g}, got {value!r}")
    return value


def _check_system(weights, constraint_weight, solver: str) -> float:
    """The checks of the system matrix's own arguments (arap_solve, ArapSolver); returns the constraint weight."""
    if weights is not None and weights.numel() and float(weights.min()) < 0:
        raise ValueError("weights must be non-negative for arap_solve (the system must be positive definite)")
    lam = _scalar("constraint_weight", constraint_weight, lo=0.0, strict=True)
    if solver not in ("auto", "dense", "cg"):
        raise ValueError(f"solver must be 'auto', 'dense' or 'cg', got {solver!r}")
    return lam


def arap_solve(
    rest: torch.Tensor,
    neighbors: torch.Tensor,
    weights: torch.Tensor | None = None,
    targets_idx: torch.Tensor | None = None,
    targets: torch.Tensor | None = None,
    *,
    init: torch.Tensor | None = None,
    iterations: int = 20,
    constraint_weight: float = 1e3,
    anchors: torch.Tensor | None = None,
    anchor_weights: float | torch.Tensor = 1.0,
    tol: float = 1e-8,
    solver: str = "auto",
    return_energy: bool = False,
):
    """Deform a point graph as rigidly as possible under soft position targets (local-global ARAP).

    Minimises over the deformed points d ``(N, 3)``

        F(d) = E_arap(d) + constraint_weight * sum_m |d[targets_idx[m]] - targets[m]|^2
                         + sum_i anchor_weights[i] * |d_i - anchors[i]|^2,

    with E_arap as in :func:`arap_energy`, by alternating the local step (optimal rotations at the current d,
    :func:`arap_rotations`) and the global step (the linear system ``(L + lambda C^T C + diag(a)) d = b(R) +
    lambda C^T c + a * anchors``; L is the graph Laplacian of the symmetric weights w_ij + w_ji; the matrix is
    fixed, so it is factored once).

    Convergence: each half-step minimises F over one block of variables, so F never increases (the returned
    history is non-increasing up to rounding) and the iterates approach a stationary point, typically a local
    minimum. Progress is fast at first, then linear and slow where the deformation holds large rotations: in the
    tests a 60-degree rigid motion pinned at 10% of 200 points is reproduced to 1e-4 after 120 iterations from
    the rest pose, and a bent slab (300 points) meets the 1e-8 relative-decrease test after about 70. For
    interactive use, pass the previous result as ``init`` so that successive calls keep converging. Iteration
    stops after ``iterations`` steps or once the relative decrease of F falls below ``tol``. Targets are soft: a
    target misses by roughly (ARAP stress) / ``constraint_weight`` (about 2.5e-4 at 1e3 and 2.5e-6 at 1e5 for
    that slab with unit weights), so raise the weight for a tighter fit.

    Cost (2-core CPU, float64 inside): the dense path factors once (N = 2000: about 0.1-0.2 s) and then costs
    about 10 ms an iteration (rotations, right-hand side, two triangular solves, energy); the CG path needs no
    N x N matrix but is about 10x slower an iteration.

    Args:
        rest: ``(N, 3)`` float32 or float64 rest positions, on cpu or cuda.
        neighbors: ``(N, k)`` int32/int64 indices in ``[0, N)`` (e.g. :func:`knn`).
        weights: ``(N, k)`` non-negative edge weights, or None (ones).
        targets_idx: ``(M,)`` int32/int64 indices of constrained points (repeats allowed: they add up).
        targets: ``(M, 3)`` positions those points are pulled to.
        init: ``(N, 3)`` starting positions for the first local step (default: ``rest``).
        iterations: maximum number of local-global iterations (>= 0).
        constraint_weight: lambda > 0, in units of the edge weights.
        anchors: ``(N, 3)`` optional per-point data targets (e.g. projections onto a new surface).
        anchor_weights: a number or an ``(N,)`` tensor of non-negative per-point weights for ``anchors``.
        tol: relative-decrease stopping threshold (0: always run ``iterations``).
        solver: ``"dense"`` (Cholesky of the dense N x N matrix), ``"cg"`` (Jacobi-preconditioned conjugate
            gradients on a sparse matrix, warm-started) or ``"auto"`` (dense up to N = 4000).
        return_energy: also return the history of F.

    Every connected component of the graph needs a target or a positive anchor weight, otherwise its position is
    undetermined (ValueError). The computation runs in float64 internally.

    Returns:
        ``(N, 3)`` deformed points (dtype and device of ``rest``, detached); with ``return_energy`` also a float64
        tensor ``(iterations_run + 1,)`` of F, entry 0 at ``init`` and the last at the result.
    """
    device, dtype, nbr = _check_graph(rest, init, neighbors, weights, deformed_name="init")
    n, k = nbr.shape
    if (targets_idx is None) != (targets is None):
        raise ValueError("targets_idx and targets must be given together")
    if targets is not None:
        check_index("targets_idx", targets_idx, n, shape=("M",))
        check_tensor("targets", targets, shape=(targets_idx.shape[0], 3))
    if anchors is not None:
        check_tensor("anchors", anchors, shape=(n, 3))
    if isinstance(anchor_weights, torch.Tensor):
        check_tensor("anchor_weights", anchor_weights, shape=(n,))
        if anchor_weights.numel() and float(anchor_weights.min()) < 0:
            raise ValueError("anchor_weights must be non-negative")
    else:
        anchor_weights = _scalar("anchor_weights", anchor_weights, lo=0.0, strict=False)
    check_same_device(
        rest=rest,
        neighbors=nbr,
        targets_idx=targets_idx,
        targets=targets,
        anchors=anchors,
        anchor_weights=anchor_weights if isinstance(anchor_weights, torch.Tensor) else None,
    )
    check_same_dtype(
        rest=rest,
        targets=targets,
        anchors=anchors,
        anchor_weights=anchor_weights if isinstance(anchor_weights, torch.Tensor) else None,
    )
    lam = _check_system(weights, constraint_weight, solver)
    if isinstance(iterations, bool) or not isinstance(iterations, numbers.Integral) or iterations < 0:
        raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
    tol = _scalar("tol", tol, lo=0.0, strict=False)
    if targets is None and anchors is None:
        raise ValueError(
            "arap_solve needs targets (targets_idx, targets) or anchors: without them the result is only "
            "defined up to a translation"
        )
    if n == 0:
        out = rest.detach().clone()
        return (out, torch.zeros(1, dtype=torch.float64, device=device)) if return_energy else out
    solver_ = ArapSolver._build(rest, nbr, weights, targets_idx if targets is not None else None, lam,
                                anchor_weights if anchors is not None else None, solver)
    return solver_._iterate(targets, anchors, init, iterations, tol, return_energy)


class ArapSolver:
    """:func:`arap_solve` with its fixed part done once: the system matrix, its factorisation and the checks that
    depend only on the graph, the constrained indices and the weights. Each :meth:`solve` then costs the
    local-global iterations alone, with new target positions, anchors and starting points. The edit engine keeps
    one per drag (its structure graph, handle indices and data weights do not change while the shape does).

    Args (as :func:`arap_solve`):
        rest, neighbors, weights: the graph.
        targets_idx: ``(M,)`` indices of the points that :meth:`solve`'s ``targets`` pull, or None.
        constraint_weight: lambda > 0.
        anchor_weights: a number or ``(N,)`` non-negative tensor: :meth:`solve` takes ``anchors``; None: it takes
            none.
        solver: ``"dense"``, ``"cg"`` or ``"auto"``.

    :meth:`solve` returns what ``arap_solve`` returns for the same arguments (the same arithmetic). Its own
    checks are shapes, devices, dtypes and finiteness; the last is skipped while torch captures a CUDA graph
    (``tow3d_warp.graphs``), and with ``tol=0`` and no ``return_energy`` it never synchronises with the host.
    """

    def __init__(self, rest: torch.Tensor, neighbors: torch.Tensor, weights: torch.Tensor | None = None,
                 targets_idx: torch.Tensor | None = None, *, constraint_weight: float = 1e3,
                 anchor_weights: float | torch.Tensor | None = None, solver: str = "auto"):
        device, _, nbr = _check_graph(rest, None, neighbors, weights)
        n = nbr.shape[0]
        if targets_idx is not None:
            check_index("targets_idx", targets_idx, n, shape=("M",))
        if isinstance(anchor_weights, torch.Tensor):
            check_tensor("anchor_weights", anchor_weights, shape=(n,))
            if anchor_weights.numel() and float(anchor_weights.min()) < 0:
                raise ValueError("anchor_weights must be non-negative")
            check_same_device(rest=rest, neighbors=nbr, targets_idx=targets_idx, anchor_weights=anchor_weights)
            check_same_dtype(rest=rest, anchor_weights=anchor_weights)
        else:
            if anchor_weights is not None:
                anchor_weights = _scalar("anchor_weights", anchor_weights, lo=0.0, strict=False)
            check_same_device(rest=rest, neighbors=nbr, targets_idx=targets_idx)
        lam = _check_system(weights, constraint_weight, solver)
        if targets_idx is None and anchor_weights is None:
            raise ValueError(
                "ArapSolver needs targets_idx or anchor_weights: without them the result is only defined up to a "
                "translation"
            )
        if n == 0:
            raise ValueError("ArapSolver needs at least one point")
        self._setup(rest, nbr, weights, targets_idx, lam, anchor_weights, solver)

    @classmethod
    def _build(cls, rest, nbr, weights, targets_idx, lam, anchor_weights, solver) -> "ArapSolver":
        """From arguments :func:`arap_solve` has already checked."""
        self = cls.__new__(cls)
        self._setup(rest, nbr, weights, targets_idx, lam, anchor_weights, solver)
        return self

    def _setup(self, rest, nbr, weights, targets_idx, lam, anchor_weights, solver) -> None:
        device = rest.device
        n, k = nbr.shape
        f64 = torch.float64
        self.n, self.k, self.device, self.dtype, self.lam = n, k, device, rest.dtype, lam
        self.nbr = nbr
        self._rest = rest.detach()
        self.r64 = self._rest.to(f64)
        self.w64 = (weights.detach().to(f64) if weights is not None else torch.ones((n, k), dtype=f64, device=device))
        src = torch.arange(n, device=device).repeat_interleave(k)  # directed edge (src -> dst), owned by src
        dst = nbr.reshape(-1).long()
        wflat = self.w64.reshape(-1)

        # data terms: the diagonal; the right-hand side's lambda C^T c + a * anchors is built per solve
        diag_data = torch.zeros(n, dtype=f64, device=device)
        self.tidx = None if targets_idx is None else targets_idx.long()
        if self.tidx is not None:
            diag_data.index_add_(0, self.tidx, torch.full((self.tidx.shape[0],), lam, dtype=f64, device=device))
        self.a = None
        if anchor_weights is not None:
            self.a = (anchor_weights.detach().to(f64) if isinstance(anchor_weights, torch.Tensor)
                      else torch.full((n,), anchor_weights, dtype=f64, device=device))
            diag_data += self.a

        # every component of the graph (edges of positive weight) needs a data term
        live = (wflat > 0) & (src != dst)
        labels = _components(n, src[live], dst[live])
        pinned = torch.zeros(n, dtype=torch.bool, device=device)
        pinned[labels[diag_data > 0]] = True
        free = (~pinned[labels]).nonzero()
        if free.numel():
            n_free = int(torch.unique(labels[free[:, 0]]).numel())
            raise ValueError(
                f"{n_free} connected component(s) of the neighbour graph (one holds point {int(free[0, 0])}) have no "
                "target or positive anchor weight, so their position is undetermined"
            )

        # the fixed system matrix: Laplacian of the symmetric weights + data diagonal
        deg = torch.zeros(n, dtype=f64, device=device)
        deg.index_add_(0, src, wflat).index_add_(0, dst, wflat)
        diag = deg + diag_data
        self.dense = solver == "dense" or (solver == "auto" and n <= _DENSE_MAX_POINTS)
        if self.dense:
            mat = torch.diag(diag)
            mat.index_put_((src, dst), -wflat, accumulate=True)
            mat.index_put_((dst, src), -wflat, accumulate=True)
            chol, info = torch.linalg.cholesky_ex(mat)
            if int(info) != 0:
                raise ValueError("the ARAP system matrix is not positive definite (check weights and targets)")
            del mat
            self._chol, self._chol_t = chol, chol.mT
        else:
            rows = torch.cat([src, dst, torch.arange(n, device=device)])
            cols = torch.cat([dst, src, torch.arange(n, device=device)])
            vals = torch.cat([-wflat, -wflat, diag])
            self._sparse = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, (n, n),
                                                   check_invariants=False).coalesce()
            self._diag = diag

    def _solve_linear(self, rhs, x0):
        if self.dense:
            # two triangular solves: 3x faster than torch.cholesky_solve for N = 2000 on this CPU
            y = torch.linalg.solve_triangular(self._chol, rhs, upper=False)
            return torch.linalg.solve_triangular(self._chol_t, y, upper=True)
        return _pcg(lambda x: self._sparse @ x, self._diag, rhs, x0, tol=1e-12, max_iter=5000)

    def solve(self, targets: torch.Tensor | None = None, anchors: torch.Tensor | None = None, *,
              init: torch.Tensor | None = None, iterations: int = 20, tol: float = 1e-8, return_energy: bool = False):
        """Deformed points ``(N, 3)`` for ``targets`` ``(M, 3)`` (given iff the solver has ``targets_idx``) and
        ``anchors`` ``(N, 3)`` (given iff it has ``anchor_weights``), from ``init`` (default: the rest pose); as
        :func:`arap_solve`."""
        n = self.n
        if (targets is None) != (self.tidx is None):
            raise ValueError("targets must be given exactly when the solver was built with targets_idx")
        if (anchors is None) != (self.a is None):
            raise ValueError("anchors must be given exactly when the solver was built with anchor_weights")
        tensors = {"rest": self._rest}
        if targets is not None:
            check_tensor("targets", targets, shape=(self.tidx.shape[0], 3))
            tensors["targets"] = targets
        if anchors is not None:
            check_tensor("anchors", anchors, shape=(n, 3))
            tensors["anchors"] = anchors
        if init is not None:
            check_tensor("init", init, shape=(n, 3))
            tensors["init"] = init
        check_same_device(**tensors)
        check_same_dtype(**tensors)
        if isinstance(iterations, bool) or not isinstance(iterations, numbers.Integral) or iterations < 0:
            raise ValueError(f"iterations must be an int >= 0, got {iterations!r}")
        tol = _scalar("tol", tol, lo=0.0, strict=False)
        return self._iterate(targets, anchors, init, iterations, tol, return_energy)

    def _iterate(self, targets, anchors, init, iterations: int, tol: float, return_energy: bool):
        f64, device, n, k, lam = torch.float64, self.device, self.n, self.k, self.lam
        r64, nbr, w64, tidx, a = self.r64, self.nbr, self.w64, self.tidx, self.a
        rhs_data = torch.zeros((n, 3), dtype=f64, device=device)
        tgt64 = targets.detach().to(f64) if targets is not None else None
        anc64 = anchors.detach().to(f64) if anchors is not None else None
        if tgt64 is not None:
            rhs_data.index_add_(0, tidx, lam * tgt64)
        if anc64 is not None:
            rhs_data += a[:, None] * anc64

        def local(d):
            # inputs validated above: straight to the Warp program
            if k == 0:
                return torch.eye(3, dtype=f64, device=device).expand(n, 3, 3)
            return apply_program(_RotationsProgram(), device, r64, d, nbr, w64)[0]

        def objective(d, rot):
            f = apply_program(_EnergyProgram(), device, r64, d, nbr, w64, rot)[0].sum() if k else d.new_zeros(())
            if tgt64 is not None:
                f = f + lam * ((d[tidx] - tgt64) ** 2).sum()
            if anc64 is not None:
                f = f + (a[:, None] * (d - anc64) ** 2).sum()
            return float(f)

        d = init.detach().to(f64).contiguous() if init is not None else r64.clone()
        rot = local(d)
        # the energy (a kernel and a host synchronisation per iteration) only when it is asked for or decides the stop
        track = return_energy or tol > 0
        history = [objective(d, rot)] if track else []
        for it in range(iterations):
            b = apply_program(_RhsProgram(rhs_data), device, r64, nbr, w64, rot)[0] if k else rhs_data
            d = self._solve_linear(b, d)
            if not track:
                if it + 1 < iterations:
                    rot = local(d)
                continue
            rot = local(d)
            history.append(objective(d, rot))
            prev = history[-2]
            if prev - history[-1] <= tol * max(abs(prev), 1e-300):
                break
        out = d.to(self.dtype)
        if return_energy:
            return out, torch.tensor(history, dtype=f64, device=device)
        return out
