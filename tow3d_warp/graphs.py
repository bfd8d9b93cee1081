"""CUDA-graph replay of the edit loop's fixed-shape, gradient-free steps.

On an H100 an edit iteration is bound by launch overhead and host synchronisations, not arithmetic
(docs/PERFORMANCE.md): the handle tracking, for instance, is three lattice searches and two Newton steps, a few
dozen small torch and Warp launches and their Python bookkeeping, for a few microseconds of GPU work each. Their
shapes are fixed for a whole drag (the number of handles, of structure points, the lattice sizes), so one CUDA
graph can record a call once and replay it each iteration with one launch.

:class:`CapturedCall` wraps ``fn(*tensors) -> tensor | tuple of tensors`` with that. Warp kernels take part: the
ops launch on torch's current stream (``ops._bridge.on_device``), so torch's capture records them too, and their
host-side value checks (NaN, index ranges) are skipped while capturing (``ops._bridge.capturing``) - they ran on
the eager call before the capture. Anything that is not CUDA, or any call whose capture fails or whose replay
disagrees with the eager function, runs eagerly; the first call of each signature is always eager (and is the
reference the capture is checked against).

Rules for ``fn``: the same kernels for every input of one signature (no host-dependent branches on values, no
``.item()``, no boolean-mask indexing), no new CUDA tensors from host data (build constants before the first
call and close over them), and the result a function of the arguments alone. Gradients do not flow through a
replay (``fn``'s result is detached); autograd *inside* ``fn`` (``torch.autograd.grad`` in a Newton step) is
recorded like any other launch.

:class:`GraphedModule` is the differentiable counterpart for a frozen ``nn.Module`` of one tensor argument (the
semantic loss's image encoder): forward and backward replayed through ``torch.cuda.make_graphed_callables``, as
``generator.graphs.GraphedSynthesis`` does for the tri-plane synthesis.
"""

from __future__ import annotations

import copy
import warnings
import weakref
from collections.abc import Callable

import torch

__all__ = ["CapturedCall", "GraphedModule", "graph_differentiable", "graphed_module", "relative_difference"]


def relative_difference(got: torch.Tensor, want: torch.Tensor) -> float:
    """max |got - want| relative to the larger of 1 and max |want| (0 for empty tensors): the graph checks' measure."""
    if not want.numel():
        return 0.0
    return float((got.double() - want.double()).abs().max()) / max(1.0, float(want.abs().max()))


def graph_differentiable(eager: Callable, to_graph: torch.nn.Module, sample: tuple, probe: tuple, *,
                         generator: torch.Generator):
    """``torch.cuda.make_graphed_callables(to_graph, sample)`` and its difference from ``eager`` on ``probe``.

    ``eager`` and ``to_graph`` compute the same function (``to_graph`` must be a module of its own: the capture
    replaces its forward). The first input is differentiated; the difference is the larger of the outputs' and of
    the gradients of a random projection of the output (:func:`relative_difference`). Returns (graphed callable,
    difference). The probe should differ from the capture sample, so that a graph that froze its inputs fails."""
    eager_in = [t.detach().clone().requires_grad_(i == 0) for i, t in enumerate(probe)]
    out_e = eager(*eager_in)
    proj = torch.randn(out_e.shape, generator=generator, device=out_e.device, dtype=out_e.dtype)
    (grad_e,) = torch.autograd.grad((out_e * proj).sum(), eager_in[0])
    out_e, grad_e = out_e.detach(), grad_e.detach()
    with torch.cuda.stream(torch.cuda.current_stream(sample[0].device)):  # restored on a failed capture too
        fn = torch.cuda.make_graphed_callables(to_graph, tuple(sample))
    graph_in = [t.detach().clone().requires_grad_(i == 0) for i, t in enumerate(probe)]
    out_g = fn(*graph_in)
    (grad_g,) = torch.autograd.grad((out_g * proj).sum(), graph_in[0])
    # clones: the graph's static buffers are overwritten by the next replay
    err = max(relative_difference(out_g.detach().clone(), out_e), relative_difference(grad_g.detach().clone(), grad_e))
    return fn, err


def record_check(owner, key, err: float, what: str) -> None:
    """Store a capture's measured difference in ``owner.check_errors``; raise if it exceeds ``owner.check_tol``."""
    owner.check_errors[key] = err
    if not err <= owner.check_tol:
        raise RuntimeError(f"graph replay differs from the eager {what} by {err:.3g}")


def drop_graph(owner, key, exc: Exception, name: str) -> None:
    """Mark ``key`` eager in ``owner.disabled`` for ``exc`` (a failed capture or check), with a warning, and leave
    torch's CUDA random generators usable again (:func:`reset_capture_state`)."""
    owner.disabled[key] = f"{type(exc).__name__}: {exc}"
    reset_capture_state()
    warnings.warn(f"CUDA graph of {name} disabled for {key}: {owner.disabled[key]}; running it eagerly",
                  RuntimeWarning, stacklevel=4)


def reset_capture_state() -> None:
    """After a capture that failed part-way: one empty capture on the current device.

    A capture that raises between its begin and its end leaves the device's default CUDA generator in capture
    mode, and every later ``torch.rand`` on that device fails with "Offset increment outside graph capture
    encountered unexpectedly" (seen on an H100 and an H200, torch 2.11: a failed capture's fallback ran, then
    the next random tensor raised). An empty capture begins and ends capture mode cleanly, which clears it
    (measured there: the same ``torch.rand`` succeeds after it). Errors are ignored: a device whose capture
    cannot begin has no capture state to clear."""
    if not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "the CUDA graph is empty"
            with torch.cuda.graph(torch.cuda.CUDAGraph()):
                pass
    except Exception:  # noqa: BLE001 - best effort; the caller is already on its eager fallback
        pass


def _replay(graph, static_in, inputs) -> None:
    """Copy ``inputs`` into the graph's static inputs (outside autograd) and replay it."""
    with torch.no_grad():
        for s, a in zip(static_in, inputs):
            s.copy_(a)
    graph.replay()


def _as_tuple(out):
    return (out,) if isinstance(out, torch.Tensor) else tuple(out)


class CapturedCall:
    """``fn(*args)`` replayed from a CUDA graph per signature (shapes, dtypes, device of the arguments).

    Args:
        fn: the function (see the module's rules).
        name: for warnings.
        enabled: False makes every call eager.
        check_tol: largest accepted difference between replay and eager results, relative to the larger of 1
            and the eager result's largest magnitude, on the capture's inputs and on a probe (the inputs with a
            small perturbation, so that a graph that froze its inputs is caught).
        probe: ``probe(args) -> args`` for that check (default: every floating-point argument plus 1e-4 of its
            largest magnitude times unit Gaussian noise).

    ``stats`` counts replays, eager calls and captures; ``check_errors`` the measured difference per signature;
    ``disabled`` why a signature runs eagerly. Results are fresh tensors (clones of the graph's static outputs).
    """

    def __init__(self, fn: Callable, name: str, *, enabled: bool = True, check_tol: float = 1e-5,
                 probe: Callable | None = None):
        self.fn = fn
        self.name = name
        self.enabled = bool(enabled)
        self.check_tol = float(check_tol)
        self.probe = probe
        self._graphs: dict[tuple, tuple] = {}
        self.disabled: dict[tuple, str] = {}
        self.check_errors: dict[tuple, float] = {}
        self.stats = {"replayed": 0, "eager": 0, "captures": 0}

    @staticmethod
    def _key(args) -> tuple | None:
        if not args or not all(isinstance(a, torch.Tensor) for a in args):
            return None
        if not all(a.is_cuda for a in args) or torch.cuda.is_current_stream_capturing():
            return None
        return tuple((tuple(a.shape), a.dtype, str(a.device)) for a in args)

    def _eager(self, args):
        self.stats["eager"] += 1
        with torch.no_grad():
            return self.fn(*args)

    def __call__(self, *args):
        key = self._key(args) if self.enabled else None
        if key is None or key in self.disabled:
            return self._eager(args)
        entry = self._graphs.get(key)
        if entry is None:
            return self._capture(key, args)
        graph, static_in, static_out, single = entry
        _replay(graph, static_in, args)
        self.stats["replayed"] += 1
        out = tuple(o.clone() for o in static_out)
        return out[0] if single else out

    def _default_probe(self, args):
        gen = torch.Generator(device=args[0].device).manual_seed(0)
        out = []
        for a in args:
            if a.dtype.is_floating_point and a.numel():
                scale = 1e-4 * float(a.abs().max().clamp_min(1e-12))
                a = a + scale * torch.randn(a.shape, generator=gen, device=a.device, dtype=a.dtype)
            out.append(a)
        return tuple(out)

    def _capture(self, key, args):
        result = self._eager(args)  # this call's answer and the reference; also loads every kernel
        try:
            single = isinstance(result, torch.Tensor)
            ref = tuple(r.detach().clone() for r in _as_tuple(result))
            probe_args = tuple((self.probe or self._default_probe)(tuple(a.detach() for a in args)))
            with torch.no_grad():
                ref_probe = tuple(r.detach().clone() for r in _as_tuple(self.fn(*probe_args)))
            static_in = tuple(a.detach().clone() for a in args)
            side = torch.cuda.Stream(device=args[0].device)
            side.wait_stream(torch.cuda.current_stream(args[0].device))
            with torch.cuda.stream(side), torch.no_grad():  # warm-up on a side stream, as torch's docs ask
                for _ in range(2):
                    self.fn(*static_in)
            torch.cuda.current_stream(args[0].device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            # the stream context (exited last) puts the current stream back even when a failed capture's capture_end()
            # raises inside torch.cuda.graph's exit, before that exit restores the stream itself
            with torch.cuda.stream(torch.cuda.current_stream(args[0].device)), torch.cuda.graph(graph), \
                    torch.no_grad():
                static_out = _as_tuple(self.fn(*static_in))
            self.stats["captures"] += 1
            err = 0.0
            for inputs, want in ((args, ref), (probe_args, ref_probe)):
                _replay(graph, static_in, inputs)
                if len(static_out) != len(want):
                    raise RuntimeError(f"the replay returned {len(static_out)} tensors, the eager call {len(want)}")
                for o, w in zip(static_out, want):
                    if o.shape != w.shape:
                        raise RuntimeError(f"replay shape {tuple(o.shape)} != eager {tuple(w.shape)}")
                    err = max(err, relative_difference(o, w))
            record_check(self, key, err, "call")
        except Exception as exc:  # noqa: BLE001 - any capture failure falls back to the eager path
            drop_graph(self, key, exc, self.name)
            return result
        self._graphs[key] = (graph, static_in, static_out, single)
        return result


class GraphedModule:
    """``module(x)`` with its forward and backward replayed from CUDA graphs, for calls where ``x`` requires a
    gradient (on CUDA, grad mode on); every other call runs ``module`` itself.

    The module's parameters must not require gradients (only ``x`` gets one). The capture uses a deep copy (
    ``make_graphed_callables`` replaces the forward of the module it is given); each signature's first capture is
    checked against ``module`` on a probe input, in value and in the gradient of a random projection, relative to
    the larger of 1 and their largest magnitude (``check_tol``); a failure or a difference makes that signature
    eager, with a warning. The result is a clone of the graph's static output; as with any graphed callable, run
    the backward of one call before the next call of the same signature (the edit loop does).
    """

    def __init__(self, module: torch.nn.Module, name: str, *, enabled: bool = True, check_tol: float = 1e-3):
        self._module = weakref.ref(module)  # weak: graphed_module's cache must not keep the module alive
        self.name = name
        self.enabled = bool(enabled)
        self.check_tol = float(check_tol)
        self._graphs: dict[tuple, Callable] = {}
        self.disabled: dict[tuple, str] = {}
        self.check_errors: dict[tuple, float] = {}
        self.stats = {"graphed": 0, "eager": 0, "captures": 0}

    @property
    def module(self) -> torch.nn.Module:
        m = self._module()
        if m is None:
            raise RuntimeError(f"the module of {self.name} no longer exists")
        return m

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        key = None
        if (self.enabled and isinstance(x, torch.Tensor) and x.is_cuda and torch.is_grad_enabled() and x.requires_grad
                and not any(p.requires_grad for p in self.module.parameters())):
            key = (tuple(x.shape), x.dtype, str(x.device))
        if key is None or key in self.disabled:
            self.stats["eager"] += 1
            return self.module(x)
        fn = self._graphs.get(key) or self._capture(key, x)
        if fn is None:
            self.stats["eager"] += 1
            return self.module(x)
        self.stats["graphed"] += 1
        return fn(x).clone()

    def _capture(self, key, x: torch.Tensor):
        try:
            gen = torch.Generator(device=x.device).manual_seed(0)
            probe = x.detach() + 0.01 * float(x.detach().abs().max().clamp_min(1e-6)) * torch.randn(
                x.shape, generator=gen, device=x.device, dtype=x.dtype)
            fn, err = graph_differentiable(self.module, copy.deepcopy(self.module),
                                           (x.detach().clone().requires_grad_(True),), (probe,), generator=gen)
            self.stats["captures"] += 1
            record_check(self, key, err, "module")
        except Exception as exc:  # noqa: BLE001 - any capture failure falls back to the eager path
            drop_graph(self, key, exc, self.name)
            return None
        self._graphs[key] = fn
        return fn


_GRAPHED_MODULES: weakref.WeakKeyDictionary[torch.nn.Module, GraphedModule] = weakref.WeakKeyDictionary()


def graphed_module(module: torch.nn.Module, name: str) -> GraphedModule:
    """The one :class:`GraphedModule` of ``module`` (shared by every caller, so a module used by many edit
    sessions, as the evaluation's encoder is, is captured once per input signature)."""
    g = _GRAPHED_MODULES.get(module)
    if g is None:
        g = _GRAPHED_MODULES[module] = GraphedModule(module, name)
    return g
