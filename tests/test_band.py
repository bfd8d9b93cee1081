"""Narrow-band grid evaluation (generator/band.py) against the whole-grid reference
(GET3DGenerator.grid_sdf_deformation and generator.mesh), and its use by the edit engine."""

import numpy as np
import pytest
import torch

from tow3d_warp.edit import EditConfig, EditError, EditSession
from tow3d_warp.generator.band import NarrowBandGrid, _lattice_size
from tow3d_warp.models import load_default
from tow3d_warp.ops.dmtet import marching_tets, tet_grid


@pytest.fixture(scope="module")
def chair():
    return load_default("chair")


def _crossing_vertices(tets, sdf):
    pos = sdf[tets] > 0
    crossing = pos.any(1) & ~pos.all(1)
    return torch.unique(tets[crossing].reshape(-1))


def _walk(chair, seed, scale, steps):
    """Latents of a small random walk from a seed's ws_geo."""
    ws_geo, ws_tex = chair.ws(seed)
    gen = torch.Generator().manual_seed(seed)
    out = [ws_geo]
    for _ in range(steps):
        out.append(out[-1] + scale * torch.randn(ws_geo.shape, generator=gen))
    return out, ws_tex


def test_lattice_layout_detected():
    verts, tets = tet_grid(6)
    assert _lattice_size(verts, tets) == 7
    assert _lattice_size(verts, None) is None
    perm = torch.randperm(verts.shape[0], generator=torch.Generator().manual_seed(0))
    assert _lattice_size(verts[perm], tets) is None  # not in tet_grid's order: no band, always whole grid


@pytest.mark.parametrize("r", [0, 1, 2, 3])
def test_dilate_matches_scipy_box_dilation(r):
    from scipy.ndimage import binary_dilation

    from tow3d_warp.generator.band import NarrowBandGrid

    rng = np.random.default_rng(r)
    mask = rng.random((17, 17, 17)) < 0.02
    mask[0, 5, 16] = mask[16, 16, 0] = True  # at the faces and corners: no wrap-around, no padding effects
    want = mask.copy() if r == 0 else binary_dilation(mask, structure=np.ones((2 * r + 1,) * 3, bool))
    got = NarrowBandGrid._dilate(torch.from_numpy(mask), r)
    assert got.dtype == torch.bool and np.array_equal(got.numpy(), want)


def test_band_matches_whole_grid_along_an_edit_like_walk(chair):
    g = chair.generator
    band = NarrowBandGrid(g, rings=3, refresh=100)
    walk, ws_tex = _walk(chair, 4, 5e-3, 6)
    tets = g.tet_indices
    signs = []
    with torch.no_grad():
        for ws in walk:
            planes = g.synthesize(ws, ws_tex)
            sdf, deform, empty = band(ws, planes.geo)
            ref = g.grid_sdf_deformation(ws, planes.geo)
            rs, rd = ref.sdf[0, :, 0], ref.deformation[0]
            assert not empty
            # every vertex marching tets reads is exact; everywhere else at least the sign is
            idx = _crossing_vertices(tets, rs)
            torch.testing.assert_close(sdf[idx], rs[idx], atol=1e-6, rtol=0)
            torch.testing.assert_close(deform[idx], rd[idx], atol=1e-6, rtol=0)
            assert torch.equal(sdf > 0, rs > 0)
            signs.append(rs > 0)
            mv, mf = marching_tets(g.tet_verts, tets, sdf, deform)
            rv, rf = marching_tets(g.tet_verts, tets, rs, rd)
            assert torch.equal(mf, rf)
            torch.testing.assert_close(mv, rv, atol=1e-6, rtol=0)
            sub = band.candidate_tets(sdf)  # marching over the candidate tets only: the very same mesh
            assert sub.shape[0] < 0.2 * tets.shape[0]
            cv, cf = marching_tets(g.tet_verts, sub, sdf, deform)
            assert torch.equal(cf, mf) and torch.equal(cv, mv)
    assert int((signs[0] != signs[-1]).sum()) > 100  # the walk really moves the surface
    assert band.stats["full"] == 1 and band.stats["banded"] == len(walk) - 1
    assert 0 < band.stats["band_vertices"] < 0.3 * g.tet_verts.shape[0]


def test_band_falls_back_when_the_surface_leaves_it(chair):
    g = chair.generator
    band = NarrowBandGrid(g, rings=2, refresh=100)
    ws_a, ws_tex = chair.ws(4)
    ws_b, _ = chair.ws(9)  # a different shape: the surface moves by many cells
    with torch.no_grad():
        band(ws_a, g.synthesize(ws_a, None).geo)
        planes = g.synthesize(ws_b, None).geo
        sdf, _, _ = band(ws_b, planes)
        ref = g.grid_sdf_deformation(ws_b, planes).sdf[0, :, 0]
    assert band.stats["fallbacks"] == 1 and band.stats["full"] == 2
    assert torch.equal(sdf, ref)


def test_band_refreshes_on_schedule_and_validates(chair):
    g = chair.generator
    band = NarrowBandGrid(g, rings=3, refresh=3)
    walk, _ = _walk(chair, 5, 1e-3, 6)
    kinds = []
    with torch.no_grad():
        for ws in walk:
            before = band.stats["full"]
            band(ws, g.synthesize(ws, None).geo)
            kinds.append("full" if band.stats["full"] > before else "band")
    assert kinds == ["full", "band", "band", "full", "band", "band", "full"]
    with pytest.raises(ValueError, match="rings must be an integer >= 1, got 0"):
        NarrowBandGrid(g, rings=0)
    with pytest.raises(ValueError, match="refresh must be an integer >= 1, got 0"):
        NarrowBandGrid(g, refresh=0)


def test_edit_with_band_equals_edit_on_whole_grid(chair):
    """A few Drag3D iterations give the same states (handles, meshes) with and without the narrow band."""
    v = EditSession(chair, seed=3).mesh.verts
    h = v[v[:, 1].argmax()]
    t = h + torch.tensor([0.0, 0.05, 0.0])
    runs = []
    for mesh_band in (3, 0):
        s = EditSession(chair, seed=3)
        s.set_drag(h[None], t[None])
        runs.append(list(s.run(EditConfig(structure=False, semantic=False, max_iters=4, mesh_band=mesh_band,
                                          mesh_refresh=10))))
    for a, b in zip(*runs):
        torch.testing.assert_close(a.handles, b.handles, atol=1e-6, rtol=0)
        assert torch.equal(a.mesh.faces, b.mesh.faces)
        torch.testing.assert_close(a.mesh.verts, b.mesh.verts, atol=1e-5, rtol=0)
    assert len(runs[0]) == 5
    with pytest.raises(EditError, match="EditConfig.mesh_refresh must be a positive integer, got 0"):
        EditConfig(mesh_refresh=0)


def test_run_without_meshes_gives_the_same_edit(chair):
    """run(meshes=False): the same handles and final mesh, intermediate states without meshes."""
    v = EditSession(chair, seed=3).mesh.verts
    h = v[v[:, 1].argmax()]
    t = h + torch.tensor([0.0, 0.05, 0.0])
    cfg = EditConfig(structure=False, semantic=False, max_iters=3)
    out = []
    for meshes in (True, False):
        s = EditSession(chair, seed=3)
        s.set_drag(h[None], t[None])
        out.append((list(s.run(cfg, meshes=meshes)), s))
    (a, sa), (b, sb) = out
    assert [x.mesh is None for x in b] == [False, True, True, False]
    for x, y in zip(a, b):
        torch.testing.assert_close(x.handles, y.handles, atol=1e-6, rtol=0)
    assert torch.equal(a[-1].mesh.faces, b[-1].mesh.faces)
    torch.testing.assert_close(b[-1].mesh.verts, a[-1].mesh.verts, atol=1e-6, rtol=0)
    ref = chair.generator.mesh(*sb.ws)  # the last state's mesh is the whole grid's
    assert torch.equal(b[-1].mesh.faces, ref.faces) and torch.equal(sb.mesh.faces, ref.faces)
