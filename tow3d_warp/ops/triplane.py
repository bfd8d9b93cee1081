"""Tri-plane sampling: the torch op over kernels/triplane.py, and its pure-torch reference."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..kernels import triplane as K
from ._bridge import TapeProgram, apply_program, check_same_device, check_same_dtype, check_tensor, vec_type
from ._bridge import scalar_type


class _TriplaneProgram(TapeProgram):
    def __init__(self, align_corners: bool, points_grad: bool, per_channel: bool | None = None):
        super().__init__()
        self.align = align_corners
        self.points_grad = points_grad
        self.per_channel = per_channel  # thread mapping; None: per (point, channel chunk) on CUDA, per point on CPU

    def run(self, planes: torch.Tensor, points: torch.Tensor):
        dtype = planes.dtype
        s, v3 = scalar_type(dtype), vec_type(3, dtype)
        want_planes = planes.requires_grad
        want_points = self.points_grad and points.requires_grad
        wflat = self.input(planes, s, want_planes, flatten=True)
        wpoints = self.input(points, v3, want_points)
        n, r, c = points.shape[0], planes.shape[1], planes.shape[3]
        wout, out = self.output((n, c), s, dtype, planes.device, grad=True, zero=False)
        per_channel = planes.device.type == "cuda" if self.per_channel is None else self.per_channel
        K.launch_forward(wflat, wpoints, r, self.align, wout, per_channel)

        def adjoint():
            K.launch_adjoint(wflat, wpoints, r, self.align, wout.grad, wflat.grad if want_planes else None,
                             wpoints.grad if want_points else None, per_channel)

        self.record_adjoint(adjoint)
        return (out,)


def sample_triplane(
    planes: torch.Tensor, points: torch.Tensor, align_corners: bool = False, points_grad: bool = False
) -> torch.Tensor:
    """Sum of bilinear, zero-padded samples of three feature planes.

    Args:
        planes: ``(3, R, R, C)`` float32 or float64, channel-last, on cpu or cuda. Plane 0 is sampled at (x, y),
            plane 1 at (y, z), plane 2 at (x, z); the first coordinate of each pair indexes width (GET3D).
        points: ``(N, 3)``, same dtype and device, coordinates in [-1, 1] (outside reads zero padding).
        align_corners: ``grid_sample``'s convention: True puts -1/1 at the centres of the corner texels.
        points_grad: also differentiate w.r.t. ``points`` (when it requires grad). Off by default: most callers
            only need plane gradients, and the point gradient costs an extra pass over the channels.

    Returns:
        ``(N, C)`` features, same dtype and device. Gradients flow to ``planes`` (always) and ``points`` (if
        ``points_grad``).
    """
    check_tensor("planes", planes, shape=(3, "R", "R", "C"))
    if planes.shape[1] != planes.shape[2]:
        raise ValueError(f"planes must be square, (3, R, R, C), got {tuple(planes.shape)}")
    check_tensor("points", points, shape=("N", 3))
    device = check_same_device(planes=planes, points=points)
    check_same_dtype(planes=planes, points=points)
    if planes.shape[1] < 1 or planes.shape[3] < 1:
        raise ValueError(f"planes must have R >= 1 and C >= 1, got {tuple(planes.shape)}")
    if points.shape[0] == 0:
        return planes.new_zeros((0, planes.shape[3])) + 0 * planes.sum()
    (out,) = apply_program(_TriplaneProgram(bool(align_corners), bool(points_grad)), device, planes, points)
    return out


def sample_triplane_torch(planes: torch.Tensor, points: torch.Tensor, align_corners: bool = False) -> torch.Tensor:
    """Pure-torch reference of :func:`sample_triplane` (``grid_sample`` on the channel-first planes)."""
    pl = planes.permute(0, 3, 1, 2)  # (3, C, H, W)
    uv = torch.stack([points[:, [0, 1]], points[:, [1, 2]], points[:, [0, 2]]])  # (3, N, 2), (width, height)
    s = F.grid_sample(pl, uv[:, :, None, :], mode="bilinear", padding_mode="zeros", align_corners=align_corners)
    return s[..., 0].sum(0).t()  # (N, C)
