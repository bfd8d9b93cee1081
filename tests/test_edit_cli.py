"""`tow3d edit` end to end on the CPU, the USD timeline of an edit, and the CLI's refusals of bad input."""

import json

import numpy as np
import pytest
import torch
import trimesh

from tow3d_warp.cli import main
from tow3d_warp.edit import EditSession, config_for_method
from tow3d_warp.edit_cli import _write_state
from tow3d_warp.models import load_default
from tow3d_warp.timeline import TimelineWriter, read_timeline

HANDLE = None


@pytest.fixture(scope="module")
def chair():
    return load_default("chair")


@pytest.fixture(scope="module")
def handle(chair):
    v = chair.mesh(3).verts
    h = v[v[:, 1].argmax()]
    return h.tolist(), (h + torch.tensor([0.0, 0.04, 0.0])).tolist()


def _args(handle, out, *extra):
    h, t = handle
    return ["edit", "--category", "chair", "--seed", "3", "--handle", *map(str, h), "--target", *map(str, t),
            "--out", str(out), "--no-progress", *extra]


def test_stage_frames_equal_states(chair, handle, tmp_path):
    s = EditSession(chair, seed=3)
    s.set_drag([handle[0]], [handle[1]])
    path = tmp_path / "e.usdc"
    states = []
    with TimelineWriter(path, config={"x": 1}) as w:
        cfg = config_for_method("structure-only", max_iters=3, n_structure=32, far_metric=0.0)  # the hold alone
        for k, st in enumerate(s.run(cfg)):
            _write_state(w, k, st)
            states.append(st)
    tl = read_timeline(path)
    # the far-field hold keeps this drag from its target in 3 iterations: 3 more from the first shape without it
    assert tl.frames == list(range(7)) and [st.restarted for st in states].index(True) == 4
    for k, st in enumerate(states):
        fd = tl.frame(k)
        np.testing.assert_array_equal(fd.verts, st.mesh.verts.numpy())
        np.testing.assert_array_equal(fd.faces, st.mesh.faces.numpy())
        np.testing.assert_array_equal(fd.handles, st.handles.numpy())
        np.testing.assert_array_equal(fd.structure, st.structure.numpy())
        assert fd.scalars["max_distance"] == pytest.approx(st.max_distance, rel=1e-12)
        assert fd.scalars.get("drag_lr") == st.lr and (st.lr is None) == (k == 0)  # the drag step's rate
        np.testing.assert_allclose(fd.arrays["distances"], st.distances.numpy(), rtol=1e-7)
    # frame 0 is the unedited mesh
    np.testing.assert_array_equal(tl.frame(0).verts, chair.mesh(3).verts.numpy())


def test_edit_cli_end_to_end(handle, tmp_path, capsys):
    out = tmp_path / "run.usdc"
    rc = main(_args(handle, out, "--method", "drag3d", "--max-iters", "3", "--export", "obj"))
    text = capsys.readouterr().out
    assert rc == 0, text
    tl = read_timeline(out)
    assert tl.frames == [0, 1, 2, 3] and tl.config["method"] == "drag3d" and tl.config["max_iters"] == 3
    d = tl.scalars_series("max_distance")
    assert d[0] == pytest.approx(0.04, abs=1e-5) and d[-1] < d[0]
    mesh = trimesh.load(tmp_path / "run.obj", force="mesh", process=False)
    np.testing.assert_allclose(mesh.vertices, tl.frame(3).verts, atol=1e-6)
    for name in ("run_before.png", "run_after.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert f"{out}: 4 frames (3 iterations" in text and "handle 0: distance 0.0400 ->" in text


def test_edit_cli_reports_the_holds_retry(handle, tmp_path, capsys):
    out = tmp_path / "held.usdc"
    rc = main(_args(handle, out, "--method", "structure-only", "--max-iters", "2", "--no-png",
                    "--set", "n_structure=32", "--set", "far_metric=0"))  # the hold alone
    text = capsys.readouterr().out
    assert rc == 0, text
    assert read_timeline(out).frames == list(range(5))
    assert ("the far-field hold kept the drag from its targets in 2 iterations: starting again from the first "
            "shape without it (hold_retry)") in text
    assert f"{out}: 5 frames (4 iterations" in text and "stopped at --max-iters 2 (twice: hold_retry)" in text
    # going on from where it stopped first (retry_continue): one more attempt, of 1 iteration, before the retry
    rc = main(_args(handle, out, "--method", "structure-only", "--max-iters", "2", "--no-png",
                    "--set", "n_structure=32", "--set", "far_metric=0", "--set", "retry_continue=1"))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert read_timeline(out).frames == list(range(6))
    assert ("the far-field hold kept the drag from its targets in 2 iterations: going on from here without it for "
            "up to 1 iterations (retry_continue)") in text
    assert text.count("(hold_retry)") == 1
    assert ("stopped at --max-iters 2 (twice: hold_retry) and 1 more going on (retry_continue)") in text
    # --no-hold: the hold and the metric off, so no retry
    rc = main(_args(handle, out, "--method", "structure-only", "--max-iters", "2", "--no-png", "--no-hold",
                    "--set", "n_structure=32", "--set", "far_metric=0.1"))
    text = capsys.readouterr().out
    tl = read_timeline(out)
    assert rc == 0 and tl.frames == [0, 1, 2] and tl.config["hold_weight"] == 0.0 and "hold_retry" not in text
    assert tl.config["far_metric"] == 0.0  # --no-hold turns the metric off too
    assert "stopped at --max-iters 2 before" in text
    # the metric with the hold (the defaults; a quicker Jacobian): the ladder's four attempts (both, the metric
    # weakened, the hold alone, neither), each message once, and one Jacobian for all
    rc = main(_args(handle, out, "--method", "structure-only", "--max-iters", "2", "--no-png",
                    "--set", "n_structure=32", "--set", "hold_points=48", "--set", "rows=12:"))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert read_timeline(out).frames == list(range(9))
    assert text.count("taking the far-field metric's Jacobian") == 1
    assert text.count("(hold_retry)") == 3
    assert ("the far-field hold and metric kept the drag from its targets in 2 iterations: starting again from the "
            "first shape, with the far-field metric weakened (0.3 to 1) (hold_retry)") in text
    assert ("the far-field hold and metric kept the drag from its targets in 2 iterations: starting again from the "
            "first shape without the far-field metric (the hold alone) (hold_retry)") in text
    assert ("the far-field hold kept the drag from its targets in 2 iterations: starting again from the first "
            "shape without it (hold_retry)") in text
    assert f"{out}: 9 frames (8 iterations" in text and "stopped at --max-iters 2 (4 times: hold_retry)" in text
    # a hold radius that covers the whole shape: no far field, so no Jacobian and no word of one, and the retry
    # the run takes is the one its messages name (the metric off: no weakened rung)
    rc = main(_args(handle, out, "--method", "structure-only", "--max-iters", "1", "--no-png",
                    "--set", "n_structure=32", "--set", "far_metric=0.1", "--set", "hold_radius=5.0"))
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "Jacobian" not in text and read_timeline(out).frames == [0, 1, 2]
    assert text.count("(hold_retry)") == 1 and "weakened" not in text
    assert ("the far-field hold kept the drag from its targets in 1 iterations: starting again from the first shape "
            "without it (hold_retry)") in text


def test_task_file(handle, tmp_path, capsys):
    task = {"category": "chair", "seed": 3, "handles": [handle[0]], "targets": [handle[1]], "method": "drag3d",
            "config": {"max_iters": 2, "lr": 0.004}}
    (tmp_path / "t.json").write_text(json.dumps(task))
    out = tmp_path / "t.usdc"
    assert main(["edit", "--task", str(tmp_path / "t.json"), "--out", str(out), "--no-progress", "--no-png"]) == 0
    tl = read_timeline(out)
    assert tl.frames == [0, 1, 2] and tl.config["lr"] == 0.004 and tl.config["method"] == "drag3d"


def test_interrupted_edit_leaves_valid_stage(handle, tmp_path, monkeypatch, capsys):
    real_run = EditSession.run

    def interrupted(self, config=None):
        for k, st in enumerate(real_run(self, config)):
            if k == 2:
                raise KeyboardInterrupt
            yield st

    monkeypatch.setattr(EditSession, "run", interrupted)
    out = tmp_path / "i.usdc"
    rc = main(_args(handle, out, "--method", "drag3d", "--max-iters", "10", "--no-png"))
    assert rc == 130
    assert "interrupted; the stage holds the 2 finished frames" in capsys.readouterr().err
    assert read_timeline(out).frames == [0, 1]


@pytest.mark.parametrize("change, message", [
    (lambda a: a[:a.index("--handle") + 1] + ["nan", "0", "0"] + a[a.index("--handle") + 4:],
     "tow3d edit: error: handle 0 is not finite: [nan, 0.0, 0.0]"),
    (lambda a: a + ["--handle", "0", "0", "0"], "tow3d edit: error: 2 handles but 1 targets"),
    (lambda a: a[:a.index("--target") + 1] + ["0", "0.8", "0"] + a[a.index("--target") + 4:],
     "tow3d edit: error: target 0 at (0.0000, 0.8000, 0.0000) lies outside the generator's volume"),
    (lambda a: a[:a.index("--handle") + 1] + ["0.45", "0.45", "0.45"] + a[a.index("--handle") + 4:],
     "tow3d edit: error: handle 0 at (0.4500, 0.4500, 0.4500) is "),
    (lambda a: [x if x != "chair" else "sofa" for x in a], "error: unknown category 'sofa'"),
    (lambda a: [x if x != "3" else "3.5" for x in a], "error: --seed must be a non-negative integer, got '3.5'"),
    (lambda a: a + ["--set", "lr=-1"], "error: EditConfig.lr must be a positive number, got -1.0"),
    (lambda a: a + ["--set", "bogus=1"], "error: --set expects KEY=VALUE with KEY an EditConfig field"),
])
def test_bad_input_writes_nothing(handle, tmp_path, capsys, change, message):
    out = tmp_path / "bad.usdc"
    args = change(_args(handle, out, "--max-iters", "2"))
    try:
        rc = main(args)
    except SystemExit as exc:  # argparse errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err, err
    assert list(tmp_path.iterdir()) == []


def test_bad_paths_and_task_files(handle, tmp_path, capsys):
    def rc_of(args):
        try:
            return main(args)
        except SystemExit as exc:
            return exc.code

    assert rc_of(_args(handle, tmp_path / "missing" / "x.usdc")) == 2
    assert f"{tmp_path / 'missing' / 'x.usdc'}: folder" in capsys.readouterr().err
    assert rc_of(_args(handle, tmp_path / "x.obj")) == 2
    assert "unknown output extension '.obj'" in capsys.readouterr().err
    assert rc_of(["edit", "--task", str(tmp_path / "none.json")]) == 2
    assert f"{tmp_path / 'none.json'}: task file not found" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert rc_of(["edit", "--task", str(tmp_path / "bad.json")]) == 2
    assert "bad.json: not valid JSON" in capsys.readouterr().err
    (tmp_path / "bad2.json").write_text(json.dumps({"category": "chair", "handles": [[0, 0]], "targets": [[0, 0, 0]]}))
    assert rc_of(["edit", "--task", str(tmp_path / "bad2.json")]) == 2
    assert "'handles' must be a non-empty list of [x, y, z] numbers" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "bad2.json"]


def test_clip_encoder_needs_weights(handle, tmp_path, capsys):
    out = tmp_path / "c.usdc"
    rc = main(_args(handle, out, "--encoder", "clip", "--max-iters", "1"))
    assert rc == 2
    assert ("tow3d edit: error: the clip encoder needs a local weights file (--clip-weights PATH); CLIP weights are "
            "not downloaded") in capsys.readouterr().err
    rc = main(_args(handle, out, "--clip-weights", str(tmp_path / "nope.pt"), "--max-iters", "1"))
    assert rc == 2 and f"{tmp_path / 'nope.pt'}: weights file not found" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_demo_task_fits_the_shipped_model():
    """`make demo`'s task must stay valid for the shipped chair: its handle lies on the surface."""
    from pathlib import Path

    from tow3d_warp.edit_cli import load_task

    task = load_task(Path(__file__).parents[1] / "examples" / "tasks" / "demo_chair.json")
    s = EditSession(load_default(task["category"]), seed=task["seed"])
    snap = s.set_drag(task["handles"], task["targets"])
    assert float(snap.distances.max()) < 1e-3
