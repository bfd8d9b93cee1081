"""Narrow-band re-evaluation of the tet-grid SDF for a latent that changes a little at a time (an edit).

Marching tets reads the SDF and deformation only at the vertices of tets the surface crosses. During an edit the
latent moves by one optimiser step per iteration and the surface by a fraction of a grid cell, so most of the
grid's 275k MLP evaluations repeat values whose *sign* cannot have changed. :class:`NarrowBandGrid` keeps the
last grid and re-evaluates only a band around the last surface: the vertices whose 3^3 lattice neighbourhood has
mixed signs (a superset of the crossed tets' vertices), dilated by ``rings`` lattice cells.

The result is the full evaluation's, exactly, whenever no vertex outside the band changed sign. That is checked
where it can be: if any vertex of the band's outermost shell changed sign, the surface may have left the band and
the whole grid is evaluated instead. A sign change far from the surface with none on the shell (a new blob
appearing from nothing) is not seen until the next full evaluation, which happens every ``refresh`` calls, and
callers that need the exact mesh (an edit's last state) ask for ``full=True``.

The band is computed on the tet grid's vertex lattice, so it needs the layout of ``ops.tet_grid`` (vertex
``(i, j, k)`` at row ``(i n + j) n + k``, tets joining lattice neighbours); for any other grid every call is a
full evaluation. The reference is ``GET3DGenerator.grid_sdf_deformation`` (tests compare the two).
"""

from __future__ import annotations

import math

import torch

__all__ = ["NarrowBandGrid"]


def _lattice_size(verts: torch.Tensor, tets: torch.Tensor | None) -> int | None:
    """n if the grid is ``ops.tet_grid(n - 1)``'s layout: an n^3 vertex lattice in its order (any axis-aligned
    placement) and exactly its tets (cell-major, 6 per cell, each holding its cell's lowest corner)."""
    nv = verts.shape[0]
    n = round(nv ** (1.0 / 3.0))
    if n < 3 or n ** 3 != nv or tets is None or tets.shape[0] != 6 * (n - 1) ** 3:
        return None
    v = verts.reshape(n, n, n, 3)
    for axis in range(3):
        d = v.diff(dim=axis)
        others = [a for a in range(3) if a != axis]
        if not bool((d[..., axis] > 0).all()) or float(d[..., others].abs().max()) > 1e-6 * float(
                d[..., axis].abs().max()):
            return None
    from ..ops.dmtet import tet_grid

    if not torch.equal(tets.cpu(), tet_grid(n - 1)[1]):
        return None
    return n


class NarrowBandGrid:
    """Grid SDF/deformation of a slowly changing latent, re-evaluated near the last surface.

    Args:
        generator: the GET3DGenerator (its tet grid is used).
        rings: lattice cells of dilation around the mixed-sign vertices (>= 1; the surface may move up to about
            ``rings - 1`` cells between calls without a full evaluation).
        refresh: a full evaluation at least every this many calls (>= 1).

    ``__call__(ws_geo, planes_geo, full=False)`` -> (sdf (Nv,), deformation (Nv, 3), empty: bool), no gradients.
    ``stats`` counts full and banded evaluations and the band size of the last one.
    """

    def __init__(self, generator, *, rings: int = 3, refresh: int = 10):
        if not isinstance(rings, int) or rings < 1:
            raise ValueError(f"rings must be an integer >= 1, got {rings!r}")
        if not isinstance(refresh, int) or refresh < 1:
            raise ValueError(f"refresh must be an integer >= 1, got {refresh!r}")
        generator.ensure_tet_grid()
        self.generator = generator
        self.rings = rings
        self.refresh = refresh
        self.n = _lattice_size(generator.tet_verts, generator.tet_indices)
        self.stats = {"full": 0, "banded": 0, "band_vertices": 0, "fallbacks": 0}
        self.reset()

    def reset(self) -> None:
        """Forget the last grid (the next call evaluates everything)."""
        self._sdf = self._deform = None
        self._since_full = 0

    def _full(self, ws_geo, planes_geo):
        grid = self.generator.grid_sdf_deformation(ws_geo, planes_geo)
        sdf, deform, empty = grid.sdf[0, :, 0], grid.deformation[0], bool(grid.empty[0])
        self.stats["full"] += 1
        if empty or self.n is None:
            self.reset()
        else:
            self._sdf, self._deform, self._since_full = sdf, deform, 0
        return sdf, deform, empty

    @staticmethod
    def _dilate(mask: torch.Tensor, r: int) -> torch.Tensor:
        """(n, n, n) bool mask grown by r lattice cells in the max norm (a (2r+1)^3 box): three separable 1-D max
        pools (a box is the product of three segments; the padding never wins a max)."""
        if r == 0:
            return mask.clone()
        k = 2 * r + 1
        m = mask.to(torch.float32)[None, None]
        for kernel in ((k, 1, 1), (1, k, 1), (1, 1, k)):
            m = torch.nn.functional.max_pool3d(m, kernel, stride=1, padding=tuple(x // 2 for x in kernel))
        return m[0, 0] > 0

    def _mixed(self, sdf: torch.Tensor) -> torch.Tensor:
        """(n, n, n) bool: vertices whose 3^3 neighbourhood holds both signs (``sdf > 0`` vs not)."""
        n = self.n
        pos = (sdf > 0).reshape(n, n, n)
        return self._dilate(pos, 1) & self._dilate(~pos, 1)

    @torch.no_grad()
    def __call__(self, ws_geo: torch.Tensor, planes_geo: torch.Tensor, *, full: bool = False):
        ws_geo = ws_geo.detach()
        planes_geo = planes_geo.detach()
        if full or self._sdf is None or self._since_full >= self.refresh - 1:
            return self._full(ws_geo, planes_geo)
        g = self.generator
        mixed = self._mixed(self._sdf)
        inner = self._dilate(mixed, self.rings - 1)
        band = self._dilate(inner, 1)
        idx = band.reshape(-1).nonzero()[:, 0]
        sub = g.sdf_deformation(ws_geo, g.tet_verts[idx], planes_geo)
        sdf = self._sdf.index_put((idx,), sub.sdf[0, :, 0])
        deform = self._deform.index_put((idx,), sub.deformation[0])
        shell = (band & ~inner).reshape(-1)
        moved, has_in, has_out = torch.stack([  # one host read for the three tests
            torch.where(shell, (sdf > 0) != (self._sdf > 0), False).any(), (sdf > 0).any(), (sdf < 0).any()]).tolist()
        if moved or not (has_in and has_out):
            self.stats["fallbacks"] += 1
            return self._full(ws_geo, planes_geo)
        self._sdf, self._deform = sdf, deform
        self._since_full += 1
        self.stats["banded"] += 1
        self.stats["band_vertices"] = int(idx.numel())
        return sdf, deform, False

    def crossing_vertices(self, sdf: torch.Tensor) -> torch.Tensor | None:
        """Indices of a superset of the crossed tets' vertices (mixed-sign neighbourhoods), or None off-lattice."""
        if self.n is None:
            return None
        return self._mixed(sdf).reshape(-1).nonzero()[:, 0]

    def candidate_tets(self, sdf: torch.Tensor) -> torch.Tensor | None:
        """The tets of cells whose lowest corner has a mixed-sign neighbourhood, in grid order: every tet the
        surface crosses is among them, so marching tets over them gives exactly the whole grid's mesh (its
        vertices are sorted by global edge and its faces by tet order). None off-lattice."""
        if self.n is None:
            return None
        cells = self._mixed(sdf)[:-1, :-1, :-1].reshape(-1).nonzero()[:, 0]
        rows = (cells[:, None] * 6 + torch.arange(6, device=cells.device)).reshape(-1)
        return self.generator.tet_indices[rows]

    @property
    def since_full(self) -> int:
        """Banded evaluations since the last full one (0: the last grid is exact)."""
        return self._since_full

    @property
    def band_fraction(self) -> float:
        n = self.generator.tet_verts.shape[0]
        return self.stats["band_vertices"] / n if n else math.nan
