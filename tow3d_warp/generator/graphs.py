"""CUDA-graph replay of the tri-plane synthesis network for the edit loop.

An edit iteration runs the tri-plane synthesis (a StyleGAN2-style stack of modulated convolutions at a batch of
one) two or three times forward and backward. On an H100 these small kernels are bound by launch overhead: each
forward costs ~8 ms of which the arithmetic is a small part (docs/PERFORMANCE.md). A CUDA graph records the
launches once and replays them with one call; ``torch.cuda.make_graphed_callables`` does that for the forward
and the backward together, so the latent still gets its gradient through ordinary autograd.

:class:`GraphedSynthesis` wraps a generator's ``synthesize`` with that, on CUDA only and only for calls that
need a gradient with respect to ``ws_geo`` (the edit's optimised latent). Anything else (CPU, no gradient,
another batch size) goes to the eager ``generator.synthesize``, which remains the reference: the first capture
of each signature is checked against it in value and in the gradient of a random projection, and a capture that
fails or disagrees is dropped with a warning, after which the eager path is used for that signature.

Replay semantics (why this is safe in the edit loop): a graph's outputs live in static buffers that the next
replay overwrites, and its backward reads the activations of the latest forward. The wrapper returns *clones* of
the outputs (a 3 MB copy), so values held across calls stay valid; callers must still run the backward of one
forward before the next forward of the same signature, which the edit loop does (drag step: forward, backward;
shove step: forward, backward; next iteration's planes: forward, used by the next drag step's backward).
"""

from __future__ import annotations

import torch

from ..graphs import drop_graph, graph_differentiable, record_check

__all__ = ["GraphedSynthesis"]


class _Synth(torch.nn.Module):
    """ws -> channel-first tri-plane image; a module so that make_graphed_callables sees the parameters."""

    def __init__(self, generator, with_tex: bool):
        super().__init__()
        self.net = generator._g.tri_plane_synthesis
        self.n_geo = generator.config.num_ws_geo_triplane
        self.n_tex = generator.config.num_ws_tex_triplane
        self.with_tex = with_tex

    def forward(self, ws_geo, ws_tex=None):
        return self.net(ws_geo[:, :self.n_geo], ws_tex[:, :self.n_tex] if self.with_tex else None)


class GraphedSynthesis:
    """``synth(ws_geo, ws_tex) -> TriPlanes`` as ``generator.synthesize``, replayed from CUDA graphs where it can.

    Args:
        generator: the GET3DGenerator (its parameters must not require gradients: the graphs compute the
            gradient with respect to ``ws_geo`` only).
        enabled: False makes every call eager.
        check_tol: largest accepted difference between graph and eager outputs (and gradients) at capture, on
            a probe input other than the capture sample, relative to their largest magnitude (at least 1; the
            default models' tri-plane values are at most ~1.6). Float rounding differs between the two (other
            convolution algorithms, TF32): a first version of this check, which by mistake compared two replays
            of the graph, already saw 1e-4 to 3e-4 between replays on an H100.

    ``stats`` counts graphed and eager calls and captures; ``check_errors`` holds each capture's measured
    difference; ``disabled`` maps a signature to the reason its graph was dropped. The graphs' gradient buffers
    are static too: ``param.grad`` may alias one until the next backward, which the edit loop's step-then-
    ``zero_grad(set_to_none=True)`` order makes safe.
    """

    def __init__(self, generator, *, enabled: bool = True, check_tol: float = 1e-3):
        self.generator = generator
        self.enabled = bool(enabled)
        self.check_tol = float(check_tol)
        self._graphs: dict[tuple, object] = {}
        self.disabled: dict[tuple, str] = {}
        self.check_errors: dict[tuple, float] = {}  # relative graph-vs-eager difference measured at each capture
        self.stats = {"graphed": 0, "eager": 0, "captures": 0}

    def _key(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None):
        if not self.enabled or not ws_geo.is_cuda or not torch.is_grad_enabled():
            return None
        if not ws_geo.requires_grad or (ws_tex is not None and ws_tex.requires_grad):
            return None
        if ws_tex is not None and (ws_tex.device != ws_geo.device or ws_tex.shape[0] != ws_geo.shape[0]):
            return None
        if any(p.requires_grad for p in self.generator._g.tri_plane_synthesis.parameters()):
            return None
        key = (str(ws_geo.device), tuple(ws_geo.shape), None if ws_tex is None else tuple(ws_tex.shape),
               ws_geo.dtype)
        return None if key in self.disabled else key

    def __call__(self, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None):
        key = self._key(ws_geo, ws_tex)
        if key is None:
            self.stats["eager"] += 1
            return self.generator.synthesize(ws_geo, ws_tex)
        fn = self._graphs.get(key)
        if fn is None:
            fn = self._capture(key, ws_geo, ws_tex)
            if fn is None:
                self.stats["eager"] += 1
                return self.generator.synthesize(ws_geo, ws_tex)
        self.stats["graphed"] += 1
        args = (ws_geo,) if ws_tex is None else (ws_geo, ws_tex.detach())
        img = fn(*args).clone()
        return self._split(img)

    def _split(self, img: torch.Tensor):
        from .network import TriPlanes, split_planes

        planes = split_planes(img, self.generator.config.plane_channels)
        return TriPlanes(planes[0], planes[1] if planes.shape[0] > 1 else None)

    def _capture(self, key, ws_geo: torch.Tensor, ws_tex: torch.Tensor | None):
        with_tex = ws_tex is not None
        sample = [ws_geo.detach().clone().requires_grad_(True)]
        if with_tex:
            sample.append(ws_tex.detach().clone())
        try:
            # the reference: a module of its own (make_graphed_callables replaces the forward of the module it is
            # given, so calling that one afterwards would replay the graph), on a probe input that differs from
            # the capture sample (a graph that froze its inputs would pass a check on the sample itself)
            gen = torch.Generator(device=ws_geo.device).manual_seed(0)
            probe = [sample[0].detach() + 0.01 * torch.randn(sample[0].shape, generator=gen, device=ws_geo.device,
                                                             dtype=ws_geo.dtype)] + sample[1:]
            fn, err = graph_differentiable(_Synth(self.generator, with_tex), _Synth(self.generator, with_tex),
                                           tuple(sample), tuple(probe), generator=gen)
            self.stats["captures"] += 1
            record_check(self, key, err, "synthesis")
        except Exception as exc:  # noqa: BLE001 - any capture failure falls back to the eager path
            drop_graph(self, key, exc, "the tri-plane synthesis")
            return None
        self._graphs[key] = fn
        return fn
