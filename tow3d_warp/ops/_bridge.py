"""The one torch <-> Warp bridge every op uses.

A :class:`TapeProgram` owns a ``wp.Tape``. Its ``forward`` wraps the torch inputs as Warp arrays (zero copy),
launches kernels under the tape (automatic adjoints) or records a hand-written adjoint with
``tape.record_func``, and returns torch views of its outputs. :class:`TapeFunction` hands the program to torch
autograd: torch's incoming gradients are copied into the output grad buffers, ``tape.backward()`` runs every
adjoint, and the input gradients are cloned before ``tape.zero()`` so they survive repeated backward calls
(gradcheck, ``retain_graph``).

Pitfalls avoided (see shared/notes/warp.md): inputs are wrapped *detached* with grad buffers this module
allocates (never ``x.grad``), outputs get their own grad buffers (so torch's gradient tensor is never adopted
and zeroed), and the tape is kept for as long as autograd holds the program.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Sequence

import torch
import warp as wp

from .. import _warp

FLOAT_DTYPES = (torch.float32, torch.float64)


# ----------------------------------------------------------------------------------------------------------------
# input validation (ValueError / TypeError with the argument's name; never assert)


def check_tensor(
    name: str,
    t,
    *,
    shape: Sequence[int | None | str] | None = None,
    dtypes: Sequence[torch.dtype] = FLOAT_DTYPES,
    finite: bool = True,
) -> torch.Tensor:
    """Check one tensor argument. ``shape`` entries: an int (exact), None (any), or a name (any, for messages)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in dtypes:
        allowed = ", ".join(str(d).replace("torch.", "") for d in dtypes)
        raise TypeError(f"{name} must have dtype {allowed}, got {str(t.dtype).replace('torch.', '')}")
    if shape is not None:
        want = "(" + ", ".join(str(s) if s is not None else "*" for s in shape) + ")"
        if t.dim() != len(shape) or any(isinstance(s, int) and t.shape[i] != s for i, s in enumerate(shape)):
            raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    if finite and t.dtype.is_floating_point and t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or Inf values")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} is on device {t.device}; the Warp kernels run on cpu or cuda")
    return t


def check_same_device(**tensors: torch.Tensor) -> torch.device:
    devices = {k: v.device for k, v in tensors.items() if v is not None}
    first = next(iter(devices.values()))
    for k, d in devices.items():
        if d != first:
            listing = ", ".join(f"{n} on {dv}" for n, dv in devices.items())
            raise ValueError(f"all inputs must be on one device, got {listing}")
    return first


def check_same_dtype(**tensors: torch.Tensor) -> torch.dtype:
    dtypes = {k: v.dtype for k, v in tensors.items() if v is not None}
    first = next(iter(dtypes.values()))
    if any(d != first for d in dtypes.values()):
        listing = ", ".join(f"{n} is {str(dv).replace('torch.', '')}" for n, dv in dtypes.items())
        raise TypeError(f"floating-point inputs must share one dtype, got {listing}")
    return first


def check_index(name: str, t, upper: int, *, shape=None) -> torch.Tensor:
    """An integer index tensor whose values lie in [0, upper)."""
    check_tensor(name, t, shape=shape, dtypes=(torch.int32, torch.int64), finite=False)
    if t.numel():
        lo, hi = int(t.min()), int(t.max())
        if lo < 0 or hi >= upper:
            raise ValueError(f"{name} holds indices in [{lo}, {hi}], outside [0, {upper})")
    return t


# ----------------------------------------------------------------------------------------------------------------
# the tape bridge


def scalar_type(dtype: torch.dtype):
    return {torch.float32: wp.float32, torch.float64: wp.float64}[dtype]


def vec_type(n: int, dtype: torch.dtype):
    return wp.types.vector(n, scalar_type(dtype))


def mat_type(n: int, dtype: torch.dtype):
    return wp.types.matrix((n, n), scalar_type(dtype))


@contextmanager
def on_device(device: torch.device):
    """Run Warp launches on ``device`` and, on CUDA, on torch's current stream."""
    _warp.init()
    wdev = _warp.warp_device(device)
    with wp.ScopedDevice(wdev):
        if device.type == "cuda":
            with wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(device))):
                yield wdev
        else:
            yield wdev


class TapeProgram:
    """One forward evaluation of an op, with the tape that differentiates it.

    Subclasses implement :meth:`run`, which calls :meth:`input` / :meth:`output` and launches kernels inside
    ``with self.tape:`` (or records hand-written adjoints with ``self.tape.record_func``).
    """

    def __init__(self):
        self.tape = wp.Tape()
        self._inputs: list[tuple[torch.Tensor | None]] = []  # grad buffer per tensor input (None: no grad)
        self._outputs: list[torch.Tensor | None] = []  # grad buffer per differentiable output

    # wrapping ---------------------------------------------------------------------------------------------------
    def input(self, t: torch.Tensor, dtype, grad: bool) -> wp.array:
        """Wrap a torch input (detached, zero copy). With ``grad`` a grad buffer is allocated and returned later."""
        t = t.detach()
        if not t.is_contiguous():
            t = t.contiguous()
        g = torch.zeros_like(t) if grad else None
        self._inputs.append(g)
        if g is None:
            return wp.from_torch(t, dtype=dtype, requires_grad=False)
        return wp.from_torch(t, dtype=dtype, grad=wp.from_torch(g, dtype=dtype))

    def output(self, shape, dtype, torch_dtype: torch.dtype, device: torch.device, grad: bool):
        """Allocate an output; returns (warp array, torch view). Differentiable outputs get their own grad."""
        t = torch.zeros(shape, dtype=torch_dtype, device=device)
        if not grad:
            self._outputs.append(None)
            return wp.from_torch(t, dtype=dtype, requires_grad=False), t
        g = torch.zeros_like(t)
        self._outputs.append(g)
        return wp.from_torch(t, dtype=dtype, grad=wp.from_torch(g, dtype=dtype)), t

    def record_adjoint(self, fn, *arrays: wp.array) -> None:
        """Record a hand-written adjoint on the tape; arrays without a grad buffer are simply not tracked."""
        self.tape.record_func(backward=fn, arrays=[a for a in arrays if a is not None and a.grad is not None])

    # autograd ---------------------------------------------------------------------------------------------------
    def run(self, *tensors):  # pragma: no cover - abstract
        raise NotImplementedError

    def backward(self, grads: Sequence[torch.Tensor | None], device: torch.device) -> list[torch.Tensor | None]:
        with on_device(device):
            any_grad = False
            for buf, g in zip(self._outputs, grads):
                if buf is not None and g is not None:
                    buf.copy_(g)
                    any_grad = True
            if any_grad:
                self.tape.backward()
            out = [None if g is None else g.clone() for g in self._inputs]
            self.tape.zero()
            for buf in self._outputs:
                if buf is not None:
                    buf.zero_()
        return out


class TapeFunction(torch.autograd.Function):
    """torch autograd face of a :class:`TapeProgram`. Use :func:`apply_program`."""

    @staticmethod
    def forward(ctx, program: TapeProgram, device: torch.device, *tensors):
        with on_device(device):
            outputs = program.run(*tensors)
        ctx.program = program
        ctx.device = device
        nondiff = [o for o, buf in zip(outputs, program._outputs) if buf is None]
        if nondiff:
            ctx.mark_non_differentiable(*nondiff)
        return tuple(outputs)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        in_grads = ctx.program.backward(grads, ctx.device)
        return (None, None, *in_grads)


def apply_program(program: TapeProgram, device: torch.device, *tensors) -> tuple[torch.Tensor, ...]:
    """Evaluate ``program`` on ``tensors`` (each may require grad) and return its outputs as torch tensors."""
    return TapeFunction.apply(program, device, *tensors)


def ceil_div(a: int, b: int) -> int:
    return int(math.ceil(a / b))
