"""ARAP over a point graph: knn vs cKDTree, rotations and energy vs a numpy reference, rigid invariance,
gradients (gradcheck, envelope theorem), the local-global solver, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from tow3d_warp.ops import (
    arap_energy,
    arap_energy_torch,
    arap_rotations,
    arap_rotations_torch,
    arap_solve,
    ArapSolver,
    knn,
)

# ----------------------------------------------------------------------------------------------------------------
# independent numpy reference


def np_rotations(rest, deformed, nbr, w=None):
    """R_i = argmax tr(R S_i) over SO(3), S_i = sum_j w_ij e_ij f_ij^T, from numpy's SVD."""
    rest, deformed = np.asarray(rest, np.float64), np.asarray(deformed, np.float64)
    nbr = np.asarray(nbr, np.int64)
    w = np.ones(nbr.shape) if w is None else np.asarray(w, np.float64)
    out = np.empty((len(rest), 3, 3))
    for i in range(len(rest)):
        e = rest[i] - rest[nbr[i]]
        f = deformed[i] - deformed[nbr[i]]
        s = (w[i][:, None] * e).T @ f
        u, _, vt = np.linalg.svd(s)
        v = vt.T
        if np.linalg.det(v @ u.T) < 0:
            v[:, 2] *= -1  # flip the axis of the smallest singular value
        out[i] = v @ u.T
    return out


def np_energy(rest, deformed, nbr, w=None, rot=None):
    rest, deformed = np.asarray(rest, np.float64), np.asarray(deformed, np.float64)
    nbr = np.asarray(nbr, np.int64)
    w = np.ones(nbr.shape) if w is None else np.asarray(w, np.float64)
    rot = np_rotations(rest, deformed, nbr, w) if rot is None else np.asarray(rot, np.float64)
    e = rest[:, None, :] - rest[nbr]
    f = deformed[:, None, :] - deformed[nbr]
    res = f - np.einsum("nab,nkb->nka", rot, e)
    return float((w * (res**2).sum(-1)).sum())


def _cloud(n, seed, dtype=torch.float64, device="cpu", k=6, noise=0.15):
    """Random points, a smooth non-rigid deformation plus noise, kNN graph and positive weights."""
    g = torch.Generator().manual_seed(seed)
    rest = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 1.0, 0.6], dtype=torch.float64)
    rot = torch.tensor(Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix())
    deformed = rest @ rot.T + 0.3 * torch.sin(2 * rest[:, [1, 2, 0]]) + noise * torch.randn(
        n, 3, generator=g, dtype=torch.float64
    )
    nbr = knn(rest, k)
    w = 0.2 + torch.rand(n, k, generator=g, dtype=torch.float64)
    return rest.to(dtype).to(device), deformed.to(dtype).to(device), nbr.to(device), w.to(dtype).to(device)


def _rigid(seed):
    rot = Rotation.random(random_state=seed).as_matrix()
    t = np.random.default_rng(seed).normal(size=3)
    return torch.tensor(rot), torch.tensor(t)


# ----------------------------------------------------------------------------------------------------------------
# knn


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_knn_matches_ckdtree(device, dtype):
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(700, 3, generator=g, dtype=torch.float64)
    nbr = knn(pts.to(dtype).to(device), 7, chunk_size=128)  # several chunks, the last one partial
    assert nbr.dtype == torch.int32 and nbr.shape == (700, 7) and nbr.device.type == torch.device(device).type
    nbr = nbr.cpu().numpy()
    dist, idx = cKDTree(pts.numpy()).query(pts.numpy(), k=8)
    assert (idx[:, 0] == np.arange(700)).all()  # cKDTree returns the point itself first
    assert not (nbr == np.arange(700)[:, None]).any()
    np.testing.assert_array_equal(np.sort(nbr, 1), np.sort(idx[:, 1:], 1))
    mine = np.linalg.norm(pts.numpy()[:, None] - pts.numpy()[nbr], axis=-1)
    np.testing.assert_allclose(mine, dist[:, 1:], rtol=0, atol=1e-12)  # nearest first


def test_knn_keeps_duplicates_but_not_self():
    pts = torch.tensor([[0.0, 0, 0], [0, 0, 0], [1, 0, 0], [3, 0, 0]])
    nbr = knn(pts, 2)
    assert nbr[0].tolist() == [1, 2] and nbr[1].tolist() == [0, 2]  # the duplicate at distance 0 comes first
    assert nbr[3, 0] == 2 and int(nbr[3, 1]) in (0, 1)  # equidistant: either


@pytest.mark.parametrize(
    "k, error, message",
    [
        (5, ValueError, r"k must be smaller than the number of points \(neighbours exclude .*\), got k=5 for N=5"),
        (0, ValueError, r"k must be >= 1, got 0"),
        (2.0, TypeError, r"k must be an int, got float"),
        (True, TypeError, r"k must be an int, got bool"),
    ],
)
def test_knn_rejects_bad_k(k, error, message):
    with pytest.raises(error, match=message):
        knn(torch.rand(5, 3), k)


def test_knn_rejects_bad_points():
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(5, 2\)"):
        knn(torch.rand(5, 2), 2)
    with pytest.raises(TypeError, match="points must have dtype float32, float64, got int64"):
        knn(torch.zeros(5, 3, dtype=torch.int64), 2)
    with pytest.raises(ValueError, match=r"chunk_size must be a positive int, got 0"):
        knn(torch.rand(5, 3), 2, chunk_size=0)


# ----------------------------------------------------------------------------------------------------------------
# rotations and energy against numpy


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("weighted", [False, True])
def test_rotations_and_energy_match_numpy(device, dtype, weighted):
    rest, deformed, nbr, w = _cloud(400, seed=1, dtype=dtype, device=device)
    w = w if weighted else None
    ref_rot = np_rotations(rest.cpu(), deformed.cpu(), nbr.cpu(), None if w is None else w.cpu())
    # float32: raw svd3 is off by up to 3e-2 here; the Newton polish brings it to 1e-5
    rot_tol, e_tol = (5e-5, 1e-6) if dtype == torch.float32 else (1e-10, 1e-12)
    for fn in (arap_rotations, arap_rotations_torch):
        rot = fn(rest, deformed, nbr, w)
        assert rot.shape == (400, 3, 3) and rot.dtype == dtype and not rot.requires_grad
        np.testing.assert_allclose(rot.cpu().double().numpy(), ref_rot, rtol=0, atol=rot_tol)
        r64 = rot.cpu().double()
        np.testing.assert_allclose(torch.linalg.det(r64).numpy(), 1.0, atol=10 * rot_tol)
        eye = np.broadcast_to(np.eye(3), (400, 3, 3))
        np.testing.assert_allclose((r64.transpose(1, 2) @ r64).numpy(), eye, atol=10 * rot_tol)
    ref_e = np_energy(rest.cpu(), deformed.cpu(), nbr.cpu(), None if w is None else w.cpu())
    for fn in (arap_energy, arap_energy_torch):
        e = fn(rest, deformed, nbr, w)
        assert e.shape == () and e.dtype == dtype
        assert abs(float(e) - ref_e) <= e_tol * ref_e
    # given (arbitrary, even non-orthogonal) rotations are used as they are
    given = torch.randn(400, 3, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ref_given = np_energy(rest.cpu(), deformed.cpu(), nbr.cpu(), None if w is None else w.cpu(), given.numpy())
    e = arap_energy(rest, deformed, nbr, w, rotations=given.to(dtype).to(device))
    assert abs(float(e) - ref_given) <= e_tol * ref_given


def test_rotations_fix_reflections(device):
    """A mirrored copy makes every covariance's determinant negative: the rotation must still be proper and be
    numpy's reflection-fixed optimum (svd3's sign convention is what this checks)."""
    rest, _, nbr, w = _cloud(200, seed=2, device=device)
    mirrored = rest * torch.tensor([1.0, 1.0, -1.0], dtype=rest.dtype, device=device) + 0.01 * torch.sin(7 * rest)
    s_det = []
    for i in range(20):
        e = (rest[i] - rest[nbr[i].long()]).cpu().numpy()
        f = (mirrored[i] - mirrored[nbr[i].long()]).cpu().numpy()
        s_det.append(np.linalg.det((w[i].cpu().numpy()[:, None] * e).T @ f))
    assert max(s_det) < 0
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, 2e-4)):
        rot = arap_rotations(rest.to(dtype), mirrored.to(dtype), nbr, w.to(dtype)).cpu().double()
        ref = np_rotations(rest.cpu(), mirrored.cpu(), nbr.cpu(), w.cpu())
        np.testing.assert_allclose(rot.numpy(), ref, rtol=0, atol=tol)
        np.testing.assert_allclose(torch.linalg.det(rot).numpy(), 1.0, atol=1e-5)


def test_degenerate_covariance_gives_identity(device):
    rest, deformed, nbr, w = _cloud(50, seed=3, device=device)
    w[:10] = 0  # no edge weight: S = 0
    rot = arap_rotations(rest, deformed, nbr, w)
    torch.testing.assert_close(rot[:10].cpu(), torch.eye(3, dtype=rest.dtype).expand(10, 3, 3), rtol=0, atol=1e-12)
    empty = torch.zeros(50, 0, dtype=torch.int32, device=device)
    eye = torch.eye(3, dtype=rest.dtype).expand(50, 3, 3)
    torch.testing.assert_close(arap_rotations(rest, deformed, empty).cpu(), eye)
    assert float(arap_energy(rest, deformed, empty)) == 0.0


@pytest.mark.parametrize("seed", [0, 1])
def test_rigid_motion_has_zero_energy(device, seed):
    rest, _, nbr, w = _cloud(300, seed=seed, device=device)
    rot, t = _rigid(seed)
    moved = rest @ rot.T.to(device) + t.to(device)
    rots = arap_rotations(rest, moved, nbr, w)
    torch.testing.assert_close(rots.cpu(), rot.expand(300, 3, 3), rtol=0, atol=1e-12)
    assert float(arap_energy(rest, moved, nbr, w)) < 1e-10
    assert float(arap_energy_torch(rest, moved, nbr, w)) < 1e-10
    # and a large non-rigid energy to compare with: the test is not vacuous
    assert float(arap_energy(rest, moved + 0.05 * torch.sin(9 * rest), nbr, w)) > 1e-3


# ----------------------------------------------------------------------------------------------------------------
# gradients


def test_gradcheck_fixed_rotations(device):
    rest, deformed, nbr, w = _cloud(16, seed=4, k=4, device=device)
    rot = torch.randn(16, 3, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64).to(device)
    inputs = [t.clone().requires_grad_(True) for t in (rest, deformed, w, rot)]
    assert torch.autograd.gradcheck(lambda r, d, ww, rr: arap_energy(r, d, nbr, ww, rr), inputs)
    # deformed alone (the case the editor uses), weights None
    d = deformed.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: arap_energy(rest, x, nbr, None, rot), (d,))


def test_gradient_with_optimal_rotations_is_the_full_gradient(device):
    """rotations=None: finite differences re-solve the rotations at every step, the analytic gradient holds them
    fixed; they agree because the rotations are optimal (envelope theorem)."""
    rest, deformed, nbr, w = _cloud(16, seed=5, k=4, device=device)
    d = deformed.clone().requires_grad_(True)
    r = rest.clone().requires_grad_(True)
    ww = w.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b, c: arap_energy(a, b, nbr, c), (r, d, ww))
    g_free = torch.autograd.grad(arap_energy(rest, d, nbr, w), d)[0]
    g_fixed = torch.autograd.grad(arap_energy(rest, d, nbr, w, arap_rotations(rest, d, nbr, w)), d)[0]
    torch.testing.assert_close(g_free, g_fixed, rtol=0, atol=1e-13)
    g_torch = torch.autograd.grad(arap_energy_torch(rest, d, nbr, w), d)[0]
    torch.testing.assert_close(g_free, g_torch, rtol=1e-12, atol=1e-12)


def test_float32_gradients_match_float64_reference(device):
    rest, deformed, nbr, w = _cloud(500, seed=6, device=device)
    d64 = deformed.clone().requires_grad_(True)
    r64 = rest.clone().requires_grad_(True)
    arap_energy_torch(r64, d64, nbr, w).backward()
    d32 = deformed.float().requires_grad_(True)
    r32 = rest.float().requires_grad_(True)
    e = arap_energy(r32, d32, nbr, w.float())
    (2.5 * e).backward(retain_graph=True)  # a scalar upstream gradient other than 1
    scale = d64.grad.abs().max()
    torch.testing.assert_close(d32.grad.double() / 2.5, d64.grad, rtol=0, atol=1e-4 * scale)
    torch.testing.assert_close(r32.grad.double() / 2.5, r64.grad, rtol=0, atol=1e-4 * scale)
    # a second backward through the same graph accumulates, it does not zero or double-count
    first = d32.grad.clone()
    (2.5 * e).backward()
    torch.testing.assert_close(d32.grad, 2 * first)


def test_only_requested_gradients(device):
    rest, deformed, nbr, w = _cloud(30, seed=7, device=device)
    d = deformed.clone().requires_grad_(True)
    ww = w.clone().requires_grad_(True)
    e = arap_energy(rest, d, nbr, ww)
    assert e.requires_grad
    e.backward()
    assert d.grad is not None and d.grad.abs().sum() > 0 and rest.grad is None
    torch.testing.assert_close(ww.grad, torch.autograd.grad(arap_energy_torch(rest, deformed, nbr, ww), ww)[0])
    assert not arap_energy(rest, deformed, nbr, w).requires_grad


# ----------------------------------------------------------------------------------------------------------------
# local-global solver


def _slab(n, seed, device):
    g = torch.Generator().manual_seed(seed)
    rest = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64)
    return rest.to(device), knn(rest.to(device), 8), g


def test_solve_recovers_rigid_motion(device):
    rest, nbr, g = _slab(200, seed=8, device=device)
    rot = torch.tensor(Rotation.from_rotvec(np.deg2rad(60) * np.array([1.0, 2.0, 3.0]) / np.sqrt(14)).as_matrix())
    moved = rest @ rot.T.to(device) + torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64, device=device)
    idx = torch.randperm(200, generator=g)[:20].to(device)
    # the rigid motion is the global minimum (F = 0) and a fixed point
    d, hist = arap_solve(rest, nbr, None, idx, moved[idx], init=moved, iterations=3, return_energy=True)
    torch.testing.assert_close(d, moved, rtol=0, atol=1e-10)
    assert float(hist[-1]) < 1e-18
    # from the rest pose the local-global iterations reach it (linear convergence: see arap_solve's docstring)
    d, hist = arap_solve(rest, nbr, None, idx, moved[idx], iterations=120, tol=0, return_energy=True)
    assert d.dtype == torch.float64 and d.shape == (200, 3)
    assert float((d - moved).abs().max()) < 1e-4
    assert float(hist[-1]) < 1e-8 * float(hist[0])
    assert bool((hist[1:] <= hist[:-1] * (1 + 1e-12)).all())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_solve_handle_pull(device, dtype):
    rest, nbr, _ = _slab(300, seed=9, device=device)
    fixed = (rest[:, 0] < 0.25).nonzero()[:, 0]
    handle = (rest[:, 0] > 1.75).nonzero()[:, 0]
    idx = torch.cat([fixed, handle])
    lift = torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64, device=device)
    tgt = torch.cat([rest[fixed], rest[handle] + lift])
    out, hist = arap_solve(
        rest.to(dtype), nbr, None, idx, tgt.to(dtype), iterations=150, constraint_weight=1e5, return_energy=True
    )
    assert out.dtype == dtype
    assert float((out[idx].double() - tgt).norm(dim=1).max()) < 1e-4  # soft targets, met to ~stress / lambda
    assert bool((hist[1:] <= hist[:-1] * (1 + 1e-12)).all())  # monotone (F, computed in float64)
    assert len(hist) < 151  # stopped on tol
    # the middle bends, it does not stretch: ARAP energy far below the linear (first-iteration) solution
    e_final = float(arap_energy(rest, out.double(), nbr))
    assert e_final < 0.5 * float(hist[1])
    # the sparse CG path takes the same steps (10 of them, to keep the test short)
    kw = dict(iterations=10, tol=0, constraint_weight=1e5)
    out_cg = arap_solve(rest.to(dtype), nbr, None, idx, tgt.to(dtype), solver="cg", **kw)
    out_dense = arap_solve(rest.to(dtype), nbr, None, idx, tgt.to(dtype), solver="dense", **kw)
    torch.testing.assert_close(out_cg.double(), out_dense.double(), rtol=0, atol=1e-7 if dtype == torch.float64 else 1e-6)


def test_solve_global_step_and_result_are_stationary(device):
    """Independent of the solver's own linear algebra: the gradient of F (from arap_energy's checked gradient plus
    the penalty) vanishes after one global step at the rotations used, and at the converged result."""
    rest, nbr, g = _slab(120, seed=15, device=device)
    w = (0.5 + torch.rand(120, 8, generator=g, dtype=torch.float64)).to(device)  # asymmetric w_ij != w_ji
    idx = torch.tensor([0, 7, 50, 119], device=device)
    tgt = rest[idx] + 0.3 * torch.randn(4, 3, generator=g, dtype=torch.float64).to(device)
    anchors = rest + 0.05
    aw = torch.rand(120, generator=g, dtype=torch.float64).to(device)
    lam = 50.0

    def grad_f(d, rot):
        d = d.clone().requires_grad_(True)
        f = arap_energy(rest, d, nbr, w, rot) + lam * ((d[idx] - tgt) ** 2).sum()
        f = f + (aw[:, None] * (d - anchors) ** 2).sum()
        return torch.autograd.grad(f, d)[0]

    kw = dict(constraint_weight=lam, anchors=anchors, anchor_weights=aw, tol=0)
    d1 = arap_solve(rest, nbr, w, idx, tgt, iterations=1, **kw)
    rot0 = arap_rotations(rest, rest, nbr, w)  # the first global step uses the rotations at init = rest
    scale = float(grad_f(rest, rot0).abs().max())
    assert float(grad_f(d1, rot0).abs().max()) < 1e-10 * scale
    d = arap_solve(rest, nbr, w, idx, tgt, iterations=200, **kw)
    assert float(grad_f(d, None).abs().max()) < 1e-7 * scale  # rotations=None: the full gradient of F


def test_solve_anchors_match_targets_and_pull(device):
    rest, nbr, g = _slab(150, seed=10, device=device)
    idx = torch.tensor([0, 5, 77, 149], device=device)
    tgt = rest[idx] + torch.randn(4, 3, generator=g, dtype=torch.float64).to(device) * 0.2
    a = torch.from_numpy(np.zeros(150)).to(device)
    a[idx] = 1e3
    anchors = torch.zeros_like(rest)
    anchors[idx] = tgt
    d1 = arap_solve(rest, nbr, None, idx, tgt, iterations=15, tol=0, constraint_weight=1e3)
    d2 = arap_solve(rest, nbr, anchors=anchors, anchor_weights=a, iterations=15, tol=0)
    torch.testing.assert_close(d1, d2, rtol=0, atol=1e-10)
    # every point anchored to a rigid copy: the result is that copy
    rot, t = _rigid(11)
    moved = rest @ rot.T.to(device) + t.to(device)
    d = arap_solve(rest, nbr, anchors=moved, anchor_weights=2.0, iterations=60, tol=0)
    torch.testing.assert_close(d, moved, rtol=0, atol=1e-6)


def test_solve_rejects_bad_input():
    rest, nbr, _ = _slab(40, seed=12, device="cpu")
    idx, tgt = torch.tensor([0, 1]), rest[:2] + 0.1
    with pytest.raises(ValueError, match=r"arap_solve needs targets \(targets_idx, targets\) or anchors"):
        arap_solve(rest, nbr)
    with pytest.raises(ValueError, match="targets_idx and targets must be given together"):
        arap_solve(rest, nbr, None, idx)
    with pytest.raises(ValueError, match=r"targets must have shape \(2, 3\), got \(3, 3\)"):
        arap_solve(rest, nbr, None, idx, rest[:3])
    with pytest.raises(ValueError, match=r"targets_idx holds indices in \[0, 40\], outside \[0, 40\)"):
        arap_solve(rest, nbr, None, torch.tensor([0, 40]), tgt)
    with pytest.raises(ValueError, match="weights must be non-negative for arap_solve"):
        arap_solve(rest, nbr, -torch.ones(40, 8, dtype=torch.float64), idx, tgt)
    with pytest.raises(ValueError, match="anchor_weights must be non-negative"):
        arap_solve(rest, nbr, anchors=rest, anchor_weights=-torch.ones(40, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"constraint_weight must be a finite number > 0, got 0.0"):
        arap_solve(rest, nbr, None, idx, tgt, constraint_weight=0)
    with pytest.raises(ValueError, match=r"iterations must be an int >= 0, got -1"):
        arap_solve(rest, nbr, None, idx, tgt, iterations=-1)
    with pytest.raises(ValueError, match=r"solver must be 'auto', 'dense' or 'cg', got 'lu'"):
        arap_solve(rest, nbr, None, idx, tgt, solver="lu")
    with pytest.raises(TypeError, match="inputs must share one dtype, got rest is float64, targets is float32"):
        arap_solve(rest, nbr, None, idx, tgt.float())
    with pytest.raises(ValueError, match=r"init must have shape \(40, 3\), got \(39, 3\)"):
        arap_solve(rest, nbr, None, idx, tgt, init=rest[:39])
    # two clusters far apart, a target in only one of them: the other floats
    two = torch.cat([rest, rest + 100.0])
    nbr2 = knn(two, 8)
    msg = r"1 connected component\(s\) of the neighbour graph \(one holds point 40\) have no target or positive"
    with pytest.raises(ValueError, match=msg):
        arap_solve(two, nbr2, None, idx, tgt)


@pytest.mark.parametrize("solver", ["dense", "cg"])
def test_arap_solver_reused_equals_fresh_solves(device, solver):
    """One factored solver, used for several target/anchor/init sets in turn (the edit engine's per-drag reuse),
    gives for each exactly what a fresh arap_solve gives: no state carries from one solve to the next."""
    rest, nbr, g = _slab(120, seed=21, device=device)
    w = (0.5 + torch.rand(120, 8, generator=g, dtype=torch.float64)).to(device)
    idx = torch.tensor([3, 50, 119], device=device)
    aw = torch.rand(120, generator=g, dtype=torch.float64).to(device)
    aw[idx] = 0.0
    s = ArapSolver(rest, nbr, w, idx, constraint_weight=500.0, anchor_weights=aw, solver=solver)
    prev = None
    for trial in range(3):
        tgt = rest[idx] + 0.2 * torch.randn(3, 3, generator=g, dtype=torch.float64).to(device)
        anchors = rest + 0.05 * torch.randn(120, 3, generator=g, dtype=torch.float64).to(device)
        init = rest if prev is None else prev
        got = s.solve(tgt, anchors, init=init, iterations=6, tol=0)
        want = arap_solve(rest, nbr, w, idx, tgt, init=init, iterations=6, tol=0, constraint_weight=500.0,
                          anchors=anchors, anchor_weights=aw, solver=solver)
        exact = device == "cpu"  # the right-hand side's float64 atomics have no fixed order on a GPU
        same = torch.equal if exact else (lambda a, b: torch.allclose(a, b, rtol=0, atol=1e-12))
        assert same(got, want)
        got_e, hist = s.solve(tgt, anchors, init=init, iterations=4, tol=1e-9, return_energy=True)
        want_e, hist_w = arap_solve(rest, nbr, w, idx, tgt, init=init, iterations=4, tol=1e-9,
                                    constraint_weight=500.0, anchors=anchors, anchor_weights=aw, solver=solver,
                                    return_energy=True)
        assert same(got_e, want_e) and (same(hist, hist_w) if exact else torch.allclose(hist, hist_w, rtol=1e-12))
        assert (hist[1:] <= hist[:-1] + 1e-9).all()
        prev = got


def test_arap_solver_rejects_bad_input():
    rest, nbr, _ = _slab(40, seed=12, device="cpu")
    idx = torch.tensor([0, 1])
    with pytest.raises(ValueError, match=r"ArapSolver needs targets_idx or anchor_weights"):
        ArapSolver(rest, nbr)
    with pytest.raises(ValueError, match="anchor_weights must be non-negative"):
        ArapSolver(rest, nbr, anchor_weights=-torch.ones(40, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"anchor_weights must be a finite number >= 0, got -1.0"):
        ArapSolver(rest, nbr, anchor_weights=-1.0)
    with pytest.raises(ValueError, match=r"targets_idx holds indices in \[0, 40\], outside \[0, 40\)"):
        ArapSolver(rest, nbr, None, torch.tensor([0, 40]))
    s = ArapSolver(rest, nbr, None, idx)
    with pytest.raises(ValueError, match="targets must be given exactly when the solver was built with targets_idx"):
        s.solve()
    with pytest.raises(ValueError, match="anchors must be given exactly when the solver was built with anchor_weights"):
        s.solve(rest[:2], rest)
    with pytest.raises(ValueError, match=r"targets must have shape \(2, 3\), got \(3, 3\)"):
        s.solve(rest[:3])
    with pytest.raises(ValueError, match="targets contains NaN or Inf values"):
        s.solve(torch.full((2, 3), float("nan"), dtype=torch.float64))
    with pytest.raises(TypeError, match="inputs must share one dtype, got rest is float64, targets is float32"):
        s.solve(rest[:2].float())
    with pytest.raises(ValueError, match=r"iterations must be an int >= 0, got -1"):
        s.solve(rest[:2], iterations=-1)


# ----------------------------------------------------------------------------------------------------------------
# input validation of the Warp ops


def test_ops_reject_bad_input():
    rest, deformed, nbr, w = _cloud(10, seed=13, k=3)
    for fn in (arap_rotations, arap_energy):
        with pytest.raises(ValueError, match=r"rest must have shape \(N, 3\), got \(10, 2\)"):
            fn(rest[:, :2], deformed, nbr)
        with pytest.raises(ValueError, match=r"deformed must have shape \(10, 3\), got \(9, 3\)"):
            fn(rest, deformed[:9], nbr)
        with pytest.raises(ValueError, match=r"neighbors must have shape \(10, k\), got \(9, 3\)"):
            fn(rest, deformed, nbr[:9])
        with pytest.raises(TypeError, match="neighbors must have dtype int32, int64, got float32"):
            fn(rest, deformed, nbr.float())
        bad = nbr.clone()
        bad[4, 1] = 10
        with pytest.raises(ValueError, match=r"neighbors holds indices in \[0, 10\], outside \[0, 10\)"):
            fn(rest, deformed, bad)
        bad[4, 1] = -1
        with pytest.raises(ValueError, match=r"neighbors holds indices in \[-1, 9\], outside \[0, 10\)"):
            fn(rest, deformed, bad)
        with pytest.raises(ValueError, match=r"weights must have shape \(10, 3\), got \(10, 4\)"):
            fn(rest, deformed, nbr, torch.ones(10, 4, dtype=torch.float64))
        with pytest.raises(TypeError, match="inputs must share one dtype, got rest is float64, deformed is float32"):
            fn(rest, deformed.float(), nbr)
        nan = deformed.clone()
        nan[3, 0] = float("nan")
        with pytest.raises(ValueError, match="deformed contains NaN or Inf values"):
            fn(rest, nan, nbr)
        with pytest.raises(TypeError, match="rest must be a torch.Tensor, got ndarray"):
            fn(rest.numpy(), deformed, nbr)
        if torch.cuda.is_available():
            with pytest.raises(ValueError, match="all inputs must be on one device"):
                fn(rest.cuda(), deformed, nbr)
    with pytest.raises(ValueError, match=r"rotations must have shape \(10, 3, 3\), got \(10, 3\)"):
        arap_energy(rest, deformed, nbr, rotations=torch.zeros(10, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="rotations must have dtype float32, float64, got int64"):
        arap_energy(rest, deformed, nbr, rotations=torch.zeros(10, 3, 3, dtype=torch.int64))


def test_int64_neighbors_and_empty_graph(device):
    rest, deformed, nbr, w = _cloud(40, seed=14, device=device)
    torch.testing.assert_close(arap_rotations(rest, deformed, nbr.long(), w), arap_rotations(rest, deformed, nbr, w))
    torch.testing.assert_close(arap_energy(rest, deformed, nbr.long(), w), arap_energy(rest, deformed, nbr, w))
    none = torch.zeros(0, 3, dtype=torch.float64, device=device)
    assert arap_rotations(none, none, torch.zeros(0, 4, dtype=torch.int32, device=device)).shape == (0, 3, 3)
    assert float(arap_energy(none, none, torch.zeros(0, 4, dtype=torch.int32, device=device))) == 0.0
