"""Evaluation of the edit engine: benchmark suites of drag tasks, image and mesh metrics, a resumable runner and a
markdown report reproducing the paper's Tables 1-3 (``tow3d eval``).

Modules:

* :mod:`.suite` — suites of task files (``tow3d edit --task`` format), :func:`load_suite`, and
  :func:`build_default_suite` (``python -m tow3d_warp.evaluation.suite --rebuild``).
* :mod:`.metrics_image` — PSNR, SSIM, EffNet-perceptual, Frechet distance (FD-EffNet), the LPIPS / FID hooks for
  user-supplied weights, and the evaluation views.
* :mod:`.runner` — :class:`EvalSettings`, :func:`run_evaluation`, the resumable ``results.json``.
* :mod:`.report` — the markdown report and its figures (:mod:`.figures`).
* :mod:`.cli` — ``eval_main(argv)``, the ``tow3d eval`` command.

Mesh distances (Chamfer-L1, Hausdorff) come from :mod:`tow3d_warp.metrics`.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "suite": ["Suite", "SuiteTask", "SuiteError", "load_suite", "known_suites", "build_default_suite"],
    "metrics_image": ["psnr", "ssim", "EffNetPerceptual", "frechet_distance", "gaussian_stats", "LpipsAlex",
                      "TorchScriptFeatures", "WeightsError", "render_views"],
    "runner": ["EvalSettings", "EvalError", "run_evaluation"],
    "report": ["write_report"],
    "cli": ["eval_main"],
}
_WHERE = {name: mod for mod, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'tow3d_warp.evaluation' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


def __dir__():
    return __all__
