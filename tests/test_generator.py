"""The GET3D generator against the golden run of GET3D's own code (shared/reference/get3d), the released
config's key list, checkpoint loading and its error paths, and gradients w.r.t. the ws.

Errors are ``max|a - b| / max|ref|``. Stage-wise checks feed each stage the reference's own input (z -> ws,
golden ws -> planes, golden ws + golden planes -> heads), so float32 rounding does not pile up across stages;
the end-to-end chain from z is checked too.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from tow3d_warp.generator import (
    CheckpointError,
    GeneratorConfig,
    GET3DGenerator,
    TriPlanes,
    center_boundary_indices,
    load_get3d_checkpoint,
    normalize_points,
    scale_tet_vertices,
    shape_bounds,
    split_planes,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REF = SHARED / "reference" / "get3d"
TOL = 1e-5
# deformation = tanh(raw) / 64 sits near its bound 1/64 while |raw| reaches ~15, so its error relative to
# max|deformation| is the *absolute* error of raw at unsaturated points. Through the whole synthesis that is
# float32 rounding of both runs: the reference itself is 8.3e-6 off a float64 run of the same weights on the full
# grid, and this implementation lands at 0.96e-5 (ws -> grid) and 1.3e-5 (z -> grid). Chained checks of the
# deformation therefore get 3e-5; the heads stage (golden planes) and deformation_raw are held to 1e-5.
CHAINED_DEFORMATION_TOL = 3e-5
TRI = "synthesis.generator.tri_plane_synthesis"
POINT_KEYS = ("sdf", "deformation_raw", "deformation", "tex_feat", "rgb")


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"{path} not found: the GET3D reference data lives in ../shared (present in CI)")
    return path


def rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.detach().double(), b.detach().double()
    if a.shape != b.shape:
        raise AssertionError(f"shape {tuple(a.shape)} != reference {tuple(b.shape)}")
    return ((a - b).abs().max() / b.abs().max()).item()


def _ops_available(*names: str) -> str | None:
    """None when tow3d_warp.ops provides all names, else the reason."""
    import tow3d_warp.ops as ops

    try:
        for n in names:
            getattr(ops, n)
    except (ImportError, AttributeError) as exc:
        return f"tow3d_warp.ops.{n} unavailable ({exc})"
    return None


SAMPLERS = ["torch"] + (["warp"] if _ops_available("sample_triplane") is None else [])


# ------------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def golden() -> dict:
    return torch.load(_need(REF / "get3d_reduced_seed0.pt"), weights_only=True)


@pytest.fixture(scope="module")
def G(golden) -> GET3DGenerator:
    g = GET3DGenerator(GeneratorConfig.get3d_reduced()).eval()
    g.load_state_dict(golden["state_dict"], strict=True)
    g.set_tet_grid(golden["grid_verts"], rescale=False)
    return g


@pytest.fixture(scope="module")
def golden_planes(golden) -> TriPlanes:
    p = split_planes(torch.cat([golden["sdf_feature"], golden["tex_feature"]], 1), 32)
    return TriPlanes(p[0], p[1])


@pytest.fixture(scope="module")
def own_planes(golden, G) -> TriPlanes:
    """This implementation's planes of the golden ws (one synthesis shared by the heads tests)."""
    with torch.no_grad():
        return G.synthesize(golden["ws_geo"], golden["ws_tex"])


@pytest.fixture(scope="module")
def full_keys() -> dict:
    return json.loads(_need(REF / "get3d_full_keys.json").read_text())


@pytest.fixture(scope="module")
def full_G() -> GET3DGenerator:
    return GET3DGenerator(GeneratorConfig.get3d_full()).eval()


def _check(name: str, a: torch.Tensor, b: torch.Tensor, tol: float = TOL) -> None:
    e = rel(a, b)
    assert e <= tol, f"{name}: relative error {e:.3e} > {tol:.0e}"


# ------------------------------------------------------------------------------------------------------ config


def test_config_presets_and_derived():
    for cfg, path in ((GeneratorConfig.get3d_full(), "get3d_full_keys.json"),
                      (GeneratorConfig.get3d_reduced(), "get3d_reduced_keys.json")):
        ref = json.loads(_need(REF / path).read_text())
        der, c = ref["derived"], ref["config"]
        assert cfg.block_resolutions == tuple(der["block_resolutions"])
        assert cfg.channels_per_res == {int(k): v for k, v in der["channels_per_res"].items()}
        assert (cfg.num_ws_geo, cfg.num_ws_tex) == (der["num_ws_geo"], der["num_ws_tex"])
        assert (cfg.num_ws_geo_triplane, cfg.num_ws_tex_triplane) == (der["num_ws_geo_triplane"],
                                                                     der["num_ws_tex_triplane"])
        assert cfg.deformation_scale == pytest.approx(der["deformation_scale"], rel=1e-12)
        for f in ("z_dim", "w_dim", "tri_plane_resolution", "channel_base", "channel_max", "feat_channel",
                  "mlp_latent_channel", "n_implicit_layer", "tet_res", "dmtet_scale", "deformation_multiplier"):
            assert getattr(cfg, f) == c[f], f
        assert cfg.mapping_layers == c["mapping_kwargs"]["num_layers"]
    assert GeneratorConfig.for_category("chair").dmtet_scale == 0.8
    assert GeneratorConfig.get3d_full(dmtet_scale=0.8) == GeneratorConfig.for_category("table")
    with pytest.raises(ValueError, match="tri_plane_resolution must be a power of two"):
        GeneratorConfig(tri_plane_resolution=48)
    with pytest.raises(ValueError, match="n_implicit_layer must be 1"):
        GeneratorConfig(n_implicit_layer=2)
    with pytest.raises(TypeError, match="z_dim must be an int"):
        GeneratorConfig(z_dim=1.5)
    with pytest.raises(Exception):
        GeneratorConfig().z_dim = 3  # frozen


def test_reduced_keys_and_strict_load(golden, G):
    ref = json.loads(_need(REF / "get3d_reduced_keys.json").read_text())["keys"]
    sd = G.state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == [(e["key"], tuple(e["shape"])) for e in ref]
    assert list(sd) == list(golden["state_dict"])
    kinds = {n for n, _ in G.named_buffers() if n in sd}
    assert kinds == {k for k, v in golden["state_dict_kinds"].items() if v == "buffer"}


# ------------------------------------------------------------------------------------------------------ oracle


def test_mapping_psi1_and_psi07(golden, G):
    with torch.no_grad():
        ws_geo, ws_tex = G.map(golden["z_geo"], golden["z_tex"])
        _check("ws_geo", ws_geo, golden["ws_geo"])
        _check("ws_tex", ws_tex, golden["ws_tex"])
        # psi 0.7 truncates towards the stored w_avg buffers
        ws_geo, ws_tex = G.map(golden["z_geo"], golden["z_tex"], truncation_psi=0.7)
        _check("ws_geo_psi07", ws_geo, golden["ws_geo_psi07"])
        _check("ws_tex_psi07", ws_tex, golden["ws_tex_psi07"])
        from tow3d_warp.generator.layers import normalize_2nd_moment

        _check("mapping_geo_fc0", G.mapping_geo.fc0(normalize_2nd_moment(golden["z_geo"])), golden["mapping_geo_fc0"])
        _check("mapping_tex_fc0", G.mapping.fc0(normalize_2nd_moment(golden["z_tex"])), golden["mapping_tex_fc0"])


def test_triplanes_and_block_intermediates(golden, G):
    inter = golden["intermediates"]
    got, hooks = {}, []
    tri = G.synthesis.generator.tri_plane_synthesis

    def save(name, out_index=None):
        def hook(mod, args, out):
            got[name] = out if out_index is None else out[out_index]
        return hook

    for r in G.config.block_resolutions:
        hooks.append(getattr(tri, f"b{r}").register_forward_hook(save(f"b{r}.x", 0)))
        hooks.append(getattr(tri, f"b{r}").register_forward_hook(save(f"b{r}.img", 1)))
    hooks.append(tri.b4.conv1.affine.register_forward_hook(save("b4.conv1.styles")))
    hooks.append(tri.b4.togeo.affine.register_forward_hook(save("b4.togeo.styles_raw")))
    try:
        with torch.no_grad():
            img = G.synthesize_image(golden["ws_geo"], golden["ws_tex"])
    finally:
        for h in hooks:
            h.remove()
    with torch.no_grad():
        planes = G.synthesize(golden["ws_geo"], golden["ws_tex"])
        geo_only = G.synthesize(golden["ws_geo"], None)
    _check("sdf_feature", img[:, :96], golden["sdf_feature"])
    _check("tex_feature", img[:, 96:], golden["tex_feature"])
    n = 0
    for k, v in inter.items():
        if k in got:
            _check(k, got[k], v)
            n += 1
    assert n == 2 + 2 * len(G.config.block_resolutions) - 1  # every stored block output and both styles
    # channel-last planes: plane p of a half holds channels p*32 ... p*32+31
    b, r = 2, 64
    assert planes.geo.shape == planes.tex.shape == (b, 3, r, r, 32)
    assert planes.geo.is_contiguous() and planes.tex.is_contiguous()
    ref_geo = golden["sdf_feature"].reshape(b, 3, 32, r, r).permute(0, 1, 3, 4, 2)
    _check("planes.geo", planes.geo, ref_geo)
    _check("planes.tex", planes.tex, golden["tex_feature"].reshape(b, 3, 32, r, r).permute(0, 1, 3, 4, 2))
    assert geo_only.tex is None and torch.equal(geo_only.geo, planes.geo)


def test_normalisation_and_tet_grid_facts(golden, G):
    der = golden["derived"]
    verts = golden["grid_verts"]
    smin, slen = shape_bounds(verts)
    assert (smin.item(), slen.item()) == (der["shape_min"], der["shape_lenght"])
    assert (G.shape_min.item(), G.shape_length.item()) == (der["shape_min"], der["shape_lenght"])
    assert torch.equal(G.normalize(golden["points"]), golden["points_normalized"])
    assert torch.equal(normalize_points(golden["points"], smin, slen), golden["points_normalized"])
    center, boundary = center_boundary_indices(verts)
    assert center.item() == golden["emptyfix"]["center_index"]
    assert torch.equal(boundary, golden["emptyfix"]["boundary_indices"])
    # chair/table placement: the derived float32 bounds of the full config at dmtet_scale 0.8
    full = json.loads(_need(REF / "get3d_full_keys.json").read_text())["derived"]
    s08 = shape_bounds(scale_tet_vertices(verts, 0.8))
    assert (s08[0].item(), s08[1].item()) == (full["shape_min_chair_scale08"], full["shape_lenght_chair_scale08"])
    assert torch.equal(scale_tet_vertices(verts, 1.0), verts)


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_point_outputs(golden, G, golden_planes, own_planes, sampler):
    G.sampler = sampler
    hooks, got = [], {}
    gen = G.synthesis.generator
    for head, mod in (("sdf", gen.mlp_synthesis_sdf), ("def", gen.mlp_synthesis_def), ("tex", gen.mlp_synthesis_tex)):
        hooks.append(mod.register_forward_hook(lambda m, a, o, h=head: got.__setitem__(f"mlp_{h}.in", a[0])))
        hooks.append(mod.layers[0].register_forward_hook(lambda m, a, o, h=head: got.__setitem__(f"mlp_{h}.h0", o)))
    try:
        with torch.no_grad():
            # heads alone: golden ws and golden planes
            q = G.query(golden["ws_geo"], golden["ws_tex"], golden["points"], golden_planes)
            for k in POINT_KEYS:
                _check(k, getattr(q, k), golden[k])
            for k, v in got.items():
                _check(k, v, golden["intermediates"][k])
            assert len(got) == 6
            # planes and heads: golden ws
            q = G.query(golden["ws_geo"], golden["ws_tex"], golden["points"], own_planes)
            for k in POINT_KEYS:
                _check(k, getattr(q, k), golden[k])
            g = G.sdf_deformation(golden["ws_geo"], golden["points"], own_planes.geo)
            assert torch.equal(g.sdf, q.sdf) and torch.equal(g.deformation_raw, q.deformation_raw)
            assert torch.equal(G.sdf(golden["ws_geo"], golden["points"], own_planes.geo), q.sdf)
            feat = G.sample_features(own_planes.geo, golden["points"])
            assert torch.equal(G.sdf_from_features(golden["ws_geo"], feat), q.sdf)
            # psi 0.7, planes synthesised inside query()
            q7 = G.query(golden["ws_geo_psi07"], golden["ws_tex_psi07"], golden["points"])
            for k in POINT_KEYS:
                _check(f"psi07.{k}", getattr(q7, k), golden["psi07"][k])
            # per-item point sets (B, N, 3)
            qb = G.query(golden["ws_geo"], golden["ws_tex"], golden["points"].expand(2, -1, -1), golden_planes)
            _check("sdf (B, N, 3) points", qb.sdf, golden["sdf"])
    finally:
        for h in hooks:
            h.remove()
        G.sampler = "auto"
    if sampler == "torch":
        stats = golden["psi07_plane_stats"]
        with torch.no_grad():
            p7 = G.synthesize_image(golden["ws_geo_psi07"], golden["ws_tex_psi07"]).double()
        assert p7[:, :96].abs().mean().item() == pytest.approx(stats["sdf_feature_abs_mean"], rel=1e-5)
        assert p7[:, 96:].abs().mean().item() == pytest.approx(stats["tex_feature_abs_mean"], rel=1e-5)


def test_grid_outputs_and_texture_image(golden, G, golden_planes, own_planes):
    with torch.no_grad():
        for planes in (golden_planes.geo, own_planes.geo):
            grid = G.grid_sdf_deformation(golden["ws_geo"], planes)
            _check("grid_sdf", grid.sdf, golden["grid_sdf"])
            _check("grid_deformation", grid.deformation, golden["grid_deformation"],
                   TOL if planes is golden_planes.geo else CHAINED_DEFORMATION_TOL)
            assert torch.equal(grid.sdf_reg_loss, golden["grid_sdf_reg_loss"]) and not grid.empty.any()
        for planes in (golden_planes.tex, own_planes.tex):
            ti = G.texture_image(golden["ws_tex"], golden["img_tex_pos"], golden["img_hard_mask"], planes)
            _check("img_tex_feat", ti.tex_feat, golden["img_tex_feat"])
            _check("img_rgb", ti.rgb, golden["img_rgb"])


def test_empty_shape_fix(golden, G, golden_planes, own_planes):
    ef = golden["emptyfix"]
    bias = G.synthesis.generator.mlp_synthesis_sdf.layers[1].bias
    orig = bias.detach().clone()
    try:
        with torch.no_grad():
            bias.add_(ef["sdf_bias_offset"])
            for planes in (golden_planes.geo, own_planes.geo):
                grid = G.grid_sdf_deformation(golden["ws_geo"], planes)
                _check("emptyfix.grid_sdf_before_fix", grid.sdf_before_fix, ef["grid_sdf_before_fix"])
                _check("emptyfix.grid_sdf", grid.sdf, ef["grid_sdf"])
                _check("emptyfix.grid_deformation", grid.deformation, ef["grid_deformation"],
                       TOL if planes is golden_planes.geo else CHAINED_DEFORMATION_TOL)
                _check("emptyfix.grid_sdf_reg_loss", grid.sdf_reg_loss, ef["grid_sdf_reg_loss"])
                assert torch.equal(grid.empty, ef["zero_surface"])
        # the fixed item is detached, the other keeps its gradient
        ws = golden["ws_geo"].clone().requires_grad_(True)
        grid = G.grid_sdf_deformation(ws, golden_planes.geo.clone().requires_grad_(True))
        (gs,) = torch.autograd.grad(grid.sdf.sum() + grid.deformation.sum(), ws)
        assert gs[0].abs().sum() > 0 and gs[1].abs().sum() == 0
    finally:
        with torch.no_grad():
            bias.copy_(orig)


def test_end_to_end_from_z(golden, G):
    """z -> ws -> planes -> heads in one chain (deformation: see CHAINED_DEFORMATION_TOL)."""
    with torch.no_grad():
        ws_geo, ws_tex = G.map(golden["z_geo"], golden["z_tex"])
        planes = G.synthesize(ws_geo, ws_tex)
        q = G.query(ws_geo, ws_tex, golden["points"], planes)
        for k in POINT_KEYS:
            _check(k, getattr(q, k), golden[k], CHAINED_DEFORMATION_TOL if k == "deformation" else TOL)
        grid = G.grid_sdf_deformation(ws_geo)  # synthesises the geometry half itself
        _check("grid_sdf", grid.sdf, golden["grid_sdf"])
        _check("grid_deformation", grid.deformation, golden["grid_deformation"], CHAINED_DEFORMATION_TOL)
        ws_geo, ws_tex = G.map(golden["z_geo"], golden["z_tex"], 0.7)
        q = G.query(ws_geo, ws_tex, golden["points"])
        for k in POINT_KEYS:
            tol = CHAINED_DEFORMATION_TOL if k == "deformation" else TOL
            _check(f"psi07.{k}", getattr(q, k), golden["psi07"][k], tol)


def test_update_w_avg(golden):
    g = GET3DGenerator(GeneratorConfig.get3d_reduced(), sampler="torch")
    g.load_state_dict(golden["state_dict"])
    tex_avg, geo_avg = g.update_w_avg(num_samples=1000, batch_size=300, generator=torch.Generator().manual_seed(5))
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for net, avg in ((g.mapping, tex_avg), (g.mapping_geo, geo_avg)):
            z = torch.cat([torch.randn(n, 128, generator=gen) for n in (300, 300, 300, 100)])
            torch.testing.assert_close(avg, net(z, 1)[:, 0].mean(0), rtol=1e-5, atol=1e-6)
        ws = g.map_geo(golden["z_geo"], 0.5)
        torch.testing.assert_close(ws, geo_avg + 0.5 * (g.map_geo(golden["z_geo"]) - geo_avg))
    assert not torch.equal(tex_avg, golden["state_dict"]["mapping.w_avg"])


# ------------------------------------------------------------------------------------------------------ full config


def test_full_config_keys_and_checkpoint_roundtrip(full_G, full_keys, tmp_path):
    sd = full_G.state_dict()
    assert [(k, tuple(v.shape)) for k, v in sd.items()] == [(e["key"], tuple(e["shape"])) for e in full_keys["keys"]]
    kinds = {e["key"]: e["kind"] for e in full_keys["keys"]}
    params = dict(full_G.named_parameters())
    assert all((k in params) == (kinds[k] == "param") for k in sd)
    der = full_keys["derived"]
    assert len(sd) == der["n_keys"]
    assert sum(p.numel() for p in params.values()) == der["n_param_elems"]
    assert sum(v.numel() for k, v in sd.items() if k not in params) == der["n_buffer_elems"]
    path = tmp_path / "get3d_car.pt"
    torch.save({"G_ema": sd, "G": sd}, path)
    g = load_get3d_checkpoint(path)
    assert g.config == GeneratorConfig.get3d_full() and not g.training
    g_sd = g.state_dict()
    assert list(g_sd) == list(sd) and all(torch.equal(g_sd[k], sd[k]) for k in sd)


# ------------------------------------------------------------------------------------------------------ loader errors


@pytest.fixture(scope="module")
def reduced_sd(golden) -> dict:
    return golden["state_dict"]


def _save(tmp_path, obj, name="ckpt.pt") -> Path:
    p = tmp_path / name
    torch.save(obj, p)
    return p


def test_checkpoint_loads_bare_and_wrapped(reduced_sd, tmp_path, golden):
    for obj in (reduced_sd, {"G_ema": reduced_sd, "G": reduced_sd, "D": {"x": torch.zeros(1)}}):
        g = load_get3d_checkpoint(_save(tmp_path, obj), tet_res=64)
        assert g.config == GeneratorConfig.get3d_reduced()
        sd = g.state_dict()
        assert list(sd) == list(reduced_sd) and all(torch.equal(sd[k], v) for k, v in reduced_sd.items())
    g.set_tet_grid(golden["grid_verts"], rescale=False)
    with torch.no_grad():
        _check("sdf", g.sdf(golden["ws_geo"], golden["points"]), golden["sdf"])
    g = load_get3d_checkpoint(_save(tmp_path, reduced_sd), config=GeneratorConfig.get3d_reduced(), dmtet_scale=0.8)
    assert g.config == GeneratorConfig.get3d_reduced(dmtet_scale=0.8)
    g = load_get3d_checkpoint(_save(tmp_path, {"G": reduced_sd}), which="G", tet_res=64)
    assert g.config == GeneratorConfig.get3d_reduced()


def test_checkpoint_error_messages(reduced_sd, tmp_path):
    good = _save(tmp_path, {"G_ema": reduced_sd}, "good.pt")
    data = good.read_bytes()

    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=re.escape(f"{trunc}: truncated or corrupt checkpoint (")):
        load_get3d_checkpoint(trunc)

    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(text)
    assert str(exc.value) == f"{text}: not a PyTorch checkpoint (expected a file written by torch.save)"

    npz = tmp_path / "arrays.npz"
    import numpy as np

    np.savez(npz, a=np.zeros(3))
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(npz)
    assert str(exc.value) == f"{npz}: not a PyTorch checkpoint (a zip archive without data.pkl)"

    missing_file = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(missing_file)
    assert str(exc.value) == f"{missing_file}: no such checkpoint file"

    key = "synthesis.to_rgb.bias"
    p = _save(tmp_path, {"G_ema": {k: v for k, v in reduced_sd.items() if k != key}})
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(p)
    assert str(exc.value) == f"{p}: missing key {key!r}"

    p = _save(tmp_path, {"G_ema": {**reduced_sd, "synthesis.extra.weight": torch.zeros(2)}})
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(p)
    assert str(exc.value) == f"{p}: unexpected key 'synthesis.extra.weight'"

    key = "synthesis.generator.mlp_synthesis_def.layers.0.affine.weight"
    p = _save(tmp_path, {"G_ema": {**reduced_sd, key: torch.zeros(32, 64)}})
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(p)
    assert str(exc.value) == f"{p}: key {key!r} has shape (32, 64), expected (32, 128)"

    # a given config that the file does not fit: the first mis-shaped key in GET3D's order
    p = _save(tmp_path, {"G_ema": reduced_sd})
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(p, config=GeneratorConfig.get3d_full())
    assert str(exc.value) == f"{p}: missing key '{TRI}.b128.resample_filter' (and 45 more)"
    cfg = GeneratorConfig.get3d_reduced(channel_max=32)
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(p, config=cfg)
    assert str(exc.value) == f"{p}: key '{TRI}.b4.const' has shape (64, 4, 4), expected (32, 4, 4)"

    bad = dict(reduced_sd)
    bad["mapping.fc3.bias"] = torch.full_like(bad["mapping.fc3.bias"], float("nan"))
    p = _save(tmp_path, {"G_ema": bad})
    with pytest.raises(CheckpointError) as exc:
        load_get3d_checkpoint(p)
    assert str(exc.value) == f"{p}: key 'mapping.fc3.bias' contains NaN or Inf values"

    p = _save(tmp_path, {"model": torch.zeros(3)})
    with pytest.raises(CheckpointError, match=re.escape(f"{p}: no generator state dict")):
        load_get3d_checkpoint(p)
    assert issubclass(CheckpointError, ValueError)


# ------------------------------------------------------------------------------------------------------ gradients


def test_gradients_reach_ws(golden, G):
    ws_geo = golden["ws_geo"][:1].clone().requires_grad_(True)
    ws_tex = golden["ws_tex"][:1].clone().requires_grad_(True)
    q = G.query(ws_geo, ws_tex, golden["points"][:128])
    (q.sdf.square().sum() + q.rgb.square().sum() + q.deformation_raw.sum()).backward()
    for name, ws in (("ws_geo", ws_geo), ("ws_tex", ws_tex)):
        assert torch.isfinite(ws.grad).all(), name
        assert (ws.grad.abs().sum(-1) > 0).all(), f"some {name} rows get no gradient"


def _tiny_generator() -> GET3DGenerator:
    torch.manual_seed(0)
    cfg = GeneratorConfig(z_dim=8, w_dim=8, mapping_layers=2, tri_plane_resolution=8, channel_base=32, channel_max=8,
                          plane_channels=2, feat_channel=3, mlp_latent_channel=4, tet_res=4)
    g = GET3DGenerator(cfg, sampler="torch").double()
    with torch.no_grad():
        for n, p in g.named_parameters():
            if n.endswith("bias") or n.endswith("noise_strength"):
                p.add_(0.2 * torch.randn_like(p) / (0.01 if n.startswith("mapping") else 1))
    verts = torch.stack(torch.meshgrid(*[torch.linspace(0, 1, 5, dtype=torch.float64)] * 3, indexing="ij"), -1)
    g.set_tet_grid(verts.reshape(-1, 3))
    return g


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_gradcheck_float64_tiny(sampler):
    g = _tiny_generator()
    g.sampler = sampler
    cfg = g.config
    gen = torch.Generator().manual_seed(1)
    ws_geo, ws_tex = g.map(torch.randn(1, 8, generator=gen, dtype=torch.float64),
                           torch.randn(1, 8, generator=gen, dtype=torch.float64))
    ws_geo = ws_geo.detach().requires_grad_(True)
    ws_tex = ws_tex.detach().requires_grad_(True)
    pts = (torch.rand(6, 3, generator=gen, dtype=torch.float64) * 0.8 - 0.4)
    assert ws_geo.shape == (1, cfg.num_ws_geo, 8)

    def f(wg, wt):
        q = g.query(wg, wt, pts)
        return q.sdf, q.deformation_raw, q.rgb

    # fast mode (random projections of the Jacobian) keeps this at a few forward passes
    assert torch.autograd.gradcheck(f, (ws_geo, ws_tex), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


# ------------------------------------------------------------------------------------------------------ mesh


def test_mesh_through_dmtet_ops(golden):
    reason = _ops_available("tet_grid", "marching_tets")
    if reason:
        pytest.skip(reason)
    g = GET3DGenerator(GeneratorConfig.get3d_reduced(tet_res=16)).eval()
    g.load_state_dict(golden["state_dict"])
    ws_geo = golden["ws_geo"][:1].clone().requires_grad_(True)
    ws_tex = golden["ws_tex"][:1].clone().requires_grad_(True)
    planes = g.synthesize(ws_geo, ws_tex)
    m = g.mesh(ws_geo, ws_tex, planes)
    assert g.tet_verts.shape == (17 ** 3, 3) and g.shape_min.item() == -0.5 and g.shape_length.item() == 1.0
    assert m.verts.shape[0] > 0 and m.faces.shape[1] == 3 and m.rgb.shape == m.verts.shape
    assert int(m.faces.min()) >= 0 and int(m.faces.max()) < m.verts.shape[0]
    assert m.verts.abs().max() <= 0.5 + g.config.deformation_scale + 1e-6
    with torch.no_grad():
        torch.testing.assert_close(g.rgb(ws_tex, m.verts, planes.tex)[0], m.rgb)
    (m.verts.square().sum() + m.rgb.sum()).backward()
    assert torch.isfinite(ws_geo.grad).all() and ws_geo.grad.abs().sum() > 0 and ws_tex.grad.abs().sum() > 0
    g.sampler = "torch"  # marching_tets_torch: the same surface
    with torch.no_grad():
        m2 = g.mesh(ws_geo, ws_tex, TriPlanes(planes.geo.detach(), planes.tex.detach()))
    assert torch.equal(m2.faces, m.faces)
    torch.testing.assert_close(m2.verts, m.verts.detach(), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="batch 1"):
        g.mesh(golden["ws_geo"], golden["ws_tex"])


# ------------------------------------------------------------------------------------------------------ input checks


def test_input_validation(golden, G):
    with pytest.raises(ValueError, match=r"ws_geo must have shape \(B, 16, 128\), got \(2, 15, 128\)"):
        G.sdf(golden["ws_geo"][:, :15], golden["points"])
    with pytest.raises(TypeError, match="ws_geo must have the generator's dtype"):
        G.sdf(golden["ws_geo"].double(), golden["points"])
    with pytest.raises(ValueError, match="points must have shape"):
        G.sdf(golden["ws_geo"], golden["points"][:, :2])
    with pytest.raises(TypeError, match="z_geo must be a torch.Tensor"):
        G.map_geo([0.0] * 128)
    with pytest.raises(ValueError, match=r"z_tex must have shape \(B, 128\)"):
        G.map_tex(golden["z_tex"][:, :5])
    with pytest.raises(ValueError, match="sampler must be one of"):
        G.sampler = "cuda"
    with pytest.raises(ValueError, match="batch sizes differ"):
        G.synthesize(golden["ws_geo"], golden["ws_tex"][:1])
    with pytest.raises(ValueError, match=r"planes_geo must have shape \(1, 3, 64, 64, 32\)"):
        G.sdf(golden["ws_geo"][:1], golden["points"], torch.zeros(2, 3, 64, 64, 32))
    with pytest.raises(ValueError, match=r"features must have shape \(2, N, 32\), got \(2, 5, 16\)"):
        G.sdf_from_features(golden["ws_geo"], torch.zeros(2, 5, 16))
    with pytest.raises(TypeError, match="planes_tex must be a torch.Tensor"):
        G.rgb(golden["ws_tex"], golden["points"], None)
    with pytest.raises(TypeError, match="config must be a GeneratorConfig"):
        GET3DGenerator({"z_dim": 128})


def test_no_device_literals_or_asserts():
    src = Path(__file__).resolve().parents[1] / "tow3d_warp" / "generator"
    for f in src.glob("*.py"):
        text = f.read_text()
        assert not re.search(r"""["']cuda|device\(["']cpu|\.cuda\(\)|^\s*assert\b""", text, re.M), f.name


def test_private_grid_sample_fallback_matches_ops_reference():
    from tow3d_warp.generator.network import _sample_triplane_grid_sample, resolve_sampler

    g = torch.Generator().manual_seed(3)
    planes = torch.randn(3, 9, 9, 5, generator=g)
    points = torch.rand(50, 3, generator=g) * 2.4 - 1.2
    name, fn = resolve_sampler("torch")
    assert name == "torch"
    torch.testing.assert_close(_sample_triplane_grid_sample(planes, points), fn(planes, points, False))
    if "warp" in SAMPLERS:
        name, fn = resolve_sampler("auto")
        assert name == "warp"
        torch.testing.assert_close(fn(planes, points, False), _sample_triplane_grid_sample(planes, points),
                                   rtol=1e-5, atol=1e-5)
