"""sample_triplane against torch.nn.functional.grid_sample (via the torch reference), gradcheck, bad input."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from tow3d_warp.ops import sample_triplane, sample_triplane_torch


def _grid_sample_direct(planes, points, align):
    """Independent of sample_triplane_torch: three separate grid_sample calls on channel-first planes."""
    out = 0
    for e, (a, b) in enumerate(((0, 1), (1, 2), (0, 2))):
        img = planes[e].permute(2, 0, 1)[None]  # (1, C, H, W)
        grid = torch.stack([points[:, a], points[:, b]], -1)[None, None]  # (1, 1, N, 2)
        out = out + F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=align)[0, :, 0].t()
    return out


@pytest.mark.parametrize("channels", [32, 8, 3])  # 16-wide, 4-wide and scalar channel chunks in the CPU kernels
@pytest.mark.parametrize("align", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_and_grads_match_grid_sample(device, align, dtype, channels):
    g = torch.Generator().manual_seed(1)
    planes = torch.randn(3, 17, 17, channels, generator=g, dtype=dtype).to(device).requires_grad_(True)
    # beyond [-1, 1] too, so the zero padding is exercised
    points = (torch.rand(500, 3, generator=g, dtype=dtype) * 2.4 - 1.2).to(device).requires_grad_(True)
    out = sample_triplane(planes, points, align_corners=align, points_grad=True)
    ref = _grid_sample_direct(planes, points, align)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert out.shape == (500, channels)
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
    torch.testing.assert_close(sample_triplane_torch(planes, points, align), ref, rtol=tol, atol=tol)
    # a random, non-contiguous upstream gradient
    up = torch.randn(channels, 500, generator=g, dtype=dtype).to(device).t()
    assert not up.is_contiguous()
    ga = torch.autograd.grad(out, (planes, points), up)
    gb = torch.autograd.grad(ref, (planes, points), up)
    torch.testing.assert_close(ga[0], gb[0], rtol=tol, atol=tol)
    torch.testing.assert_close(ga[1], gb[1], rtol=10 * tol, atol=10 * tol)


def test_gradcheck_planes_and_points(device):
    g = torch.Generator().manual_seed(2)
    planes = torch.randn(3, 5, 5, 3, generator=g, dtype=torch.float64).to(device).requires_grad_(True)
    # keep points away from texel boundaries where bilinear sampling has kinks
    points = (torch.rand(12, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8).to(device).requires_grad_(True)
    for align in (False, True):
        assert torch.autograd.gradcheck(lambda p, q: sample_triplane(p, q, align, points_grad=True), (planes, points))


def test_points_grad_off_by_default(device):
    planes = torch.randn(3, 4, 4, 2, device=device, requires_grad=True)
    points = torch.zeros(3, 3, device=device, requires_grad=True)
    out = sample_triplane(planes, points)
    gp, gq = torch.autograd.grad(out.sum(), (planes, points), allow_unused=True)
    assert gp is not None and gp.abs().sum() > 0
    assert gq is None or bool((gq == 0).all())


def test_repeated_backward_keeps_gradients(device):
    """retain_graph + two backward calls: the tape must not zero the first gradient or double the second."""
    planes = torch.randn(3, 4, 4, 2, device=device, requires_grad=True)
    points = torch.rand(6, 3, device=device) * 2 - 1
    out = sample_triplane(planes, points)
    out.sum().backward(retain_graph=True)
    first = planes.grad.clone()
    assert first.abs().sum() > 0
    out.sum().backward()
    torch.testing.assert_close(planes.grad, 2 * first)


@pytest.mark.parametrize(
    "planes_shape, points_shape, message",
    [
        ((3, 4, 4), (5, 3), r"planes must have shape \(3, R, R, C\), got \(3, 4, 4\)"),
        ((2, 4, 4, 2), (5, 3), r"planes must have shape \(3, R, R, C\), got \(2, 4, 4, 2\)"),
        ((3, 4, 5, 2), (5, 3), r"planes must be square, \(3, R, R, C\), got \(3, 4, 5, 2\)"),
        ((3, 4, 4, 2), (5, 2), r"points must have shape \(N, 3\), got \(5, 2\)"),
    ],
)
def test_rejects_bad_shapes(planes_shape, points_shape, message):
    with pytest.raises(ValueError, match=message):
        sample_triplane(torch.zeros(planes_shape), torch.zeros(points_shape))


def test_rejects_bad_dtype_nan_and_mixes():
    planes = torch.zeros(3, 4, 4, 2)
    with pytest.raises(TypeError, match="points must have dtype float32, float64, got int64"):
        sample_triplane(planes, torch.zeros(5, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match="floating-point inputs must share one dtype, got planes is float32, points is float64"):
        sample_triplane(planes, torch.zeros(5, 3, dtype=torch.float64))
    bad = torch.zeros(5, 3)
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="points contains NaN or Inf values"):
        sample_triplane(planes, bad)
    with pytest.raises(TypeError, match="planes must be a torch.Tensor, got ndarray"):
        sample_triplane(planes.numpy(), bad)
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="all inputs must be on one device"):
            sample_triplane(planes.cuda(), torch.zeros(5, 3))


@pytest.mark.parametrize("channels", [32, 3])
@pytest.mark.parametrize("per_channel", [True, False])
def test_both_thread_mappings_match_reference(device, per_channel, channels):
    """The CUDA mapping (a thread per point and channel chunk) and the CPU one (a thread per point) give the same
    values and gradients on any device, so the mapping not chosen for this device is tested too."""
    from tow3d_warp.ops._bridge import apply_program
    from tow3d_warp.ops.triplane import _TriplaneProgram

    g = torch.Generator().manual_seed(5)
    planes = torch.randn(3, 9, 9, channels, generator=g).to(device).requires_grad_(True)
    points = (torch.rand(300, 3, generator=g) * 2.2 - 1.1).to(device).requires_grad_(True)
    (out,) = apply_program(_TriplaneProgram(False, True, per_channel=per_channel), torch.device(device), planes,
                           points)
    ref = sample_triplane_torch(planes, points)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    up = torch.randn_like(out)
    ga = torch.autograd.grad(out, (planes, points), up)
    gb = torch.autograd.grad(ref, (planes, points), up)
    torch.testing.assert_close(ga[0], gb[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ga[1], gb[1], rtol=1e-4, atol=1e-4)
