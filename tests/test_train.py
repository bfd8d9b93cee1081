"""Training pipeline (tow3d_warp.train) and the model-file format (tow3d_warp.models), on a tiny config and
analytic stand-in shapes (a few seconds on a 2-core CPU)."""

from __future__ import annotations

import json

import pytest
import torch

from tow3d_warp.data import SDFSamples
from tow3d_warp.generator import GET3DGenerator
from tow3d_warp.models import (
    FORMAT_VERSION,
    ModelFileError,
    available,
    default_config,
    load_default,
    load_model,
    model_dict,
    save_model,
    seed_latents,
)
from tow3d_warp.train import CHECKPOINT_NAME, LOG_NAME, TrainError, TrainSettings, train, truncated_sdf_l1

TINY = dict(z_dim=8, w_dim=8, mapping_layers=2, tri_plane_resolution=8, channel_base=64, channel_max=8,
            plane_channels=8, feat_channel=4, mlp_latent_channel=8, tet_res=12)


def tiny_config():
    return default_config(**TINY)


class Blob:
    """A sphere or a box with a height-dependent colour: the interface of the data modules' shapes (name,
    params, sample(n_surface, n_uniform, generator=, surface_std=) -> SDFSamples)."""

    def __init__(self, kind: str, size: float, color, name: str):
        self.kind, self.size, self.color, self.name = kind, size, torch.tensor(color), name
        self.params = {"kind": kind, "size": size}

    def _sdf(self, p):
        if self.kind == "sphere":
            return self.size - p.norm(dim=-1)
        q = p.abs() - self.size
        return -(q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0))

    def sample(self, n_surface, n_uniform, generator=None, surface_std=0.01):
        d = torch.randn(n_surface, 3, generator=generator)
        s = d / d.norm(dim=-1, keepdim=True) * self.size
        if self.kind == "box":
            s = s / s.abs().max(dim=-1, keepdim=True).values * self.size
        s = s + torch.randn(n_surface, 3, generator=generator) * surface_std
        p = torch.cat([s, torch.rand(n_uniform, 3, generator=generator) - 0.5]).float()
        rgb = (self.color * (0.6 + 0.8 * p[:, 1:2].clamp(-0.5, 0.5))).clamp(0, 1).float()
        return SDFSamples(p.contiguous(), self._sdf(p).float(), rgb.contiguous())


SHAPES = [Blob("sphere", 0.3, (0.8, 0.2, 0.2), "sphere-a"), Blob("box", 0.22, (0.2, 0.7, 0.3), "box-b"),
          Blob("sphere", 0.18, (0.2, 0.3, 0.9), "sphere-c")]


def tiny_settings(**kw):
    base = dict(category="chair", steps=30, batch=2, n_near=256, n_far=128, n_eikonal=64, n_color=128,
                pool_surface=2048, pool_uniform=1024, checkpoint_every=10, log_every=5, warmup=5, lr=5e-3,
                lr_codes=2e-2)
    return TrainSettings(**{**base, **kw})


def _log_rows(out):
    return [json.loads(line) for line in (out / LOG_NAME).read_text().splitlines()]


def test_train_reduces_loss_and_writes_files(tmp_path):
    out = tmp_path / "run"
    res = train(tiny_settings(), out, shapes=SHAPES, config=tiny_config(), progress=False, log=lambda m: None)
    assert res.steps == 30 and res.model_path == out / "model.pt"
    rows = _log_rows(out)
    assert [r["step"] for r in rows] == [5, 10, 15, 20, 25, 30]
    assert rows[-1]["loss"] < 0.7 * rows[0]["loss"], [r["loss"] for r in rows]
    assert rows[-1]["sdf"] < rows[0]["sdf"]
    assert (out / CHECKPOINT_NAME).is_file()
    assert len(list((out / "pool").glob("*.pt"))) == len(SHAPES)   # cached sample pools
    assert not [p for p in out.iterdir() if ".tmp" in p.name]      # atomic writes left nothing behind

    m = load_model(res.model_path)
    assert m.category == "chair" and m.shape_names == tuple(s.name for s in SHAPES)
    assert m.generator.mapping.fc0.weight.dtype == torch.float32 and not m.generator.training
    assert m.metadata["steps"] == 30 and set(m.metadata["losses"]) >= {"sdf", "rgb", "eikonal", "prior"}
    assert [d["name"] for d in m.metadata["data"]] == list(m.shape_names)
    assert "cores" in m.metadata["hardware"]
    # w_avg is the mean mapped w of the trained codes
    w = m.generator.mapping_geo.map_w(m.codes_geo)
    torch.testing.assert_close(m.generator.mapping_geo.w_avg, w.mean(0), atol=2e-3, rtol=1e-2)
    mesh = m.mesh(seed=1)
    assert mesh.verts.shape[1] == 3 and mesh.rgb.shape == mesh.verts.shape


def test_resume_continues_step_count(tmp_path):
    out = tmp_path / "run"
    kw = dict(shapes=SHAPES, config=tiny_config(), progress=False, log=lambda m: None)
    train(tiny_settings(steps=10), out, **kw)
    (out / LOG_NAME).open("a").write(json.dumps({"step": 99, "loss": 0.0}) + "\n")  # a line after the checkpoint
    res = train(tiny_settings(steps=20), out, resume=True, **kw)
    assert res.steps == 20
    assert [r["step"] for r in _log_rows(out)] == [5, 10, 15, 20]
    ck = torch.load(out / CHECKPOINT_NAME, weights_only=True)
    assert ck["step"] == 20
    assert load_model(res.model_path).metadata["steps"] == 20

    with pytest.raises(TrainError, match="trained on other shapes"):
        train(tiny_settings(steps=30), out, resume=True, **{**kw, "shapes": SHAPES[:2]})
    with pytest.raises(TrainError) as e:
        train(tiny_settings(), tmp_path / "empty", resume=True, **kw)
    assert str(e.value) == f"{tmp_path / 'empty' / CHECKPOINT_NAME}: no checkpoint to resume from"


def test_time_budget_stops_training(tmp_path):
    res = train(tiny_settings(steps=10_000, max_minutes=0.05), tmp_path, shapes=SHAPES[:2], config=tiny_config(),
                progress=False, log=lambda m: None)
    assert 0 < res.steps < 10_000 and load_model(res.model_path).metadata["steps"] == res.steps


def test_truncated_sdf_l1():
    band = 0.05
    pred = torch.tensor([0.00, 0.10, 0.02, -0.10, 0.10, -0.02, 0.30])
    target = torch.tensor([0.01, 0.20, 0.20, -0.30, -0.30, 0.03, 0.30])
    want = torch.tensor([0.01, 0.00, 0.03, 0.00, 0.15, 0.05, 0.0])
    torch.testing.assert_close(truncated_sdf_l1(pred, target, band), want)
    p = torch.tensor([0.5], requires_grad=True)  # far on the wrong side: still a gradient
    truncated_sdf_l1(p, torch.tensor([-0.4]), band).sum().backward()
    assert p.grad.item() == 1.0


def test_seed_latents():
    a, b = seed_latents(3, 16)
    g = torch.Generator().manual_seed(3)
    assert torch.equal(a, torch.randn(1, 16, generator=g)) and torch.equal(b, torch.randn(1, 16, generator=g))
    for bad in (-1, 1.5, "3", True):
        with pytest.raises((TypeError, ValueError)):
            seed_latents(bad, 16)


# --------------------------------------------------------------------------------------------------------------
# model files


def _fp16_model(seed=0):
    torch.manual_seed(seed)
    g = GET3DGenerator(tiny_config())
    with torch.no_grad():
        for k, v in g.state_dict().items():
            if v.dtype.is_floating_point and not k.endswith("w_avg"):
                v.copy_(v.half().float())
        g.mapping_geo.w_avg.normal_()
        g.mapping.w_avg.normal_()
    codes = torch.randn(3, 8).half().float(), torch.randn(3, 8).half().float()
    return g.eval(), codes


def test_model_file_round_trip(tmp_path):
    g, (cg, ct) = _fp16_model()
    path = save_model(tmp_path / "m.pt", g, category="table", codes_geo=cg, codes_tex=ct, shape_names=["a", "b", "c"],
                      truncation_psi=0.6, metadata={"steps": 5})
    m = load_model(path)
    assert m.category == "table" and m.truncation_psi == 0.6 and m.metadata == {"steps": 5}
    assert torch.equal(m.codes_geo, cg) and torch.equal(m.codes_tex, ct)
    assert torch.equal(m.generator.mapping.w_avg, g.mapping.w_avg)
    for k, v in g.state_dict().items():
        assert torch.equal(m.generator.state_dict()[k], v), k
    z = torch.randn(2, 8)
    pts = torch.rand(50, 3) - 0.5
    with torch.no_grad():
        q0 = g.query(*g.map(z, z, 0.7), pts)
        q1 = m.generator.query(*m.generator.map(z, z, 0.7), pts)
    assert torch.equal(q0.sdf, q1.sdf) and torch.equal(q0.rgb, q1.rgb)
    ws = m.ws(4)
    assert torch.equal(ws[0], g.map_geo(seed_latents(4, 8)[0], 0.6))
    assert (tmp_path / "m.pt").stat().st_size < 200_000 and [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_model_file_errors(tmp_path):
    g, (cg, ct) = _fp16_model()
    good = save_model(tmp_path / "good.pt", g, category="car", codes_geo=cg, codes_tex=ct, shape_names="abc")
    data = good.read_bytes()

    def err(path):
        with pytest.raises(ModelFileError) as e:
            load_model(path)
        return str(e.value)

    missing = tmp_path / "nope.pt"
    assert err(missing) == f"{missing}: no such model file"
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(data[: len(data) // 2])
    assert err(trunc) == f"{trunc}: corrupt or truncated model file"
    text = tmp_path / "text.pt"
    text.write_text("hello")
    assert err(text) == f"{text}: not a tow3d model file (not written by torch.save)"
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    assert err(other) == f"{other}: not a tow3d model file (no 'format': 'tow3d-model' entry)"

    obj = model_dict(g, category="car", codes_geo=cg, codes_tex=ct, shape_names="abc")
    v2 = tmp_path / "v2.pt"
    torch.save({**obj, "format_version": FORMAT_VERSION + 1}, v2)
    assert err(v2) == f"{v2}: unsupported model format version 2 (this tow3d_warp reads version 1)"
    nocodes = tmp_path / "nocodes.pt"
    torch.save({k: v for k, v in obj.items() if k != "codes_tex"}, nocodes)
    assert err(nocodes) == f"{nocodes}: missing entry 'codes_tex'"
    sd = dict(obj["state_dict"])
    del sd["synthesis.to_rgb.bias"]
    nokey = tmp_path / "nokey.pt"
    torch.save({**obj, "state_dict": sd}, nokey)
    assert err(nokey) == f"{nokey}: missing key 'synthesis.to_rgb.bias'"
    badcodes = tmp_path / "badcodes.pt"
    torch.save({**obj, "codes_geo": torch.zeros(2, 8)}, badcodes)
    assert err(badcodes) == f"{badcodes}: entry 'codes_geo' has shape (2, 8), expected (3, 8)"
    badcfg = tmp_path / "badcfg.pt"
    torch.save({**obj, "config": {**obj["config"], "z_dim": 0}}, badcfg)
    assert err(badcfg).startswith(f"{badcfg}: invalid config (GeneratorConfig.z_dim must be >= 1")


def test_shipped_models():
    assert set(available()) <= {"chair", "table", "car"}
    with pytest.raises(ValueError, match="unknown category 'sofa'"):
        load_default("sofa")
    for cat in available():
        m = load_default(cat)
        assert m.category == cat and m.config == default_config()
        assert m.metadata["steps"] > 0 and m.shape_names
