"""`tow3d sample` and `tow3d train` end to end, in-process, on a tiny model file; mesh and PNG writers."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tow3d_warp import cli
from tow3d_warp.export import atomic_path, png_bytes, read_png_size, write_mesh
from tow3d_warp.generator import GET3DGenerator
from tow3d_warp.models import default_config, load_model, save_model
from tow3d_warp.train import TrainSettings, init_for_training

TINY = dict(z_dim=8, w_dim=8, mapping_layers=2, tri_plane_resolution=8, channel_base=64, channel_max=8,
            plane_channels=8, feat_channel=4, mlp_latent_channel=8, tet_res=12)


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """A tiny untrained model whose seed-1 mesh is non-empty (training's init gives blobs)."""
    torch.manual_seed(0)
    g = GET3DGenerator(default_config(**TINY))
    init_for_training(g, TrainSettings(init_geo_scale=0.2, sdf_band=0.0))
    g.eval()
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    save_model(path, g, category="chair", codes_geo=torch.randn(2, 8), codes_tex=torch.randn(2, 8),
               shape_names=["a", "b"], truncation_psi=1.0, metadata={"steps": 0})
    mesh = load_model(path).mesh(1)
    assert mesh.faces.shape[0] > 0
    return path, mesh


def run(argv, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err.strip().splitlines()[-1] if err.strip() else ""


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_sample_trimesh_formats(model_file, tmp_path, capsys, ext):
    import trimesh

    path, mesh = model_file
    out = tmp_path / f"m{ext}"
    code, stdout, _ = run(["sample", "--checkpoint", str(path), "--seed", "1", "--out", str(out)], capsys)
    assert code == 0 and str(out) in stdout
    loaded = trimesh.load(out, force="mesh", process=False)
    assert len(loaded.faces) == mesh.faces.shape[0]
    assert len(loaded.vertices) == mesh.verts.shape[0]
    np.testing.assert_allclose(loaded.vertices, mesh.verts.numpy(), atol=1e-5)
    visual = loaded.visual if loaded.visual.kind == "vertex" else loaded.visual.to_color()
    colors = np.asarray(visual.vertex_colors)[:, :3] / 255.0
    want = ((mesh.rgb + 1) / 2).clamp(0, 1).numpy()
    np.testing.assert_allclose(colors, want, atol=1.5 / 255)
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


@pytest.mark.parametrize("ext", [".usdc", ".usda"])
def test_sample_usd(model_file, tmp_path, capsys, ext):
    from pxr import Usd, UsdGeom

    path, mesh = model_file
    out = tmp_path / f"m{ext}"
    code, _, _ = run(["sample", "--checkpoint", str(path), "--seed", "1", "--out", str(out)], capsys)
    assert code == 0
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and stage.GetDefaultPrim().GetPath() == "/World"
    prims = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(prims) == 1
    m = UsdGeom.Mesh(prims[0])
    v, f = mesh.verts.shape[0], mesh.faces.shape[0]
    assert len(m.GetPointsAttr().Get()) == v
    assert list(m.GetFaceVertexCountsAttr().Get()) == [3] * f
    assert list(m.GetFaceVertexIndicesAttr().Get()) == mesh.faces.reshape(-1).tolist()
    pv = UsdGeom.PrimvarsAPI(m).GetPrimvar("displayColor")
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex and len(pv.Get()) == v
    np.testing.assert_allclose(np.array(pv.Get()), ((mesh.rgb + 1) / 2).clamp(0, 1).numpy(), atol=1e-6)


def test_sample_sheet(model_file, tmp_path, capsys):
    path, _ = model_file
    out = tmp_path / "sheet.png"
    code, _, _ = run(["sample", "--checkpoint", str(path), "--sheet", str(out), "--resolution", "16", "--seed", "3"],
                     capsys)
    assert code == 0
    assert read_png_size(out) == (4 * 16 + 5 * 4, 4 * 16 + 5 * 4)


def test_png_writer_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    data = png_bytes(img)
    import zlib

    raw = zlib.decompress(data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8])
    rows = np.frombuffer(raw, np.uint8).reshape(5, 1 + 7 * 3)
    assert (rows[:, 0] == 0).all() and np.array_equal(rows[:, 1:].reshape(5, 7, 3), img)
    (tmp_path / "a.png").write_bytes(data)
    assert read_png_size(tmp_path / "a.png") == (7, 5)


def test_sample_errors(model_file, tmp_path, capsys):
    path, _ = model_file
    ok = ["sample", "--checkpoint", str(path)]
    cases = [
        (["sample", "--category", "sofa", "--out", str(tmp_path / "a.obj")],
         "tow3d sample: error: unknown category 'sofa' (choose from chair, table, car)"),
        (ok + ["--seed", "abc", "--out", str(tmp_path / "a.obj")],
         "tow3d sample: error: --seed must be a non-negative integer, got 'abc'"),
        (ok + ["--seed", "-2", "--out", str(tmp_path / "a.obj")],
         "tow3d sample: error: --seed must be a non-negative integer, got '-2'"),
        (ok + ["--seed", "1.5", "--out", str(tmp_path / "a.obj")],
         "tow3d sample: error: --seed must be a non-negative integer, got '1.5'"),
        (ok + ["--out", str(tmp_path / "a.stl")],
         f"tow3d sample: error: {tmp_path / 'a.stl'}: unknown output extension '.stl'; expected one of .usdc, "
         ".usda, .usd, .obj, .glb, .ply"),
        (ok + ["--out", str(tmp_path / "no" / "a.obj")],
         f"tow3d sample: error: {tmp_path / 'no' / 'a.obj'}: folder '{tmp_path / 'no'}' does not exist"),
        (ok + ["--sheet", str(tmp_path / "a.jpg")],
         f"tow3d sample: error: {tmp_path / 'a.jpg'}: unknown output extension '.jpg'; expected one of .png"),
        (["sample", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "a.obj")],
         f"tow3d sample: error: {tmp_path / 'none.pt'}: no such model file"),
    ]
    for argv, msg in cases:
        code, _, last = run(argv, capsys)
        assert (code, last) == (2, msg), argv
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:3000])
    code, _, last = run(["sample", "--checkpoint", str(bad), "--out", str(tmp_path / "a.obj")], capsys)
    assert (code, last) == (2, f"tow3d sample: error: {bad}: corrupt or truncated model file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.pt"]  # no output, no temporary file


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    import tow3d_warp.export as ex

    def boom(*a, **k):
        (a[0]).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(ex, "_write_trimesh", boom)
    with pytest.raises(OSError, match="disk full"):
        write_mesh(tmp_path / "m.obj", torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), None)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "x.png") as tmp:
            tmp.write_bytes(b"x")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []


def test_train_cli_and_resume(tmp_path, capsys):
    pytest.importorskip("tow3d_warp.data.procedural")
    out = tmp_path / "run"
    cfg = sum((["--config", f"{k}={v}"] for k, v in TINY.items()), [])
    small = sum((["--set", f"{k}={v}"] for k, v in dict(pool_surface=1024, pool_uniform=512, n_near=128, n_far=64,
                                                        n_eikonal=32, n_color=64, log_every=2, warmup=2).items()), [])
    base = ["train", "--category", "table", "--procedural", "2", "--no-sweethome", "--out", str(out), "--batch", "2",
            "--checkpoint-every", "2", "--no-progress", *cfg, *small]
    code, stdout, _ = run(base + ["--steps", "4"], capsys)
    assert code == 0 and "4 steps" in stdout
    code, stdout, _ = run(base + ["--steps", "6", "--resume"], capsys)
    assert code == 0 and "6 steps" in stdout
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6]
    m = load_model(out / "model.pt")
    assert m.metadata["steps"] == 6 and m.shape_names == ("table-seed0", "table-seed1")
    code, _, last = run(["train", "--category", "sofa"], capsys)
    assert (code, last) == (2, "tow3d train: error: unknown category 'sofa' (choose from chair, table, car)")
    code, _, last = run(["train", "--category", "car", "--resume", "--out", str(tmp_path / "x"), "--no-sweethome"],
                        capsys)
    assert (code, last) == (2, f"tow3d train: error: {tmp_path / 'x' / 'checkpoint.pt'}: no checkpoint to resume from")
