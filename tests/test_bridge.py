"""The tape bridge frees each op's tape and buffers once its outputs are gone (no autograd reference cycle)."""

import gc
import weakref

import torch

from tow3d_warp.ops import interpolate, rasterize, sample_triplane
from tow3d_warp.ops import _bridge


def _programs_alive(fn, n=5):
    refs = []
    real = _bridge.TapeFunction.apply

    def spy(program, device, *tensors):
        refs.append(weakref.ref(program))
        return real(program, device, *tensors)

    _bridge.TapeFunction.apply = spy
    try:
        for _ in range(n):
            fn()
    finally:
        _bridge.TapeFunction.apply = real
    gc.collect()
    return len(refs), sum(r() is not None for r in refs)


def test_programs_are_freed_with_and_without_backward():
    planes = torch.randn(3, 8, 8, 4, requires_grad=True)
    pts = torch.rand(50, 3) * 2 - 1

    def forward_only():  # grad enabled, output used detached (as motion supervision's reference features)
        sample_triplane(planes, pts).detach()

    def with_backward():
        sample_triplane(planes, pts).sum().backward()

    verts = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.5, 0.0]], requires_grad=True)
    faces = torch.tensor([[0, 1, 2]], dtype=torch.int32)
    mvp = torch.eye(4)[None]

    def raster_chain():
        frags = rasterize(verts, faces, mvp, 16)
        interpolate(verts * 2, faces, frags).sum().backward()

    for fn in (forward_only, with_backward, raster_chain):
        made, alive = _programs_alive(fn)
        assert made >= 5 and alive == 0, (fn.__name__, made, alive)


def test_skip_value_checks_skips_only_value_checks_and_resets():
    import pytest

    nan = torch.tensor([[0.0, float("nan"), 0.0]])
    with pytest.raises(ValueError, match="points contains NaN or Inf values"):
        _bridge.check_tensor("points", nan, shape=("N", 3))
    with pytest.raises(ValueError, match=r"idx holds indices in \[0, 7\], outside \[0, 5\)"):
        _bridge.check_index("idx", torch.tensor([0, 7]), 5)
    with _bridge.skip_value_checks():
        _bridge.check_tensor("points", nan, shape=("N", 3))  # values are not read back
        _bridge.check_index("idx", torch.tensor([0, 7]), 5)
        with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(1, 2\)"):
            _bridge.check_tensor("points", nan[:, :2], shape=("N", 3))  # shapes still are checked
    with pytest.raises(ValueError, match="points contains NaN or Inf values"):
        _bridge.check_tensor("points", nan, shape=("N", 3))  # and the checks are back after the block
    try:
        with _bridge.skip_value_checks():
            raise KeyError("x")
    except KeyError:
        pass
    with pytest.raises(ValueError, match="points contains NaN or Inf values"):
        _bridge.check_tensor("points", nan, shape=("N", 3))  # also after an exception inside
