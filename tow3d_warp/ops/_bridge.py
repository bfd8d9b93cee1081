"""The one torch <-> Warp bridge every op uses.

A :class:`TapeProgram` owns a ``wp.Tape``. Its ``forward`` wraps the torch inputs as Warp arrays (zero copy),
launches kernels under the tape (automatic adjoints) or records a hand-written adjoint with
``tape.record_func``, and returns torch views of its outputs. :class:`TapeFunction` hands the program to torch
autograd: at backward time every participating array gets a fresh gradient buffer (torch's incoming gradients
are copied into the outputs' buffers) and ``tape.backward()`` runs every adjoint, so repeated backward calls
(gradcheck, ``retain_graph``) need no ``tape.zero()``.

Pitfalls avoided (see shared/notes/warp.md): inputs are wrapped *detached* and their gradient buffers are this
module's (never ``x.grad``); torch's incoming gradient tensor is copied, never adopted by Warp; the tape lives
as long as autograd holds the program; nothing is recorded when no input requires grad.
"""

from __future__ import annotations

import contextvars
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
    if finite and t.dtype.is_floating_point and t.numel() and not _SKIP_VALUE_CHECKS.get() and not capturing(t) \
            and not _all_finite(t):
        raise ValueError(f"{name} contains NaN or Inf values")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name} is on device {t.device}; the Warp kernels run on cpu or cuda")
    return t


_SKIP_VALUE_CHECKS = contextvars.ContextVar("tow3d_skip_value_checks", default=False)


@contextmanager
def skip_value_checks():
    """Inside, the ops skip the input checks that read values back to the host (NaN/Inf, index ranges); shapes,
    dtypes and devices are still checked. For a caller whose inputs are its own results, with its own check on
    the outcome: the edit loop (its inputs were checked when the drag was set; every iteration checks that the
    losses and the latent are finite, and a NaN anywhere upstream reaches them). On a GPU each of those checks
    is a host synchronisation, dozens per iteration (docs/PERFORMANCE.md)."""
    token = _SKIP_VALUE_CHECKS.set(True)
    try:
        yield
    finally:
        _SKIP_VALUE_CHECKS.reset(token)


def capturing(t: torch.Tensor) -> bool:
    """Whether ``t`` is a CUDA tensor and torch's current stream is capturing a CUDA graph. The value checks that
    read a result back to the host (NaN, index ranges) are skipped then: a capture cannot synchronise, and a
    captured op is only ever replayed on buffers of the shapes it was captured with, whose values came from the
    same code that ran (checked) eagerly before the capture (``tow3d_warp.graphs``)."""
    return t.is_cuda and torch.cuda.is_current_stream_capturing()


def _all_finite(t: torch.Tensor) -> bool:
    """Exact, with a fast path: a finite sum (one reduction, no mask tensor) means every entry is finite."""
    with torch.no_grad():
        if bool(torch.isfinite(t.sum())):
            return True
        return bool(torch.isfinite(t).all())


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
    if t.numel() and not _SKIP_VALUE_CHECKS.get() and not capturing(t):
        lo, hi = (int(v) for v in torch.aminmax(t))
        if lo < 0 or hi >= upper:
            raise ValueError(f"{name} holds indices in [{lo}, {hi}], outside [0, {upper})")
    return t


# ----------------------------------------------------------------------------------------------------------------
# the tape bridge


def scalar_type(dtype: torch.dtype):
    return {torch.float32: wp.float32, torch.float64: wp.float64}[dtype]


_VEC = {(3, torch.float32): wp.vec3f, (4, torch.float32): wp.vec4f, (3, torch.float64): wp.vec3d,
        (4, torch.float64): wp.vec4d}
_MAT = {(3, torch.float32): wp.mat33f, (4, torch.float32): wp.mat44f, (3, torch.float64): wp.mat33d,
        (4, torch.float64): wp.mat44d}


def vec_type(n: int, dtype: torch.dtype):
    """Warp's own vector class (an equal but distinct class makes every launch take a slow type comparison)."""
    return _VEC.get((n, dtype)) or wp.types.vector(n, scalar_type(dtype))


def mat_type(n: int, dtype: torch.dtype):
    return _MAT.get((n, dtype)) or wp.types.matrix((n, n), scalar_type(dtype))


@contextmanager
def on_device(device: torch.device):
    """Run Warp launches on ``device`` and, on CUDA, on torch's current stream."""
    _warp.init()
    wdev = _warp.warp_device(device)
    with wp.ScopedDevice(wdev):
        if device.type == "cuda":
            # Warp's launches go on torch's current stream. Entering waits on Warp's own current stream (on which
            # this package enqueues nothing, but a caller might); not while torch captures a graph, where a wait
            # on a stream outside the capture is an error.
            stream = torch.cuda.current_stream(device)
            with wp.ScopedStream(wp.stream_from_torch(stream), sync_enter=not torch.cuda.is_current_stream_capturing()):
                yield wdev
        else:
            yield wdev


class TapeProgram:
    """One forward evaluation of an op, with the tape that differentiates it.

    Subclasses implement :meth:`run`, which wraps each tensor argument once, in order, with :meth:`input`,
    allocates results with :meth:`output` (and intermediates with :meth:`scratch`), and launches kernels inside
    ``with self.recording():`` (automatic adjoints) or records hand-written adjoints with :meth:`record_adjoint`.

    Gradient buffers are allocated only when backward runs, fresh each time (so repeated backward calls need no
    ``tape.zero()``), and nothing is recorded when no input requires grad.
    """

    def __init__(self):
        self.tape = wp.Tape()
        self.grad_enabled = True
        self._inputs: list[tuple[wp.array, torch.Tensor, torch.Size] | None] = []  # per tensor argument
        self._outputs: list[tuple[wp.array, torch.Tensor] | None] = []  # per returned tensor
        self._scratch: list[tuple[wp.array, torch.Tensor]] = []

    # wrapping ---------------------------------------------------------------------------------------------------
    def input(self, t: torch.Tensor | None, dtype, grad: bool, flatten: bool = False) -> wp.array | None:
        """Wrap a torch input (detached, zero copy); ``grad`` asks for its gradient; ``flatten`` wraps it as 1-D
        (its gradient still comes back in the input's shape)."""
        if t is None:
            self._inputs.append(None)
            return None
        t = t.detach()
        if not t.is_contiguous():
            t = t.contiguous()
        shape = t.shape
        if flatten:
            t = t.reshape(-1)
        a = wp.from_torch(t, dtype=dtype, requires_grad=False)
        self._inputs.append((a, t, shape) if grad and self.grad_enabled else None)
        return a

    def output(self, shape, dtype, torch_dtype: torch.dtype, device: torch.device, grad: bool, zero: bool = True):
        """Allocate a result; returns (warp array, torch view). ``zero=False`` when the kernel writes every entry."""
        t = (torch.zeros if zero else torch.empty)(shape, dtype=torch_dtype, device=device)
        a = wp.from_torch(t, dtype=dtype, requires_grad=False)
        self._outputs.append((a, t) if grad and self.grad_enabled else None)
        return a, t

    def scratch(self, shape, dtype, torch_dtype: torch.dtype, device: torch.device, zero: bool = True):
        """An intermediate between two recorded launches; it gets a gradient buffer in backward."""
        t = (torch.zeros if zero else torch.empty)(shape, dtype=torch_dtype, device=device)
        a = wp.from_torch(t, dtype=dtype, requires_grad=False)
        if self.grad_enabled:
            self._scratch.append((a, t))
        return a

    @contextmanager
    def recording(self):
        """Record the launches inside on the tape (a no-op when no gradient is wanted)."""
        if self.grad_enabled:
            with self.tape:
                yield
        else:
            yield

    def record_adjoint(self, fn, *arrays) -> None:
        """Record a hand-written adjoint; it reads, at backward time, the ``.grad`` buffers of the arrays it closes
        over (``arrays`` may name them for the reader; buffers are managed by this class either way)."""
        if self.grad_enabled:
            self.tape.record_func(backward=fn, arrays=[])

    # autograd ---------------------------------------------------------------------------------------------------
    def run(self, *tensors):  # pragma: no cover - abstract
        raise NotImplementedError

    def backward(self, grads: Sequence[torch.Tensor | None], device: torch.device) -> list[torch.Tensor | None]:
        with on_device(device):
            any_grad = False
            for slot, g in zip(self._outputs, grads):
                if slot is None:
                    continue
                a, t = slot
                # a private copy: Warp must never write into torch's incoming gradient
                buf = torch.zeros_like(t) if g is None else g.to(t.dtype).contiguous().clone()
                any_grad = any_grad or g is not None
                a.grad = wp.from_torch(buf, dtype=a.dtype)
            in_grads: list[torch.Tensor | None] = []
            for slot in self._inputs:
                if slot is None:
                    in_grads.append(None)
                    continue
                a, t, shape = slot
                g = torch.zeros_like(t)
                a.grad = wp.from_torch(g, dtype=a.dtype)
                in_grads.append(g.reshape(shape))
            for a, t in self._scratch:
                a.grad = wp.from_torch(torch.zeros_like(t), dtype=a.dtype)
            if any_grad:
                self.tape.backward()
        return in_grads


class TapeFunction(torch.autograd.Function):
    """torch autograd face of a :class:`TapeProgram`. Use :func:`apply_program`."""

    @staticmethod
    def forward(ctx, program: TapeProgram, device: torch.device, *tensors):
        with on_device(device):
            outputs = program.run(*tensors)
        ctx.program = program
        ctx.device = device
        # Return aliases, not the tensors the program keeps for backward: autograd attaches this node to what is
        # returned, and a node -> ctx -> program -> output -> node cycle is never freed (it runs through C++).
        outputs = tuple(o.detach() if isinstance(o, torch.Tensor) else o for o in outputs)
        nondiff = [o for o, slot in zip(outputs, program._outputs) if slot is None]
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
    # decided here: inside autograd.Function.forward grad mode is always off
    program.grad_enabled = torch.is_grad_enabled() and any(
        isinstance(t, torch.Tensor) and t.requires_grad for t in tensors)
    return TapeFunction.apply(program, device, *tensors)


def ceil_div(a: int, b: int) -> int:
    return int(math.ceil(a / b))
