"""CUDA-graph replay of fixed-shape steps (tow3d_warp.graphs): eager pass-through off CUDA; on CUDA, replays of
torch + Warp work (the tri-plane op, an autograd Newton step inside, the ARAP solve) equal eager calls on new
inputs, the graphed encoder equals the module in value and gradient, and a function that cannot be captured
falls back to eager with a warning. The edit engine's use of them is checked in tests/test_edit.py."""

from __future__ import annotations

import pytest
import torch

from tow3d_warp.graphs import CapturedCall, GraphedModule, graphed_module

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a CUDA device")


def test_captured_call_is_eager_off_cuda():
    calls = []

    def fn(a, b):
        calls.append(1)
        return a * 2 + b, a.sum()

    cc = CapturedCall(fn, "test")
    a, b = torch.arange(4.0), torch.ones(4)
    out, total = cc(a, b)
    assert torch.equal(out, torch.tensor([1.0, 3.0, 5.0, 7.0])) and float(total) == 6.0
    assert len(calls) == 1 and cc.stats == {"replayed": 0, "eager": 1, "captures": 0} and not cc.disabled


def test_graphed_module_is_eager_off_cuda():
    net = torch.nn.Linear(3, 2).requires_grad_(False)
    gm = GraphedModule(net, "test")
    x = torch.randn(5, 3, requires_grad=True)
    y = gm(x)
    (g,) = torch.autograd.grad(y.sum(), x)
    assert torch.equal(y, net(x)) and torch.allclose(g, net.weight.sum(0).expand(5, 3))
    assert gm.stats == {"graphed": 0, "eager": 1, "captures": 0}
    assert graphed_module(net, "test") is graphed_module(net, "other name")


def _newton_fn(planes, w):
    """A tracking-like step: tri-plane features (Warp), a small MLP, and an autograd gradient inside."""
    from tow3d_warp.ops import sample_triplane

    def value(x):
        return torch.tanh(sample_triplane(planes, x, points_grad=True) @ w).sum(1)

    def step(p):
        with torch.enable_grad():
            x = p.detach().clone().requires_grad_(True)
            v = value(x)
            (g,) = torch.autograd.grad(v.sum(), x)
        return p - 0.01 * v.detach()[:, None] * g

    def fn(points):
        p = points
        for _ in range(2):
            p = step(p).clamp(-1, 1)
        return p, value(p)

    return fn


@cuda
def test_captured_call_replays_warp_and_autograd():
    gen = torch.Generator(device="cuda").manual_seed(0)
    planes = torch.randn(3, 32, 32, 8, device="cuda", generator=gen)
    w = torch.randn(8, 4, device="cuda", generator=gen)
    fn = _newton_fn(planes, w)
    cc = CapturedCall(fn, "newton")
    for trial in range(4):
        pts = torch.rand(50, 3, device="cuda", generator=gen) * 1.8 - 0.9
        got_p, got_v = cc(pts)
        want_p, want_v = fn(pts)
        torch.testing.assert_close(got_p, want_p, rtol=0, atol=1e-6)
        torch.testing.assert_close(got_v, want_v, rtol=0, atol=1e-5)
    assert not cc.disabled and cc.stats == {"replayed": 3, "eager": 1, "captures": 1}
    assert cc.check_errors and max(cc.check_errors.values()) <= 1e-5


@cuda
def test_captured_call_replays_arap_solver():
    from tow3d_warp.ops import ArapSolver, arap_solve, knn

    gen = torch.Generator(device="cuda").manual_seed(1)
    rest = torch.rand(200, 3, device="cuda", generator=gen)
    nbr = knn(rest, 5)
    idx = torch.tensor([0, 100, 199], device="cuda")
    aw = torch.ones(200, device="cuda")
    aw[idx] = 0
    solver = ArapSolver(rest, nbr, None, idx, anchor_weights=aw)
    cc = CapturedCall(lambda t, a, i: solver.solve(t, a, init=i, iterations=8, tol=0.0), "arap")
    for trial in range(3):
        tgt = rest[idx] + 0.1 * torch.randn(3, 3, device="cuda", generator=gen)
        anchors = rest + 0.02 * torch.randn(200, 3, device="cuda", generator=gen)
        got = cc(tgt, anchors, rest)
        want = arap_solve(rest, nbr, None, idx, tgt, init=rest, iterations=8, tol=0.0, anchors=anchors,
                          anchor_weights=aw)
        torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    assert not cc.disabled and cc.stats["replayed"] == 2


@cuda
def test_captured_call_falls_back_when_capture_fails():
    assert torch.cuda.current_stream() == torch.cuda.default_stream()
    def fn(x):
        return x * float(x.sum())  # a host read: cannot be captured

    cc = CapturedCall(fn, "host read")
    x = torch.arange(3.0, device="cuda")
    with pytest.warns(RuntimeWarning, match="CUDA graph of host read disabled"):
        y = cc(x)
    assert torch.equal(y, x * 3.0)
    assert torch.equal(cc(x + 1), (x + 1) * 6.0)  # eager from now on, still right
    assert cc.disabled and cc.stats["replayed"] == 0
    assert torch.cuda.current_stream() == torch.cuda.default_stream()  # the failed capture's stream is gone
    assert torch.equal(torch.arange(3.0, device="cuda") * 2, x * 2)  # and the device still works
    # and so does its random generator (a capture that raised left it in capture mode: torch.rand failed with
    # "Offset increment outside graph capture encountered unexpectedly" until graphs.reset_capture_state)
    assert torch.rand(3, device="cuda").shape == (3,)


@cuda
def test_graphed_module_matches_module_in_value_and_gradient():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, padding=1), torch.nn.BatchNorm2d(8), torch.nn.ReLU(),
                              torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten(), torch.nn.Linear(8, 5))
    net = net.cuda().eval().requires_grad_(False)
    gm = GraphedModule(net, "conv")
    for trial in range(3):
        x = torch.rand(6, 3, 32, 32, device="cuda")
        xg, xe = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
        yg, ye = gm(xg), net(xe)
        proj = torch.randn_like(ye)
        (gg,) = torch.autograd.grad((yg * proj).sum(), xg)
        (ge,) = torch.autograd.grad((ye * proj).sum(), xe)
        torch.testing.assert_close(yg, ye, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(gg, ge, rtol=1e-4, atol=1e-6)
    with torch.no_grad():
        torch.testing.assert_close(gm(x), net(x))  # no gradient wanted: the module itself
    assert not gm.disabled and gm.stats["graphed"] == 3 and gm.stats["captures"] == 1


@cuda
def test_captured_call_rejects_a_replay_that_differs():
    """A tolerance no replay can meet (< 0): the check fails, the signature runs eagerly, results stay right."""
    cc = CapturedCall(lambda x: x * 2 + 1, "strict", check_tol=-1.0)
    x = torch.arange(4.0, device="cuda")
    with pytest.warns(RuntimeWarning, match=r"CUDA graph of strict disabled .*graph replay differs from the eager"):
        y = cc(x)
    assert torch.equal(y, x * 2 + 1) and torch.equal(cc(x + 1), x * 2 + 3)
    assert cc.stats == {"replayed": 0, "eager": 2, "captures": 1}


@cuda
def test_captured_call_probe_catches_a_graph_that_froze_its_input():
    """A function that memoises by storage address is right eagerly (each call's input is a new tensor) but
    captures a constant (the static input's address was memoised during warm-up): the probe (a perturbed input)
    sees the replay differ, and the signature runs eagerly."""
    memo = {}

    def fn(x):
        if x.data_ptr() not in memo:
            memo[x.data_ptr()] = x * 2
        return memo[x.data_ptr()] + 0

    cc = CapturedCall(fn, "memo")
    x = torch.linspace(1.0, 2.0, 8, device="cuda")
    with pytest.warns(RuntimeWarning, match="CUDA graph of memo disabled .*graph replay differs"):
        assert torch.equal(cc(x), x * 2)
    assert cc.disabled and cc.check_errors


def test_relative_difference():
    from tow3d_warp.graphs import relative_difference

    a = torch.tensor([1.0, -4.0, 2.0])
    assert relative_difference(a + torch.tensor([0.0, 0.5, 0.0]), a) == pytest.approx(0.5 / 4.0)
    small = torch.tensor([0.1, -0.2])
    assert relative_difference(small + 0.05, small) == pytest.approx(0.05)  # scale at least 1
    assert relative_difference(torch.empty(0), torch.empty(0)) == 0.0
