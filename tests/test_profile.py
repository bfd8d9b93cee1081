"""The kernel profiler runs end to end (tiny sweep) and reports ratios against the torch references."""

from __future__ import annotations

import json
import subprocess
import sys

import torch

from tow3d_warp.profile import main


def test_profiler_smoke_writes_json(tmp_path, capsys):
    out = tmp_path / "p.json"
    rc = main(["--device", "cpu", "--preset", "smoke", "--warmup", "0", "--repeat", "1", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    ops = {r["op"] for r in data["rows"]}
    assert ops == {"triplane", "raster", "arap", "dmtet"}
    for r in data["rows"]:
        assert r["warp_fwd"]["median_ms"] > 0 and r["ref_fwdbwd"]["median_ms"] > 0
        assert r["ratio_fwdbwd"] > 0
    assert data["environment"]["torch"] == torch.__version__
    printed = capsys.readouterr().out
    assert "ratio = torch reference median / Warp median" in printed


def test_profiler_rejects_bad_arguments(capsys):
    assert main(["--ops", "triplane,bogus", "--preset", "smoke"]) == 2
    assert "unknown op(s) bogus" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["--device", "cuda:0", "--preset", "smoke"]) == 2
        assert "torch sees no CUDA device" in capsys.readouterr().err


def test_cli_help_and_unknown_command():
    run = subprocess.run([sys.executable, "-m", "tow3d_warp.cli", "--help"], capture_output=True, text=True)
    assert run.returncode == 0 and "profile" in run.stdout
    run = subprocess.run([sys.executable, "-m", "tow3d_warp.cli", "frobnicate"], capture_output=True, text=True)
    assert run.returncode == 2 and "unknown command 'frobnicate'" in run.stderr
