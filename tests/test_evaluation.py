"""The evaluation: metrics against independent references, the shipped suite against the shipped models, and
`tow3d eval` end to end on the CPU (a tiny selection), its resume and its refusals of bad input."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tow3d_warp.edit import EditConfig
from tow3d_warp.edit_cli import check_task, load_task
from tow3d_warp.evaluation import metrics_image as mi
from tow3d_warp.evaluation.cli import eval_main
from tow3d_warp.data.procedural import handle_points, params_from_dict
from tow3d_warp.evaluation.suite import BOUND, GT_MAX_SNAP, PARTS, SIZES, find_parts, load_suite


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _images(seed=0, b=3, h=40, w=48, noise=0.1):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    return a, (a + noise * torch.randn(a.shape, generator=g, dtype=torch.float64)).clamp(0, 1)


# --------------------------------------------------------------------------------------------------------------
# image metrics against independent references


def test_psnr_matches_torchmetrics_and_skimage():
    tm = pytest.importorskip("torchmetrics.functional.image")
    skm = pytest.importorskip("skimage.metrics")
    a, b = _images()
    ours = mi.psnr(a, b)
    for i in range(a.shape[0]):
        # torchmetrics returns float32
        assert float(ours[i]) == pytest.approx(float(tm.peak_signal_noise_ratio(a[i], b[i], data_range=1.0)),
                                               rel=1e-6)
        assert float(ours[i]) == pytest.approx(skm.peak_signal_noise_ratio(a[i].numpy(), b[i].numpy(),
                                                                           data_range=1.0), abs=1e-9)
    assert float(mi.psnr(a, a)[0]) == pytest.approx(100.0)  # identical images: capped


def test_ssim_matches_skimage_and_torchmetrics():
    tm = pytest.importorskip("torchmetrics.functional.image")
    skm = pytest.importorskip("skimage.metrics")
    a, b = _images(1, h=37, w=52)
    ours = mi.ssim(a, b)
    for i in range(a.shape[0]):
        ref = skm.structural_similarity(a[i].permute(1, 2, 0).numpy(), b[i].permute(1, 2, 0).numpy(),
                                        gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                        data_range=1.0, channel_axis=2)
        assert float(ours[i]) == pytest.approx(ref, abs=1e-10)
    # torchmetrics reflect-pads and averages over the border windows too: our "reflect" variant is that
    ref = tm.structural_similarity_index_measure(a, b, data_range=1.0, reduction="none")
    torch.testing.assert_close(mi.ssim(a, b, padding="reflect"), ref.double(), atol=1e-9, rtol=0)
    assert torch.allclose(mi.ssim(a, a), torch.ones(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="smaller than the 11x11 window"):
        mi.ssim(a[:, :, :8], b[:, :, :8])
    with pytest.raises(ValueError, match="differ in shape"):
        mi.psnr(a, b[:, :, :20])


def test_frechet_distance_matches_scipy_sqrtm():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    rng = np.random.default_rng(0)
    for n1, n2, d in ((50, 70, 8), (20, 30, 64), (9, 40, 200)):
        a = rng.normal(size=(n1, d))
        b = 1.3 * rng.normal(size=(n2, d)) + 0.2
        m1, s1 = mi.gaussian_stats(a)
        m2, s2 = mi.gaussian_stats(b)
        np.testing.assert_allclose(m1, a.mean(0))
        np.testing.assert_allclose(s1, np.cov(a, rowvar=False))
        covmean = scipy_linalg.sqrtm(s1 @ s2).real
        ref = float(((m1 - m2) ** 2).sum() + np.trace(s1 + s2 - 2 * covmean))
        assert mi.frechet_distance(m1, s1, m2, s2) == pytest.approx(ref, rel=1e-6)
        assert mi.frechet_distance_features(a, b) == pytest.approx(ref, rel=1e-6)
    assert mi.frechet_distance_features(a, a) == pytest.approx(0.0, abs=1e-6)
    # two 1-D Gaussians: (m1 - m2)^2 + (s1 - s2)^2
    assert mi.frechet_distance([0.0], [[4.0]], [1.0], [[9.0]]) == pytest.approx(1.0 + 1.0)


def test_effnet_perceptual_and_embedding():
    net = mi.EffNetPerceptual(64)
    a, b = _images(2, b=2, h=64, w=64, noise=0.05)
    _, c = _images(2, b=2, h=64, w=64, noise=0.3)
    d_ab, d_ac = net.distance(a, b), net.distance(a, c)
    assert torch.equal(net.distance(a, a), torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(d_ab, net.distance(b, a))
    assert (d_ab > 0).all() and (d_ac > d_ab).all() and (d_ac < 4).all()
    # the FD embedding is the semantic loss encoder's: extract_features(x).mean((2, 3))
    torch.testing.assert_close(net.embed(a.float()), net.encoder(a.float()), atol=1e-5, rtol=1e-5)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_lpips_and_fid_hooks(tmp_path):
    with pytest.raises(mi.WeightsError, match="LPIPS weights file not found"):
        mi.LpipsAlex(tmp_path / "none.pth")
    g = torch.Generator().manual_seed(0)
    sd = {}
    for (cin, cout, k, _, _), idx in zip(mi._ALEX, mi._ALEX_INDEX):
        sd[f"features.{idx}.weight"] = 0.05 * torch.randn(cout, cin, k, k, generator=g)
        sd[f"features.{idx}.bias"] = torch.zeros(cout)
    for i, c in enumerate(mi._ALEX):
        sd[f"lin{i}.model.1.weight"] = torch.rand(1, c[1], 1, 1, generator=g)
    torch.save(sd, tmp_path / "lpips.pth")
    lp = mi.LpipsAlex(tmp_path / "lpips.pth")
    a, b = _images(3, b=2, h=64, w=64)
    assert torch.equal(lp.distance(a, a), torch.zeros(2, dtype=torch.float64))
    assert (lp.distance(a, b) > 0).all()
    del sd["lin4.model.1.weight"]
    torch.save(sd, tmp_path / "partial.pth")
    with pytest.raises(mi.WeightsError, match=r"missing LPIPS-AlexNet weight 'lin4.model.1.weight'"):
        mi.LpipsAlex(tmp_path / "partial.pth")

    class Feat(torch.nn.Module):
        def forward(self, x: torch.Tensor, return_features: bool = False) -> torch.Tensor:
            return torch.nn.functional.adaptive_avg_pool2d(x, 2).flatten(1) / 255.0

    torch.jit.save(torch.jit.script(Feat()), str(tmp_path / "fid.pt"))
    fid = mi.TorchScriptFeatures(tmp_path / "fid.pt")
    f = fid.embed(a.float())
    assert f.shape == (2, 12)
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(mi.WeightsError, match="not a TorchScript file"):
        mi.TorchScriptFeatures(tmp_path / "bad.pt")


# --------------------------------------------------------------------------------------------------------------
# the shipped suite


@pytest.fixture(scope="module")
def suite():
    return load_suite("default")


def test_default_suite_contents(suite):
    m = suite.manifest
    assert m["version"] == suite.version and m["digest"] == suite.digest
    ids = suite.ids()
    assert len(ids) == len(set(ids))
    for t in suite.tasks:
        task = load_task(t.path)  # exactly what `tow3d edit --task` reads
        assert check_task(task) == task and task["id"] == t.id and "method" not in task
        assert len(task["handles"]) == len(task["targets"]) in (1, 2, 3)
        assert all(abs(x) <= BOUND for p in task["targets"] for x in p)
        if t.kind == "drag":
            assert len(task["handles"]) in (1, 2)
            d = [float(np.linalg.norm(np.subtract(q, p))) for p, q in zip(task["handles"], task["targets"])]
            assert d == pytest.approx([SIZES[t.size]] * len(d), abs=2e-5)
        else:
            # one handle on every part the parameter moves, each target its handle plus that point's true motion
            g = t.ground_truth
            src = params_from_dict(t.category, g["source"]["params"])
            new = params_from_dict(t.category, g["edited"]["params"])
            h_true, t_true = handle_points(t.category, src, g["param"]), handle_points(t.category, new, g["param"])
            assert len(task["handles"]) == len(h_true) and t.n_handles == len(h_true)
            np.testing.assert_allclose(g["handles_true"], h_true, atol=6e-6)
            np.testing.assert_allclose(np.subtract(task["targets"], task["handles"]), np.subtract(t_true, h_true),
                                       atol=1.2e-5)
            assert np.linalg.norm(np.subtract(task["handles"], h_true), axis=1).max() <= GT_MAX_SNAP
    for cat in ("chair", "table", "car"):
        by = lambda split, kind, cat=cat: [t for t in suite.tasks if t.category == cat and t.split == split
                                           and t.kind == kind]
        assert len(by("tune", "drag")) == 8 and len(by("heldout", "drag")) == 4
        assert len(by("tune", "ground-truth")) == 2 and len(by("heldout", "ground-truth")) == 1
        seeds = m["seeds"][cat]
        assert not set(seeds["tune"]) & set(seeds["heldout"])
        assert {t.task["seed"] for t in by("tune", "drag")} <= set(seeds["tune"])
        assert {t.task["seed"] for t in by("heldout", "drag")} <= set(seeds["heldout"])
        gt_seeds = {s: {t.ground_truth["procedural_seed"] for t in by(s, "ground-truth")} for s in ("tune", "heldout")}
        assert not gt_seeds["tune"] & gt_seeds["heldout"]
        sizes = {t.size for t in by("tune", "drag")}
        assert sizes == {"small", "medium", "large"}
        assert any(t.n_handles == 2 for t in by("tune", "drag")) and any(t.n_handles == 1 for t in by("tune", "drag"))
    assert set(m["splits"]["tune"]) | set(m["splits"]["heldout"]) == set(ids)


def test_suite_handles_on_the_shipped_models(suite):
    """Fails when a model change moved the meshes away from the suite's handles: rebuild the suite then
    (python -m tow3d_warp.evaluation.suite --rebuild). While a category's model file is the one the suite was built
    from (same sha256) its meshes can only move through code changes, so a sample is checked (the drag tasks of
    the first tune and held-out seeds and the first ground-truth task); for a changed model file every task is."""
    from tow3d_warp.evaluation.suite import _sha256
    from tow3d_warp.geometry import closest_points_on_mesh
    from tow3d_warp.models import load_default, model_path

    tol = EditConfig().snap_tolerance
    worst, checked = {}, []
    for cat in ("chair", "table", "car"):
        tasks = [t for t in suite.tasks if t.category == cat]
        if _sha256(model_path(cat)) == suite.manifest["models"][cat]["sha256"]:
            seeds = suite.manifest["seeds"][cat]
            keep = {seeds["tune"][0], seeds["heldout"][0]}
            gt = next(t.id for t in tasks if t.kind == "ground-truth")
            tasks = [t for t in tasks if (t.kind == "drag" and t.task["seed"] in keep) or t.id == gt]
        model = load_default(cat)
        meshes, parts = {}, {}
        for t in tasks:
            key = t.task["seed"] if t.kind == "drag" else t.id
            if key not in meshes:
                if t.kind == "drag":
                    meshes[key] = model.mesh(t.task["seed"])
                    parts[key] = find_parts(cat, meshes[key].verts, meshes[key].faces)
                else:
                    lat = t.load_latent()
                    with torch.no_grad():
                        meshes[key] = model.generator.mesh(lat["ws_geo"], lat["ws_tex"])
            mesh = meshes[key]
            _, dist, _ = closest_points_on_mesh(torch.tensor(t.handles), mesh.verts, mesh.faces)
            worst[t.id] = float(dist.max())
            checked.append(t.id)
            if t.kind == "drag":  # handles are mesh vertices (up to the JSON's rounding) found by the suite's rules
                names = [p for p in t.task["tags"] if p in PARTS[cat]]
                np.testing.assert_allclose(t.handles, [parts[key][p] for p in names], atol=1e-5)
    bad = {k: round(v, 4) for k, v in worst.items() if v > tol}
    assert not bad, (f"handles farther than the snap tolerance {tol} from the shipped models' meshes: {bad}; "
                     f"rebuild the suite: python -m tow3d_warp.evaluation.suite --rebuild")
    assert len(checked) >= 3 * 5


# --------------------------------------------------------------------------------------------------------------
# tow3d eval end to end


def _args(out, *extra):
    return ["--suite", "default", "--tasks", "car-t01", "--methods", "drag3d,tow3d", "--max-iters", "2",
            "--views", "2", "--render-res", "48", "--surface-points", "1500", "--fd-samples", "3",
            "--preview-res", "64", "--set", "n_structure=32", "--set", "view_resolution=64", "--no-progress",
            "--threads", "1", "--out", str(out), *extra]


def test_eval_end_to_end_resume_and_report(tmp_path, capsys, monkeypatch):
    from scipy.spatial import cKDTree

    from tow3d_warp.evaluation import runner as runner_mod
    from tow3d_warp.metrics import sample_surface
    from tow3d_warp.models import load_default

    out = tmp_path / "rep"
    # 1) interrupted after the first entry: it is kept, the run says how to go on
    real = runner_mod._Runner.run_one
    calls = {"n": 0}

    def flaky(self, ctx, method, bar=None):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, ctx, method, bar)

    monkeypatch.setattr(runner_mod._Runner, "run_one", flaky)
    assert eval_main(_args(out)) == 130
    assert "interrupted; 1 entries kept" in capsys.readouterr().err
    first = json.loads((out / "results.json").read_text())
    assert list(first["entries"]) == ["car-t01/drag3d"]
    monkeypatch.setattr(runner_mod._Runner, "run_one", real)

    # 2) resumed: only the missing entry runs
    assert eval_main(_args(out)) == 0
    err = capsys.readouterr().err
    assert "2 (task, method) entries selected, 1 already done, 1 to run" in err
    res = json.loads((out / "results.json").read_text())
    assert set(res["entries"]) == {"car-t01/drag3d", "car-t01/tow3d"}
    import scipy
    import trimesh
    import warp

    assert res["runs"][1]["versions"] == {"warp-lang": warp.__version__, "torch": torch.__version__,
                                          "numpy": np.__version__, "scipy": scipy.__version__,
                                          "trimesh": trimesh.__version__}
    # the engine's commit, as git has it for this checkout (None outside one)
    import subprocess

    head = subprocess.run(["git", "-C", str(Path(__file__).parents[1]), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    engine = res["runs"][1]["engine"]
    if head.returncode == 0:
        assert re.fullmatch(r"[0-9a-f]{12}(\+dirty)?", engine) and head.stdout.startswith(engine[:12]), engine
    assert res["entries"]["car-t01/drag3d"] == first["entries"]["car-t01/drag3d"]
    assert [r["ran"] for r in res["runs"]] == [1, 1] and res["runs"][0]["interrupted"]

    # 3) nothing left to run
    assert eval_main(_args(out)) == 0
    assert "2 already done, 0 to run" in capsys.readouterr().err
    again = json.loads((out / "results.json").read_text())
    assert again["entries"] == res["entries"] and len(again["runs"]) == 3 and again["runs"][2]["ran"] == 0

    model = load_default("car")
    orig = model.mesh(json.loads((Path(load_suite().root) / "tasks" / "car-t01.json").read_text())["seed"])
    pb = sample_surface(orig.verts.double(), orig.faces, 1500, seed=0)[0].numpy()
    for method in ("drag3d", "tow3d"):
        e = res["entries"][f"car-t01/{method}"]
        # ToW3D's far-field hold and metric keep the drag short in 2 iterations: the retry ladder runs 2 more with
        # the metric weakened, 2 with the hold alone, then 2 without either
        retry = method == "tow3d"
        assert e["status"] == "ok" and e["max_iters"] == 2 and e["reached"] is False
        assert e["iterations"] == (8 if retry else 2) and e["hold_retry_at"] == (2 if retry else None)
        assert e["hold_retries_at"] == ([2, 4, 6] if retry else [])
        assert e["initial_distances"] == pytest.approx([SIZES[e["size"]]], abs=1e-4)
        assert e["final_max_distance"] < e["initial_distances"][0]
        assert e["wall_time_s"] > 0 and len(e["image"]["per_view"]["psnr"]) == 2
        assert 0 < e["image"]["ssim"] <= 1 and e["image"]["psnr"] > 10 and e["image"]["effnet_perceptual"] >= 0
        assert e["edited_mesh"]["faces"] > 0
        # the mesh metrics, recomputed independently with scipy from the saved latent
        lat = torch.load(out / "latents" / f"car-t01__{method}.pt", weights_only=True)
        with torch.no_grad():
            edited = model.generator.mesh(lat["ws_geo"], lat["ws_tex"])
        pa = sample_surface(edited.verts.double(), edited.faces, 1500, seed=1)[0].numpy()
        dab, dba = cKDTree(pb).query(pa)[0], cKDTree(pa).query(pb)[0]
        assert e["mesh"]["chamfer_l1"] == pytest.approx(0.5 * (dab.mean() + dba.mean()), rel=1e-6)
        assert e["mesh"]["hausdorff"] == pytest.approx(max(dab.max(), dba.max()), rel=1e-6)
    report = (out / "report.md").read_text()
    assert f"warp-lang {warp.__version__}, torch {torch.__version__}, numpy {np.__version__}" in report
    over = {"n_structure": 32, "view_resolution": 64}  # _args's --set
    cd = runner_mod.edit_config_digest
    runs = "the defaults of its runs with n_structure=32, view_resolution=64"
    assert ("EditConfig per method (the digest of the configuration its edits ran with): drag3d "
            f"`{cd('drag3d', over)}` ({runs}), structure-only `{cd('structure-only', over)}` ({runs}), semantic-only "
            f"`{cd('semantic-only', over)}` ({runs}), tow3d `{cd('tow3d', over)}` ({runs}).") in report
    for heading in ("### Table 1", "### Table 2", "### Table 3", "### Edit success", "### Verdict",
                    "EffNet-perceptual", "FD-EffNet", "Goals of the issue", "| Car |",
                    "### Paired differences, ToW3D − Drag3D (tuning split)", "| reached | all tasks, 1 |"):
        assert heading in report
    figs = out / "report_figures"
    for name in ("qualitative_tune.png", "bars_tune_psnr.png", "bars_tune_fd_effnet.png", "bars_tune_hausdorff.png",
                 "bars_tune_reached.png", "paired_tune.png"):
        assert (figs / name).stat().st_size > 1000 and f"report_figures/{name}" in report
    # the report alone, from results.json, to another place
    assert eval_main(_args(out, "--report-only", "--report", str(tmp_path / "docs" / "RESULTS.md"))) == 0
    assert (tmp_path / "docs" / "RESULTS_figures" / "qualitative_tune.png").is_file()
    # another max_iters into the same folder is refused
    assert eval_main(_args(out)[:-2] + ["--out", str(out), "--max-iters", "3"]) == 2
    err = capsys.readouterr().err
    assert "was written with other settings (max_iters 2 there, 3 here)" in err
    # so is a resume after a change of the engine's EditConfig defaults (not only of --set overrides)
    digest = runner_mod.edit_defaults_digest
    was = digest("drag3d")
    import tow3d_warp.edit as edit_mod

    ran_with, engine_config = cd("tow3d", over), edit_mod.EditConfig
    # another default of a field only ToW3D reads
    import dataclasses

    other = dataclasses.make_dataclass("EditConfig", [("shove_balance", str, dataclasses.field(default="sum"))],
                                       bases=(engine_config,), frozen=True)
    monkeypatch.setattr(edit_mod, "EditConfig", other)
    assert cd("tow3d", over) != ran_with
    assert eval_main(_args(out)) == 2
    assert (f"its tow3d entries were computed with another EditConfig (digest {ran_with}; this run's, the engine's "
            f"defaults with its --set overrides, is {cd('tow3d', over)}); use another --out" in capsys.readouterr().err)
    # ... while the report alone, which runs no edit, is still written from it
    assert eval_main(_args(out, "--report-only")) == 0
    monkeypatch.setattr(edit_mod, "EditConfig", engine_config)
    # so is a resume with an override that ToW3D reads (its entry ran without it) ...
    assert eval_main(_args(out, "--set", f"far_metric={0.0 if EditConfig().far_metric else 0.1}")) == 2
    assert (f"its tow3d entries were computed with another EditConfig (digest {cd('tow3d', over)}; this run's, "
            f"the engine's defaults with its --set overrides, is {cd('tow3d', {**over, 'far_metric': 0.0})})"
            if EditConfig().far_metric else
            f"its tow3d entries were computed with another EditConfig (digest {cd('tow3d', over)}; this run's, "
            f"the engine's defaults with its --set overrides, is {cd('tow3d', {**over, 'far_metric': 0.1})})"
            ) in capsys.readouterr().err
    # the digest follows the defaults; a field only ToW3D reads (shove_balance) changes ToW3D's digest alone
    import tow3d_warp.edit as edit_mod

    real_config = edit_mod.EditConfig
    both = {m: digest(m) for m in ("drag3d", "structure-only", "semantic-only", "tow3d")}
    assert both["drag3d"] == both["semantic-only"] and both["tow3d"] != was
    monkeypatch.setattr(edit_mod, "EditConfig", lambda: real_config(lr_boost=1.0))
    assert all(digest(m) != both[m] for m in both)
    monkeypatch.setattr(edit_mod, "EditConfig", lambda: real_config(shove_balance="sum"))
    assert [digest(m) == both[m] for m in both] == [True, True, True, False]
    # the far-field hold is the structure module's (ToW3D and structure-only), and its fields count only when it is on

    def digests(**kw):
        monkeypatch.setattr(edit_mod, "EditConfig", lambda: real_config(**kw))
        return [digest(m) for m in both]

    # (with the metric off: it reads the hold's points and radius too)
    on, off = digests(hold_weight=50.0, far_metric=0.0), digests(hold_weight=0.0, far_metric=0.0)
    assert [a == b for a, b in zip(on, off)] == [True, False, True, False]
    assert off[1] == off[0]  # with the hold and the metric off, structure-only reads what Drag3D reads
    assert digests(hold_weight=0.0, far_metric=0.0, hold_radius=0.2, hold_decay=1.0) == off
    assert [a == b for a, b in zip(digests(hold_weight=50.0, far_metric=0.0, hold_radius=0.2), on)] == [
        True, False, True, False]
    # the far-field metric likewise: the structure module's, and left out of every digest while it is 0 (off), so
    # adding it kept every earlier entry; on by default (with its empty-space rows) since the twenty-third session,
    # at 0.3 since the twenty-sixth
    assert real_config().far_metric == 0.3 and real_config().far_metric_empty == 0.1
    no_metric = digests(far_metric=0.0)
    assert [a == b for a, b in zip(no_metric, both.values())] == [True, False, True, False]
    # with the hold off but the metric on, the hold's points and radius still count: the metric's far field reads them
    metric_only = digests(hold_weight=0.0)
    assert [a == b for a, b in zip(digests(hold_weight=0.0, hold_radius=0.2), metric_only)] == [
        True, False, True, False]
    # its empty-space rows: inert while the metric is off, the structure module's when it is on
    assert digests(far_metric=0.0, far_metric_empty=0.3, far_metric_empty_points=10) == no_metric
    assert [a == b for a, b in zip(digests(far_metric_empty=0.0), both.values())] == [True, False, True, False]
    monkeypatch.setattr(edit_mod, "EditConfig", real_config)
    assert digest("drag3d") == was

    # 4) the two methods' entries as if run in two processes, merged back into one folder
    import shutil

    parts = {}
    for method in ("drag3d", "tow3d"):
        d = tmp_path / f"part_{method}"
        shutil.copytree(out, d)
        other = "tow3d" if method == "drag3d" else "drag3d"
        for f in d.rglob(f"car-t01__{other}.*"):  # each part holds only its own entry's files
            f.unlink()
        part = json.loads((d / "results.json").read_text())
        part["entries"] = {k: e for k, e in part["entries"].items() if k.endswith("/" + method)}
        if method == "tow3d":  # another run history: a run of its own first, the entry's index shifted
            part["runs"] = [{"started": "elsewhere", "ran": 0}] + part["runs"]
            part["entries"]["car-t01/tow3d"]["run"] += 1
        (d / "results.json").write_text(json.dumps(part))
        parts[method] = d
    merged = tmp_path / "merged"
    (merged / "latents").mkdir(parents=True)
    (merged / "latents" / "car-t01__tow3d.pt").write_bytes(b"leftover of an interrupted run")
    merge = lambda *dirs: eval_main(_args(merged)[:-2] + ["--out", str(merged)]  # noqa: E731
                                    + [x for d in dirs for x in ("--merge-from", str(d))])
    assert merge(parts["drag3d"], parts["tow3d"], parts["tow3d"]) == 0
    assert "2 entries merged from 3 folder(s), 2 in all" in capsys.readouterr().out
    m = json.loads((merged / "results.json").read_text())
    assert len(m["runs"]) == 2  # only the runs the two entries came from
    for key, e in again["entries"].items():
        got = m["entries"][key]
        assert {k: v for k, v in got.items() if k != "run"} == {k: v for k, v in e.items() if k != "run"}
        assert m["runs"][got["run"]] == again["runs"][e["run"]]
    for method in ("drag3d", "tow3d"):  # each entry's files, the stale one replaced
        for sub, ext in (("latents", "pt"), ("renders", "pt"), ("previews", "png")):
            f = f"{sub}/car-t01__{method}.{ext}"
            assert (merged / f).read_bytes() == (out / f).read_bytes(), f
    assert (merged / "renders" / "car-t01__original.pt").is_file() and (merged / "report.md").is_file()
    # merging again, or the folder into itself, adds nothing (no entries, no runs)
    assert merge(parts["tow3d"], merged) == 0
    assert "0 entries merged from 2 folder(s), 2 in all" in capsys.readouterr().out
    assert json.loads((merged / "results.json").read_text())["runs"] == m["runs"]
    assert m["settings"]["edit_defaults"] == {"drag3d": digest("drag3d"), "tow3d": digest("tow3d")}
    # the defaults digest is per method: a folder whose ToW3D entries come from other defaults is refused for
    # them, and gives its Drag3D entry with --methods drag3d
    stale = tmp_path / "stale"
    shutil.copytree(out, stale)
    st = json.loads((stale / "results.json").read_text())
    st["settings"]["edit_defaults"] = "f" * 12  # one digest for all, as files before the per-method digests
    for k in ("edit_config", "edit_overrides"):  # ... which recorded no configuration per method either
        del st["settings"][k]
    (stale / "results.json").write_text(json.dumps(st))
    fresh = tmp_path / "fresh"

    def merge_into(target, methods, *dirs):
        args = _args(target)
        args[args.index("--methods") + 1] = methods
        return eval_main(args + [x for d in dirs for x in ("--merge-from", str(d))])

    unknown = ("not known: written before the results recorded the defaults' digest, or with --set overrides under "
               "other defaults than this engine's")  # (its --set overrides under defaults not this engine's)
    assert merge_into(fresh, "drag3d,tow3d", parts["tow3d"], stale) == 2
    assert (f"{stale / 'results.json'}: its tow3d entries were computed with another EditConfig ({unknown}) than "
            f"those in {parts['tow3d'] / 'results.json'} (digest {cd('tow3d', over)})" in capsys.readouterr().err)
    assert not (fresh / "results.json").exists()
    assert merge_into(fresh, "tow3d", parts["tow3d"]) == 0
    assert merge_into(fresh, "drag3d,tow3d", stale) == 2
    assert (f"{stale / 'results.json'}: its tow3d entries were computed with another EditConfig ({unknown}) than "
            f"those in {fresh / 'results.json'} (digest {cd('tow3d', over)})" in capsys.readouterr().err)
    assert merge_into(fresh, "drag3d", stale) == 0
    assert "1 entries merged from 1 folder(s), 2 in all" in capsys.readouterr().out
    assert json.loads((fresh / "results.json").read_text())["settings"]["edit_defaults"] == {
        "drag3d": "f" * 12, "tow3d": digest("tow3d")}
    # other results, other settings, another model: refused, nothing written
    before = (merged / "results.json").read_text()
    bad = json.loads((parts["tow3d"] / "results.json").read_text())
    bad["entries"]["car-t01/tow3d"]["iterations"] = 99
    (parts["tow3d"] / "results.json").write_text(json.dumps(bad))
    assert merge(parts["tow3d"]) == 2
    assert "entry 'car-t01/tow3d' is in" in capsys.readouterr().err
    bad["models"]["car"] = "0" * 64
    (parts["tow3d"] / "results.json").write_text(json.dumps(bad))
    assert merge(parts["tow3d"]) == 2
    assert "its car entries come from another car model (sha256 000000000000" in capsys.readouterr().err
    bad["settings"]["max_iters"] = 7
    (parts["tow3d"] / "results.json").write_text(json.dumps(bad))
    assert merge(parts["tow3d"]) == 2
    err = capsys.readouterr().err
    assert "was run with other settings than" in err and "(differ: max_iters)" in err
    bad["settings"]["max_iters"] = 2
    for k in ("edit_defaults", "edit_config", "edit_overrides"):  # a folder from before the digest was recorded
        del bad["settings"][k]
    (parts["tow3d"] / "results.json").write_text(json.dumps(bad))
    assert merge(parts["tow3d"]) == 2
    assert ("its tow3d entries were computed with another EditConfig (not known: written before the results "
            "recorded the defaults' digest, or with --set overrides under other defaults than this engine's) than "
            "those in") in capsys.readouterr().err
    assert (merged / "results.json").read_text() == before
    assert merge(tmp_path / "nope") == 2
    assert f"--merge-from {tmp_path / 'nope'}: no results.json there" in capsys.readouterr().err
    # the report needs the run's settings (it recomputes FD from the renders at them)
    assert eval_main(_args(merged, "--report-only", "--views", "3")) == 2
    assert "was run with other settings (n_views 2 there, 3 here); give the run's flags" in capsys.readouterr().err


def test_eval_ground_truth_task(tmp_path):
    out = tmp_path / "gt"
    args = _args(out)
    args[args.index("car-t01")] = "car-gt01"
    args[args.index("drag3d,tow3d")] = "drag3d"
    args[args.index("--max-iters") + 1] = "1"
    assert eval_main(args) == 0
    e = json.loads((out / "results.json").read_text())["entries"]["car-gt01/drag3d"]
    g = e["ground_truth"]
    for k in ("intended_fit", "original_fit", "intended_true", "original_true"):
        assert g[f"chamfer_to_{k}"] > 0
    # after one step the result is still (nearly) the start: nearer the original fit than the intended one
    assert g["chamfer_to_original_fit"] < g["chamfer_to_intended_fit"] and g["closer_to_intended_fit"] is False
    assert g["chamfer_original_fit_to_intended_fit"] > 0
    report = (out / "report.md").read_text()
    assert "### Ground-truth tasks" in report and "| car-gt01 | *references* | 1 handle | original fit" in report


@pytest.mark.parametrize("flags, message", [
    (["--methods", "drag3d,foo"], "unknown method 'foo' (choose from drag3d, structure-only, semantic-only, tow3d)"),
    (["--categories", "sofa"], "unknown category 'sofa' (choose from chair, table, car)"),
    (["--suite", "nope"], "unknown suite 'nope' (shipped suites: default; or give a folder holding manifest.json)"),
    (["--split", "test"], "unknown split 'test' (choose from tune, heldout, all)"),
    (["--tasks", "chair-zz"], ("no task of suite 'default' matches --split all --categories chair,table,car "
                               "--tasks chair-zz")),
    (["--limit", "0"], "limit must be an integer >= 1, got 0"),
    (["--render-res", "16"], "render_resolution must be an integer >= 32, got 16"),
    (["--set", "bogus=1"], "--set expects KEY=VALUE with KEY an EditConfig field"),
    (["--device", "meta"], "--device meta: only cpu and cuda devices are supported"),
])
def test_eval_bad_input(tmp_path, capsys, flags, message):
    assert eval_main(["--out", str(tmp_path / "o"), "--no-progress", *flags]) == 2
    err = capsys.readouterr().err
    assert f"tow3d eval: error: {message}" in err and "usage: tow3d eval" in err
    assert not (tmp_path / "o" / "results.json").exists()


def test_eval_unwritable_out_and_missing_weights(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert eval_main(["--out", str(f), "--tasks", "car-t01"]) == 2
    assert f"tow3d eval: error: --out {f}: is a file, not a folder" in capsys.readouterr().err
    assert eval_main(["--out", str(f / "sub"), "--tasks", "car-t01"]) == 2
    assert f"tow3d eval: error: --out {f / 'sub'}: cannot create the folder (Not a directory)" in \
        capsys.readouterr().err
    missing = tmp_path / "lpips.pth"
    assert eval_main(["--out", str(tmp_path / "o"), "--tasks", "car-t01", "--lpips-weights", str(missing)]) == 2
    assert f"tow3d eval: error: {missing}: LPIPS weights file not found" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.json").exists()
    assert eval_main(["--out", str(tmp_path / "none"), "--report-only"]) == 2
    assert "no results file (run `tow3d eval` with this --out first)" in capsys.readouterr().err


def test_suite_task_runs_with_tow3d_edit(suite, tmp_path, capsys):
    """A suite task file is a `tow3d edit --task` file."""
    from tow3d_warp.edit_cli import edit_main

    t = next(t for t in suite.tasks if t.id == "car-t01")
    rc = edit_main(["--task", str(t.path), "--method", "drag3d", "--max-iters", "1", "--no-progress", "--no-png",
                    "--out", str(tmp_path / "e.usdc")])
    assert rc == 0, capsys.readouterr()
    assert "handle 0: distance 0.0300 ->" in capsys.readouterr().out
    assert math.isfinite(t.displacement)


def test_success_table_keeps_devices_apart():
    """Wall times of entries from different devices are reported per device, never averaged together."""
    from types import SimpleNamespace

    from tow3d_warp.evaluation.report import _Report

    def entry(task, device, wall, per_it):
        return {"task": task, "method": "tow3d", "split": "tune", "kind": "drag", "category": "chair",
                "size": "small", "status": "ok", "reached": True, "final_max_distance": 0.001,
                "target_surface_distances": [0.001], "iterations": 10, "wall_time_s": wall,
                "time_per_iteration_s": per_it, "device": device}

    store = SimpleNamespace(entries={"a/tow3d": entry("a", "cpu", 30.0, 3.0), "b/tow3d": entry("b", "cuda:0", 1.0, 0.1),
                                     "c/tow3d": entry("c", "cuda:0", 3.0, 0.3)})
    rep = _Report(store, SimpleNamespace(out="."), None, None, None)
    row = rep.success_table("tune")[2]
    assert "cpu 30.0; cuda:0 2.0" in row and "cpu 3.00; cuda:0 0.20" in row
    store.entries.pop("a/tow3d")
    row = rep.success_table("tune")[2]
    assert "| 2.0 | 0.20 |" in row and "hold retries" not in rep.success_table("tune")[0]
    # entries that record the far-field hold's retry get a column counting the retried edits
    store.entries["b/tow3d"]["hold_retry_at"] = 200
    store.entries["c/tow3d"]["hold_retry_at"] = None
    head, _, row = rep.success_table("tune")
    assert head.endswith("| iterations | hold retries | wall s / edit | s / it |")
    assert "| 10.0 | 1 | 2.0 | 0.20 |" in row


# --------------------------------------------------------------------------------------------------------------
# paired statistics of the report


def test_student_t_and_sign_test_match_scipy():
    import scipy.stats as ss

    from tow3d_warp.evaluation.stats import binomial_two_sided, student_t_cdf, student_t_ppf

    for df in (1.0, 2.0, 3.7, 7.0, 30.0, 250.0):
        for t in (-6.0, -1.3, 0.0, 0.4, 2.2, 9.0):
            assert student_t_cdf(t, df) == pytest.approx(ss.t.cdf(t, df), abs=1e-11)
        for q in (0.001, 0.025, 0.3, 0.5, 0.9, 0.975):
            assert student_t_ppf(q, df) == pytest.approx(ss.t.ppf(q, df), rel=1e-8, abs=1e-10)
    for k, n in ((0, 1), (0, 5), (3, 10), (5, 10), (7, 9), (12, 30), (30, 30)):
        assert binomial_two_sided(k, n) == pytest.approx(ss.binomtest(k, n, 0.5).pvalue, abs=1e-12)
    assert binomial_two_sided(0, 0) == 1.0
    # far tails, heavy tails and the normal limit
    for q, df in ((1e-20, 5.0), (1e-15, 1.0), (1 - 1e-12, 3.0), (0.975, 0.1)):
        assert student_t_ppf(q, df) == pytest.approx(ss.t.ppf(q, df), rel=1e-9)
    for t, df in ((-40.0, 3.0), (2.0, 1e6), (2.0, 1e9), (2.0, math.inf)):
        assert student_t_cdf(t, df) == pytest.approx(ss.t.cdf(t, df), rel=1e-8)
    assert binomial_two_sided(600, 2000) == pytest.approx(ss.binomtest(600, 2000, 0.5).pvalue, rel=1e-9)
    with pytest.raises(ValueError, match=r"^binomial_two_sided: need 0 <= k <= n, got k=4, n=3$"):
        binomial_two_sided(4, 3)
    with pytest.raises(ValueError, match=r"^student_t_ppf: q must be in \(0, 1\), got 1.0$"):
        student_t_ppf(1.0, 3.0)
    with pytest.raises(ValueError, match=r"^student_t_cdf: df must be > 0, got 0.0$"):
        student_t_cdf(1.0, 0.0)


def test_paired_difference_against_scipy_and_strata():
    import scipy.stats as ss

    from tow3d_warp.evaluation.stats import paired_difference

    rng = np.random.default_rng(3)
    a = rng.normal(20, 1, 9)
    b = a + rng.normal(0.3, 0.8, 9)
    b[4] = a[4]  # a tie
    r = paired_difference({"chair": list(b - a)}, higher_is_better=True)
    ref = ss.ttest_rel(b, a)
    ci = ref.confidence_interval(0.95)
    assert r["mean"] == pytest.approx(float(np.mean(b - a)), abs=1e-12)
    assert (r["lo"], r["hi"]) == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert r["p_t"] == pytest.approx(ref.pvalue, abs=1e-9) and r["df"] == pytest.approx(8.0)
    wins = int(((b - a) > 0).sum())
    assert (r["better"], r["worse"], r["ties"]) == (wins, 8 - wins, 1)
    assert r["p_sign"] == pytest.approx(ss.binomtest(wins, 8, 0.5).pvalue, abs=1e-12)
    # lower is better: the counts swap, the interval does not
    r2 = paired_difference({"chair": list(b - a)}, higher_is_better=False)
    assert (r2["better"], r2["worse"], r2["lo"]) == (r["worse"], r["better"], r["lo"])
    # strata: the mean of the category means, se^2 = sum s_c^2 / n_c / C^2, Welch-Satterthwaite df
    d = {"chair": [0.5, 1.5, 0.7, 1.1], "car": [-0.2, 0.1, 0.4], "table": [2.0, -1.0, 0.3, 0.9, 1.2]}
    r = paired_difference(d, higher_is_better=True)
    w = [np.var(v, ddof=1) / len(v) for v in d.values()]
    assert r["mean"] == pytest.approx(np.mean([np.mean(v) for v in d.values()]), abs=1e-12)
    assert r["se"] == pytest.approx(math.sqrt(sum(w)) / 3, rel=1e-12)
    df = sum(w) ** 2 / sum(wc ** 2 / (len(v) - 1) for wc, v in zip(w, d.values()))
    assert r["df"] == pytest.approx(df, rel=1e-12)
    assert r["hi"] - r["mean"] == pytest.approx(ss.t.ppf(0.975, df) * r["se"], rel=1e-8)
    # two strata against scipy's Welch test of d1 against -d2: same df and p, the interval halved
    d1, d2 = d["chair"], d["table"]
    r2c = paired_difference({"chair": d1, "table": d2}, higher_is_better=True)
    welch = ss.ttest_ind(d1, [-v for v in d2], equal_var=False)
    wci = welch.confidence_interval(0.95)
    assert r2c["df"] == pytest.approx(welch.df, rel=1e-10) and r2c["p_t"] == pytest.approx(welch.pvalue, rel=1e-8)
    assert (r2c["lo"], r2c["hi"]) == pytest.approx((wci.low / 2, wci.high / 2), abs=1e-9)
    with pytest.raises(ValueError, match=r"^paired_difference: non-finite differences in car$"):
        paired_difference({**d, "car": [0.1, math.nan]}, higher_is_better=True)
    # shifting one category moves the mean by shift / C and leaves the spread alone
    r3 = paired_difference({**d, "car": [v + 0.9 for v in d["car"]]}, higher_is_better=True)
    assert r3["mean"] - r["mean"] == pytest.approx(0.3) and r3["se"] == pytest.approx(r["se"])
    # a category of one task: counts and the sign test only
    r4 = paired_difference({**d, "car": [0.2]}, higher_is_better=True)
    assert r4["lo"] is None and r4["p_t"] is None and r4["n"] == 10 and r4["better"] == 9
    assert paired_difference({"chair": []}, higher_is_better=True) is None


def test_report_paired_table_and_reached_pairs(monkeypatch, tmp_path):
    """The report's paired differences are those of its own tables (same tasks, same averages), with the shapes
    as units when the suite says which tasks share a shape, lower-is-better metrics oriented, and the reached row
    counting the discordant tasks."""
    import scipy.stats as ss
    from types import SimpleNamespace

    from tow3d_warp.evaluation import report as report_mod
    from tow3d_warp.evaluation.report import _Report

    rng = np.random.default_rng(5)
    entries = {}
    for cat in ("chair", "car"):
        for i in range(4):
            task = f"{cat}-t{i}"
            for method, shift in (("drag3d", 0.0), ("tow3d", 0.6)):
                entries[f"{task}/{method}"] = {
                    "task": task, "method": method, "split": "tune", "kind": "drag", "category": cat,
                    "size": "small", "final_max_distance": 0.001, "target_surface_distances": [0.001],
                    "iterations": 10, "wall_time_s": 1.0, "time_per_iteration_s": 0.1, "device": "cpu",
                    "status": "ok", "reached": (i % 2 == 0) if method == "drag3d" else (i != 3),
                    "image": {"psnr": 18 + i + shift + float(rng.normal(0, 0.5)), "ssim": 0.8,
                              "effnet_perceptual": 0.2},
                    # ToW3D's Hausdorff lower on every task (x100: 10 + i against 10 + i + 2..3)
                    "mesh": {"hausdorff": (10 + i + (0.0 if method == "tow3d" else 2 + rng.uniform())) / 100,
                             "chamfer_l1": 0.01}}
    entries["chair-t0/tow3d"].update(status="failed", reached=False)  # not paired: out of the metric's tables
    settings = SimpleNamespace(out=".", fid_weights=None)
    rep = _Report(SimpleNamespace(entries=entries), settings, None, None, None)
    r = rep.differences("tune", "psnr")
    vals, ns = rep.table_values("tune", ["drag3d", "tow3d"], "psnr")
    assert ns == {"chair": 3, "car": 4} and r["n"] == r["tasks"] == 7  # no suite: each task is its own unit
    assert r["mean"] == pytest.approx(vals[("average", "tow3d")] - vals[("average", "drag3d")], abs=1e-12)
    psnr = lambda t, m: entries[f"{t}/{m}"]["image"]["psnr"]  # noqa: E731
    car = [psnr(f"car-t{i}", "tow3d") - psnr(f"car-t{i}", "drag3d") for i in range(4)]
    only_car = _Report(SimpleNamespace(entries={k: e for k, e in entries.items() if e["category"] == "car"}),
                       settings, None, None, None).differences("tune", "psnr")
    ci = ss.ttest_1samp(car, 0.0).confidence_interval(0.95)
    assert (only_car["lo"], only_car["hi"]) == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert rep.differences("tune", "fd_effnet") is None  # set-level: no per-task difference
    # lower is better: ToW3D's lower Hausdorff counts as better, and its interval lies below 0
    hd = rep.differences("tune", "hausdorff")
    assert (hd["task_better"], hd["task_worse"], hd["hi"] < 0) == (7, 0, True)
    assert rep.resolved(hd, False) == "ToW3D better" and rep.resolved(hd, True) == "Drag3D better"
    assert r["lo"] < 0 < r["hi"] and rep.resolved(r, True) == rep.resolved(r, False) == "not resolved"
    # reached, over every task with both entries (a failed edit did not reach): Drag3D reached t0 and t2, ToW3D
    # t0-t2 except the failed chair-t0, so ToW3D alone reached chair-t1 and car-t1, Drag3D alone chair-t0
    rp = rep.reached_pairs("tune")
    only_b, only_a = 2, 1
    assert rp == {"n": 8, "only_a": only_a, "only_b": only_b, "p": ss.binomtest(only_b, only_a + only_b).pvalue}
    # on the tasks both reached: t2 of both categories and car-t0
    rb = rep.differences("tune", "psnr", both_reached=True)
    d_car = [psnr(f"car-t{i}", "tow3d") - psnr(f"car-t{i}", "drag3d") for i in (0, 2)]
    d_chair = psnr("chair-t2", "tow3d") - psnr("chair-t2", "drag3d")
    assert rb["n"] == 3 and rb["mean"] == pytest.approx((d_chair + np.mean(d_car)) / 2, abs=1e-12)
    assert rb["lo"] is None  # one task in the chair stratum
    table = rep.paired_table("tune")
    assert table[2] == (f"| PSNR ↑ | all, 7 (7) | {r['mean']:+.3f} | [{r['lo']:+.3f}, {r['hi']:+.3f}] | "
                        f"{r['p_t']:.3f} | {r['task_better']} / {r['task_worse']} / 0 | {r['p_sign']:.3f} | "
                        "not resolved |")
    assert any(row.startswith("| HD x100 ↓ | all, 7 (7) |") and row.endswith("| 7 / 0 / 0 | 0.016 | ToW3D better |")
               for row in table)
    assert any(row.startswith(f"| PSNR ↑ | both reached, 3 (3) | {rb['mean']:+.3f} | n/a |") for row in table)
    assert table[-1] == (f"| reached | all tasks, 8 | ToW3D only {only_b}, Drag3D only {only_a} | | | | McNemar "
                         f"exact (tasks) {rp['p']:.3f} | |")
    assert rep.paired_table("heldout") == []
    verdict = "\n".join(rep.verdict("tune"))
    assert f"paired 95% CI [{hd['lo']:+.3f}, {hd['hi']:+.3f}]: ToW3D better" in verdict
    assert f"paired 95% CI [{r['lo']:+.3f}, {r['hi']:+.3f}]: **not resolved**" in verdict
    # the figure gets every row oriented so that positive = ToW3D better
    drawn = {}
    monkeypatch.setattr(report_mod, "difference_plot", lambda path, title, rows, note="": drawn.update(rows=rows))
    rep.paired_figure("tune", tmp_path, "figs")
    rows = {row[0]: row for row in drawn["rows"]}
    label, by_cat, mean, lo, hi = rows["HD x100 (Drag3D - ToW3D)"]
    assert mean == pytest.approx(-hd["mean"]) and (lo, hi) == pytest.approx((-hd["hi"], -hd["lo"])) and 0 < lo < hi
    assert all(v > 0 for vs in by_cat.values() for v in vs) and len(by_cat["chair"]) == 3
    assert rows["PSNR (ToW3D - Drag3D)"][2] == pytest.approx(r["mean"])

    # shapes as units: with the suite saying t0/t1 and t2/t3 of each category share a shape, each shape's mean
    # difference counts once
    suite = SimpleNamespace(tasks=[SimpleNamespace(id=f"{c}-t{i}", category=c, task={"seed": 10 * (i // 2)})
                                   for c in ("chair", "car") for i in range(4)])
    rep_s = _Report(SimpleNamespace(entries=entries), settings, suite, None, None)
    assert rep_s.shape_of("car-t3") == "car-seed10" and rep_s.shape_of("nope") == "nope"
    rs = rep_s.differences("tune", "psnr")
    shape_means = {"chair": [psnr("chair-t1", "tow3d") - psnr("chair-t1", "drag3d"),
                             np.mean([psnr(f"chair-t{i}", "tow3d") - psnr(f"chair-t{i}", "drag3d") for i in (2, 3)])],
                   "car": [np.mean(car[:2]), np.mean(car[2:])]}
    from tow3d_warp.evaluation.stats import paired_difference

    ref = paired_difference(shape_means, higher_is_better=True)
    assert rs["n"] == 4 and rs["tasks"] == 7
    assert (rs["mean"], rs["lo"], rs["hi"]) == pytest.approx((ref["mean"], ref["lo"], ref["hi"]), abs=1e-12)
    assert rep_s.paired_table("tune")[2].startswith("| PSNR ↑ | all, 7 (4) |")

    # Table 3, paired: a third method, structure-only, with the Hausdorff of ToW3D and Drag3D's PSNR
    assert rep.variant_pairs("tune") == []  # one pair only: the paired differences say it
    for i in range(4):
        for cat in ("chair", "car"):
            e = json.loads(json.dumps(entries[f"{cat}-t{i}/drag3d"]))
            e["method"] = "structure-only"
            e["mesh"]["hausdorff"] = entries[f"{cat}-t{i}/tow3d"]["mesh"]["hausdorff"]
            e["reached"] = i == 1
            entries[f"{cat}-t{i}/structure-only"] = e
    rep3 = _Report(SimpleNamespace(entries=entries), settings, suite, None, None)
    vp = rep3.variant_pairs("tune")
    names = ["| +SA (b) − Drag3D", "| ToW3D − Drag3D", "| ToW3D − +SA (b)"]
    assert [row.split(" | ")[0] for row in vp[2:]] == names
    hd_b = rep3.differences("tune", "hausdorff", "drag3d", "structure-only")
    assert hd_b["tasks"] == 8 and hd_b["n"] == 4  # chair-t0 is paired here: both entries are ok
    row = vp[2].split(" | ")
    assert row[1] == "8 (4)" and row[2] == "+0.00" and row[4].endswith("**b better**")
    assert row[4].startswith(f"{hd_b['mean']:+.2f} [{hd_b['lo']:+.2f}, {hd_b['hi']:+.2f}]")
    rp3 = rep3.reached_pairs("tune", "drag3d", "structure-only")  # t1 only against t0, t2: 2 / 4
    assert (rp3["only_b"], rp3["only_a"]) == (2, 4) and row[6] == f"2 / 4 (McNemar p {rp3['p']:.2f}) |"


def test_difference_plot_puts_better_tasks_right_of_the_line(tmp_path):
    from PIL import Image

    from tow3d_warp.evaluation.figures import CATEGORY_COLORS, difference_plot

    rows = [("PSNR", {"chair": [0.5, 1.0, 2.0], "car": [0.2]}, 0.9, 0.1, 1.7),
            ("HD", {"chair": [-3.0, -1.0], "table": [-2.0]}, -2.0, None, None)]
    path = difference_plot(tmp_path / "d.png", "paired", rows, note="n")
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    dark = (img.sum(-1) < 3 * 80)
    zero_x = int(np.argmax(dark[75:, :].sum(0)))  # the zero line: the longest dark column below the title
    half = img.shape[0] // 2  # row 0 above, row 1 below

    def count(rgb, sl):
        return int((np.abs(img[sl] - np.array(rgb)).sum(-1) == 0).sum())

    bottom = np.s_[half:, :]
    chair = CATEGORY_COLORS["chair"]
    assert count(chair, np.s_[70:half, zero_x + 2:]) > 20 and count(chair, np.s_[70:half, 190:zero_x - 1]) == 0
    assert count(chair, np.s_[half:, 190:zero_x - 1]) > 20 and count(chair, np.s_[half:, zero_x + 2:]) == 0
    assert count(CATEGORY_COLORS["car"], np.s_[70:half, zero_x + 2:]) > 0 and count(CATEGORY_COLORS["car"], bottom) == 0
    assert count(CATEGORY_COLORS["table"], bottom) > 0


def test_gt_drag_handles_every_moving_part():
    """A ground-truth drag has a handle on each part the parameter moves, snapped onto the given mesh, each target
    that handle plus its point's true displacement (a narrower table top: both side edges move inwards)."""
    from tow3d_warp.data.procedural import make_shape
    from tow3d_warp.evaluation.suite import gt_drag
    from tow3d_warp.geometry import closest_points_on_mesh

    shape = make_shape("table", 2)
    edit = shape.edit("top_width", shape.params.top_width - 0.1)
    tm = shape.mesh(resolution=48)
    mesh = SimpleNamespace(verts=torch.tensor(tm.vertices, dtype=torch.float32), faces=torch.tensor(tm.faces))
    handles, targets, snap = gt_drag(mesh, shape, edit)
    h_true = np.array(handle_points("table", shape.params, "top_width"))
    assert len(handles) == len(targets) == len(snap) == 2
    _, d, _ = closest_points_on_mesh(torch.tensor(handles), mesh.verts, mesh.faces)
    assert float(d.max()) < 1e-5  # on the mesh, up to the 5-decimal rounding
    np.testing.assert_allclose(snap, np.linalg.norm(np.subtract(handles, h_true), axis=1), atol=1e-5)
    assert max(snap) < 0.02
    np.testing.assert_allclose(np.subtract(targets, handles), [[-0.05, 0, 0], [0.05, 0, 0]], atol=1.2e-5)


def test_entries_are_keyed_by_the_configuration_they_ran_with(tmp_path, monkeypatch):
    """A method's entries are identified by the EditConfig its edits ran with (the engine's defaults with the
    --set overrides it reads), not by defaults and overrides apart: a run with ``--set far_metric=0.1`` has the
    digest of a later engine whose default it is, Drag3D's entries of such a run merge with Drag3D's of a run
    without it, and files from before the digest was recorded are read as this engine's defaults with their
    overrides where their defaults digest is this engine's (else: not known)."""
    import tow3d_warp.edit as edit_mod
    from tow3d_warp.evaluation import runner as R

    metric = {"far_metric": 0.2, "far_metric_empty": 0.05}  # (not the defaults)
    assert all(R.edit_config_digest(m) == R.edit_config_digest(m, {}) == R.edit_defaults_digest(m)
               for m in R.METHOD_ORDER)
    # the metric is the structure module's: ToW3D's and structure-only's configuration, not Drag3D's
    assert [R.edit_config_digest(m, metric) == R.edit_defaults_digest(m) for m in R.METHOD_ORDER] == [
        True, False, True, False]
    lr = EditConfig().lr * 2
    assert R.method_overrides("drag3d", {**metric, "lr": lr}) == {"lr": lr}
    assert R.method_overrides("tow3d", {**metric, "lr": lr}) == {**metric, "lr": lr}
    assert R.method_overrides("tow3d", {"lr": EditConfig().lr}) == {}  # an override that is the default
    # one that switches a module's fields off (inert) is named too: the hold alone
    assert R.method_overrides("tow3d", {"far_metric": 0.0}) == {"far_metric": 0.0}
    assert R.method_overrides("drag3d", {"far_metric": 0.0}) == {}
    with_metric = {m: R.edit_config_digest(m, metric) for m in R.METHOD_ORDER}
    # an engine whose defaults are those overrides gives the same digests without them
    real = edit_mod.EditConfig
    monkeypatch.setattr(edit_mod, "EditConfig", lambda **kw: real(**{**metric, **kw}))
    assert {m: R.edit_defaults_digest(m) for m in R.METHOD_ORDER} == with_metric
    monkeypatch.setattr(edit_mod, "EditConfig", real)

    # results files: a header as `tow3d eval` writes it, and one from before the per-method configuration
    def folder(name, methods, config, legacy=False):
        settings = R.EvalSettings(out=tmp_path / name, config=config).key()
        if legacy:
            settings = {k: v for k, v in settings.items() if k not in ("edit_config", "edit_overrides")}
        d = tmp_path / name
        d.mkdir()
        entries = {f"car-t01/{m}": {"task": "car-t01", "method": m, "status": "ok"} for m in methods}
        (d / "results.json").write_text(json.dumps({
            "format": R.RESULTS_FORMAT, "format_version": R.RESULTS_FORMAT_VERSION,
            "suite": {"name": "default", "digest": "s" * 64}, "models": {"car": "c" * 64}, "settings": settings,
            "runs": [], "entries": entries}))
        return d

    plain = folder("plain", ("drag3d",), {})
    tuned = folder("tuned", ("drag3d", "tow3d"), metric, legacy=True)
    header = R.ResultsStore.read(tuned / "results.json").header
    assert R.config_digest_of(header, "tow3d") == with_metric["tow3d"]
    assert R.config_digest_of(header, "drag3d") == R.edit_defaults_digest("drag3d")
    assert R.overrides_of(header, "tow3d") == metric and R.overrides_of(header, "drag3d") == {}
    # the same file after a change of the defaults that tow3d reads: its configuration is no longer known
    other = json.loads(json.dumps(header))
    other["settings"]["edit_defaults"]["tow3d"] = "0" * 12
    assert R.config_digest_of(other, "tow3d") is None
    other["settings"]["config"] = {}  # without overrides, its configuration is its defaults
    assert R.config_digest_of(other, "tow3d") == "0" * 12
    # an override of a field this engine no longer has: not known (no crash), and named as given
    gone = json.loads(json.dumps(header))
    gone["settings"]["config"] = {"no_such_field": 1}
    assert R.config_digest_of(gone, "tow3d") is None and R.overrides_of(gone, "tow3d") == {"no_such_field": 1}

    # Drag3D from the plain run, ToW3D from the tuned one: merged, with each method's configuration recorded
    store, added = R.merge_results(tmp_path / "merged", [plain, tuned])
    assert added == 2 and sorted(store.entries) == ["car-t01/drag3d", "car-t01/tow3d"]
    s = json.loads((tmp_path / "merged" / "results.json").read_text())["settings"]
    assert s["edit_config"] == {"drag3d": R.edit_defaults_digest("drag3d"), "tow3d": with_metric["tow3d"]}
    assert s["edit_overrides"] == {"drag3d": {}, "tow3d": metric}
    from tow3d_warp.evaluation.report import _config_sentence

    assert _config_sentence(store.header) == (
        " EditConfig per method (the digest of the configuration its edits ran with): drag3d "
        f"`{R.edit_defaults_digest('drag3d')}` (this engine's defaults), tow3d `{with_metric['tow3d']}` (the defaults "
        "of its runs with far_metric=0.2, far_metric_empty=0.05).")
    # entries run with overrides that are this engine's defaults say so
    monkeypatch.setattr(edit_mod, "EditConfig", lambda **kw: real(**{**metric, **kw}))
    assert _config_sentence(store.header).endswith(f"tow3d `{with_metric['tow3d']}` (this engine's defaults).")
    monkeypatch.setattr(edit_mod, "EditConfig", real)
    # two folders whose configurations cannot be known are not merged as one
    def unknown(name, config):
        d = folder(name, ("tow3d",), config, legacy=True)
        h = json.loads((d / "results.json").read_text())
        h["settings"]["edit_defaults"]["tow3d"] = "0" * 12
        (d / "results.json").write_text(json.dumps(h))
        return d

    with pytest.raises(R.EvalError, match=r"its tow3d entries were computed with another EditConfig \(not known"):
        R.merge_results(tmp_path / "unknowns", [unknown("u1", {"lr": 0.5}), unknown("u2", {"lr": 0.01})])
    assert not (tmp_path / "unknowns" / "results.json").exists()
    # ToW3D entries of another configuration are refused, naming both
    other_tow = folder("other", ("tow3d",), {"far_metric": 0.5})
    with pytest.raises(R.EvalError, match=re.escape(
            f"its tow3d entries were computed with another EditConfig (digest "
            f"{R.edit_config_digest('tow3d', {'far_metric': 0.5})}) than those in")):
        R.merge_results(tmp_path / "merged", [other_tow])


def test_merge_carries_first_attempt_entries_across_retry_only_fields(tmp_path):
    """retry_metric only acts after a first attempt that hits max_iters: its rung is out of the digest where it is
    skipped (the engines before it give the same digest), and a merge takes the entries of the configuration
    without it where their edit finished in its first attempt (marked carried_from), never the retried ones, and
    only into entries of the configuration with it."""
    from tow3d_warp.evaluation import runner as R

    assert EditConfig().retry_metric == 1.0 and EditConfig().far_metric < 1.0
    before = R.edit_config_digest("tow3d", {"retry_metric": 0.0})
    assert before != R.edit_defaults_digest("tow3d")
    # skipped rungs are inert: at or below far_metric, or with the metric off
    assert R.edit_config_digest("tow3d", {"retry_metric": EditConfig().far_metric}) == before
    assert R.edit_config_digest("tow3d", {"far_metric": 0.0, "retry_metric": 0.0}) == \
        R.edit_config_digest("tow3d", {"far_metric": 0.0})
    assert R.edit_config_digest("drag3d", {"retry_metric": 0.0}) == R.edit_defaults_digest("drag3d")

    def folder(name, config, entries):
        d = tmp_path / name
        d.mkdir()
        (d / "results.json").write_text(json.dumps({
            "format": R.RESULTS_FORMAT, "format_version": R.RESULTS_FORMAT_VERSION,
            "suite": {"name": "default", "digest": "s" * 64}, "models": {"car": "c" * 64},
            "settings": R.EvalSettings(out=d, config=config).key(), "runs": [],
            "entries": {f"{t}/{m}": {"task": t, "method": m, "status": st, "hold_retries_at": r,
                                     "hold_retry_at": r[0] if r else None, "continued_at": None, "psnr": p,
                                     "iterations": 200 * len(r) + 100, "max_iters": 200}
                        for t, m, st, r, p in entries}}))
        return d

    new = folder("new", {}, [("car-t01", "tow3d", "ok", [200], 21.0)])
    old = folder("old", {"retry_metric": 0.0}, [
        ("car-t01", "tow3d", "ok", [200], 20.0),  # retried there: run again here, not carried
        ("car-t02", "tow3d", "ok", [], 22.0), ("car-t03", "tow3d", "ok", [], 23.0),
        ("car-t04", "tow3d", "ok", [200, 400], 19.0), ("car-t05", "tow3d", "failed", [], None),
        ("car-t06", "tow3d", "ok", [], 20.5), ("car-t02", "drag3d", "ok", [], 18.0)])
    h = json.loads((old / "results.json").read_text())
    h["entries"]["car-t06/tow3d"]["continued_at"] = 200  # went on without the far-field terms: not carried
    (old / "results.json").write_text(json.dumps(h))
    store, added = R.merge_results(tmp_path / "merged", [new, old])
    assert added == 4
    assert sorted(store.entries) == ["car-t01/tow3d", "car-t02/drag3d", "car-t02/tow3d", "car-t03/tow3d"]
    assert store.entries["car-t01/tow3d"]["psnr"] == 21.0 and "carried_from" not in store.entries["car-t01/tow3d"]
    assert [store.entries[f"car-t0{i}/tow3d"]["carried_from"] for i in (2, 3)] == [before] * 2
    assert "carried_from" not in store.entries["car-t02/drag3d"]
    assert store.header["settings"]["edit_config"]["tow3d"] == R.edit_defaults_digest("tow3d")
    from tow3d_warp.evaluation.report import _carried_lines

    assert _carried_lines(store.entries.values()) == [
        f"- 2 tow3d entries were carried over from runs of configuration `{before}` (`tow3d eval --merge-from`): it "
        "differs from this one only in fields that act after a first attempt that hits max_iters (retry_metric), and "
        "these edits ended in their first attempt, so they are this configuration's too; the other entries of the "
        "method were run with it."]
    # a later entry of the configuration itself replaces a carried one (a rerun of the task)
    rerun = folder("rerun", {}, [("car-t02", "tow3d", "ok", [], 22.5)])
    store, added = R.merge_results(tmp_path / "merged2", [new, old, rerun])
    assert added == 4 and store.entries["car-t02/tow3d"]["psnr"] == 22.5
    assert "carried_from" not in store.entries["car-t02/tow3d"]
    assert store.entries["car-t03/tow3d"]["carried_from"] == before
    # the other way round (the configuration without it first) is refused, as any other configuration
    with pytest.raises(R.EvalError, match=r"its tow3d entries were computed with another EditConfig \(digest "
                                          + R.edit_defaults_digest("tow3d")):
        R.merge_results(tmp_path / "reversed", [old, new])
    assert not (tmp_path / "reversed" / "results.json").exists()
    other = folder("other", {"retry_metric": 0.0, "lr": 0.5}, [("car-t06", "tow3d", "ok", [], 20.0)])
    with pytest.raises(R.EvalError, match=r"its tow3d entries were computed with another EditConfig"):
        R.merge_results(tmp_path / "merged", [other])
