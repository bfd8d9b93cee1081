"""Running every method on every task of a suite, with resumable results.

    from tow3d_warp.evaluation.runner import EvalSettings, run_evaluation
    summary = run_evaluation(EvalSettings(out=Path("reports/quick"), categories=("chair",), limit=1,
                                          methods=("drag3d", "tow3d"), max_iters=20))

Results live in ``OUT/results.json``: a header (suite name, version and digest; the sha256 of each model file;
the settings that change results) and one entry per finished (task, method) under the key ``"<task id>/<method>"``.
The file is rewritten atomically (a temporary file, then a rename) after every finished entry, so an interrupted
run loses at most the entry in progress; a later run with the same settings skips every entry already there
(failed ones included: an edit that diverged is a result, and rerunning it diverges again). A run whose suite,
models or result-changing settings differ from the file's header is refused (use another ``--out``).

Per entry, beside results.json:

* ``latents/<task>__<method>.pt`` the final ``ws_geo``/``ws_tex`` (the edited shape can be regenerated);
* ``renders/<task>__<method>.pt`` the evaluation views as uint8 ``(V, 3, R, R)`` (and ``<task>__original.pt``),
  from which the report computes FD-EffNet / FID;
* ``previews/<task>__<method>.png`` a 3/4 view with the final tracked handles (blue) and targets (red), and
  ``<task>__original.png`` with the initial handles: the tiles of the qualitative figure.

An entry holds: status ("ok" or "failed" with the error), iterations, stop_reason, reached (every tracked handle
within ``stop_distance``, the engine's stop rule), hold_retry_at (the iteration after which the far-field hold's
first retry started the drag again from its first shape, ``edit.retry_configs``, or None) and hold_retries_at (those
of every retry: the metric's ladder can have three), continued_at (the iteration after which the attempt went on
without the far-field terms, ``EditConfig.retry_continue``, or None), initial/final handle-target distances, the
distance from each target to the edited surface (independent of the tracker), wall time of the edit (the engine's
loop, model and encoder loading excluded) and of the metrics, the image metrics (per view and mean), the mesh
metrics against the original mesh, statistics of the edited mesh, and for ground-truth tasks the Chamfer-L1 to the
intended and original shapes (fitted and true procedural).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..export import atomic_path
from .suite import CATEGORIES, Suite, SuiteTask, load_suite

__all__ = [
    "METHOD_ORDER",
    "RESULTS_FORMAT",
    "EvalError",
    "EvalSettings",
    "ResultsStore",
    "device_description",
    "entry_key",
    "merge_results",
    "run_evaluation",
]

#: the methods in the order of the paper's ablation: (a) baseline, (b) +SA, (c) +SP, ToW3D
METHOD_ORDER = ("drag3d", "structure-only", "semantic-only", "tow3d")
RESULTS_FORMAT = "tow3d-eval-results"
RESULTS_FORMAT_VERSION = 1
DEFAULT_MAX_ITERS = 200  # the paper: "typically 30-200 iterations"


class EvalError(ValueError):
    """Bad evaluation input (settings, an incompatible results file); the message names the problem."""


@dataclass(frozen=True)
class EvalSettings:
    """What to run and how to measure it.

    suite: a shipped suite name or a suite folder. methods/categories/split/tasks/limit select the entries
    (``limit``: at most that many tasks per category, in suite order). max_iters: iteration limit of every edit
    (None: the task file's config or 100). device: torch device name. n_views, render_resolution: the
    evaluation views. surface_points: samples per surface for Chamfer / Hausdorff. fd_samples: unedited samples
    per category for the FD reference set. config: EditConfig overrides for every edit (e.g. ``{"n_views": 4}``).
    lpips_weights / fid_weights: user files for real LPIPS / FID. preview_resolution: the figure tiles.
    """

    out: Path
    suite: str = "default"
    methods: tuple = METHOD_ORDER
    categories: tuple = CATEGORIES
    split: str = "all"
    tasks: tuple | None = None
    limit: int | None = None
    max_iters: int | None = DEFAULT_MAX_ITERS
    device: str = "cpu"
    n_views: int = 6
    render_resolution: int = 128
    surface_points: int = 10000
    fd_samples: int = 32
    config: dict = field(default_factory=dict)
    lpips_weights: str | None = None
    fid_weights: str | None = None
    preview_resolution: int = 192
    progress: bool = True

    def key(self) -> dict:
        """The settings that change an entry's numbers (a resumed run must match them). ``edit_config`` holds, per
        method, a digest of the EditConfig its edits run with (the engine's defaults with the ``--set`` overrides
        ``config``, as that method reads them), so that a method's entries are only mixed with entries of the same
        configuration, whether it came from the defaults or from overrides (a run with ``--set far_metric=0.1``
        and a later one whose defaults have it give the same digest); ``edit_defaults`` records the defaults'
        digests alone, and ``edit_overrides`` the overrides each method reads."""
        return {"max_iters": self.max_iters, "n_views": self.n_views, "render_resolution": self.render_resolution,
                "surface_points": self.surface_points, "config": dict(sorted(self.config.items())),
                "lpips": self.lpips_weights is not None,
                "edit_defaults": {m: edit_defaults_digest(m) for m in METHOD_ORDER},
                "edit_config": {m: edit_config_digest(m, self.config) for m in METHOD_ORDER},
                "edit_overrides": {m: method_overrides(m, self.config) for m in METHOD_ORDER}}


def _defaults_note(digest) -> str:
    return (f"digest {digest}" if digest is not None
            else "not known: written before the results recorded the defaults' digest, or with --set overrides "
                 "under other defaults than this engine's")


# EditConfig fields that only some methods read, left out of the other methods' digests: a change of one of them
# (or its addition) does not invalidate the entries of methods that never read it. shove_balance combines the
# shove's two terms, which only ToW3D has; the far-field hold (hold_*) and metric (far_metric, far_metric_empty*)
# belong to the structure module.
METHOD_ONLY_FIELDS = {"shove_balance": ("tow3d",),
                      **{k: ("tow3d", "structure-only")
                         for k in ("far_metric", "far_metric_empty", "far_metric_empty_points")},
                      **{f"hold_{k}": ("tow3d", "structure-only")
                         for k in ("weight", "radius", "points", "decay", "retry")},
                      "retry_continue": ("tow3d", "structure-only"), "retry_metric": ("tow3d", "structure-only"),
                      "metric_growth": ("tow3d", "structure-only")}
# Fields that do nothing while every switch that reads them has its off value, left out of every digest then (so
# adding an option that is off by default does not invalidate earlier entries): prefix -> ((switch, off value), ...),
# or prefix -> a test of the configuration's dict that says when they do nothing. The far-field metric reads the
# hold's points, radius and retry too; retry_metric's rung only runs with the metric on and retry_metric above it
# (edit.retry_configs), and without it the digest is that of the engines before the field (twenty-sixth session).
INERT_UNLESS = {"hold_": (("hold_weight", 0.0), ("far_metric", 0.0)), "far_metric": (("far_metric", 0.0),),
                "retry_continue": (("retry_continue", 0),), "metric_growth": (("metric_growth", 1.0),),
                "retry_metric": lambda full: not (0 < full.get("far_metric", 0) < full.get("retry_metric", 0))}


def _inert(switches, full: dict) -> bool:
    if callable(switches):
        return switches(full)
    return all(full.get(k) == off for k, off in switches)


# Fields that only change what follows a first attempt that hits max_iters (edit.retry_configs), with the value that
# leaves them out (the engines before them): an entry whose edit ended in its first attempt (its targets reached, or
# max_iters without a ladder) is the same with any value, so merge_results carries such entries of that configuration
# over (``carried_from``).
RETRY_ONLY_FIELDS = {"retry_metric": 0.0}


def _first_attempt_finished(e: dict) -> bool:
    """Whether an entry's edit ended in its first attempt: no retry, no continuation, and no error."""
    return e.get("status") == "ok" and not e.get("hold_retries_at") and e.get("continued_at") is None \
        and e.get("hold_retry_at") is None and isinstance(e.get("iterations"), int) \
        and isinstance(e.get("max_iters"), int) and e["iterations"] <= e["max_iters"]


def carry_digest(method: str, defaults: str | None, overrides: dict, digest: str | None) -> str | None:
    """For ``method`` entries of configuration ``digest`` (this engine's defaults when ``defaults`` is their digest,
    with ``overrides``): the digest of the configuration whose entries are theirs wherever their edit ended in its
    first attempt, the same with RETRY_ONLY_FIELDS at their leaving-out values; None where that is ``digest`` itself
    (the fields are already inert) or the configuration is not this engine's."""
    if digest is None or defaults != edit_defaults_digest(method):
        return None
    try:
        d = edit_config_digest(method, {**(overrides or {}), **RETRY_ONLY_FIELDS})
    except (TypeError, ValueError):
        return None
    return None if d == digest else d


def _read_fields(full: dict, method: str) -> dict:
    """The fields of an EditConfig's dict that ``method`` reads: without the method switches, the fields of
    METHOD_ONLY_FIELDS that are not the method's and those INERT_UNLESS finds switched off."""
    inert = [p for p, switches in INERT_UNLESS.items() if _inert(switches, full)]
    return {k: v for k, v in full.items() if k not in ("structure", "semantic", "method")
            and method in METHOD_ONLY_FIELDS.get(k, (method,)) and not any(k.startswith(p) for p in inert)}


def _with_overrides(overrides) -> dict:
    """The engine's default EditConfig with ``overrides`` (EvalSettings.config) applied, as a dict."""
    from ..edit import EditConfig

    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in (overrides or {}).items()}
    return EditConfig().replace(**kw).to_dict()


def edit_config_digest(method: str, overrides=None) -> str:
    """12 hex digits of the sha256 of the EditConfig ``method``'s edits run with (the engine's defaults with
    ``overrides``), as the method reads it (``_read_fields``). Without overrides: ``edit_defaults_digest``."""
    d = _read_fields(_with_overrides(overrides), method)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def edit_defaults_digest(method: str) -> str:
    """12 hex digits of the sha256 of the default EditConfig as ``method`` reads it (``_read_fields``)."""
    return edit_config_digest(method)


def method_overrides(method: str, overrides) -> dict:
    """The ``overrides`` of fields ``method`` reads (METHOD_ONLY_FIELDS) whose value is not the default, for the
    report: e.g. a far-field metric override is ToW3D's and structure-only's, not Drag3D's; ``far_metric=0``, which
    makes the metric's fields inert, is listed too."""
    full, base = _with_overrides(overrides), _with_overrides(None)
    return {k: v for k, v in sorted((overrides or {}).items())
            if k in full and k not in ("structure", "semantic", "method")
            and method in METHOD_ONLY_FIELDS.get(k, (method,)) and full[k] != base[k]}


def defaults_digest_of(header: dict, method: str) -> str | None:
    """The EditConfig defaults digest a results header records for ``method``'s entries: one per method, or
    (files written before the digests were per method) one for all, or None (none recorded)."""
    d = (header.get("settings") or {}).get("edit_defaults")
    return d.get(method) if isinstance(d, dict) else d


def config_digest_of(header: dict, method: str) -> str | None:
    """The digest of the EditConfig a results header's ``method`` entries ran with (``edit_config_digest``): as
    recorded, or for files written before it was (``edit_defaults`` and the overrides ``config`` only) their
    defaults digest where they had no overrides, and where they had some, the digest of this engine's defaults
    with them if those defaults are the file's (same defaults digest). None where it cannot be known.

    The defaults digest leaves out fields that are inert (INERT_UNLESS) at the defaults, so an old file with
    overrides that switch such fields on is read as if their defaults were this engine's too."""
    s = header.get("settings") or {}
    rec = s.get("edit_config")
    if isinstance(rec, dict) and method in rec:
        return rec[method]
    d = defaults_digest_of(header, method)
    over = s.get("config") or {}
    if d is None or not over:
        return d
    if d != edit_defaults_digest(method):
        return None
    try:
        return edit_config_digest(method, over)
    except (TypeError, ValueError):  # an override of a field this engine no longer has, or no longer accepts
        return None


def overrides_of(header: dict, method: str) -> dict:
    """The overrides a header's ``method`` entries ran with (``method_overrides``), as recorded or derived."""
    s = header.get("settings") or {}
    rec = s.get("edit_overrides")
    if isinstance(rec, dict) and method in rec:
        return dict(rec[method])
    try:
        return method_overrides(method, s.get("config"))
    except (TypeError, ValueError):  # fields this engine no longer has: all of them, as given
        return dict(sorted((s.get("config") or {}).items()))


def shared_settings(settings) -> dict:
    """The settings every entry of a folder shares: those without the per-method EditConfig (its digests and its
    overrides, compared per method)."""
    return {k: v for k, v in (settings or {}).items()
            if k not in ("edit_defaults", "edit_config", "edit_overrides", "config")}


def entry_key(task_id: str, method: str) -> str:
    return f"{task_id}/{method}"


def _file_stem(task_id: str, method: str) -> str:
    return f"{task_id}__{method}"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def package_versions() -> dict:
    """The versions of the packages an entry's numbers depend on (the engine's and the metrics'), for the run
    record: an unpinned install can bring other releases, and the numbers with them."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("warp-lang", "torch", "numpy", "scipy", "trimesh"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def engine_revision() -> str | None:
    """The git commit of the engine's source (12 hex digits, "+dirty" when tracked files of tow3d_warp/ or kernels/
    differ from it), for the run record; None outside this project's checkout (an installed wheel) or without git."""
    import subprocess

    src = Path(__file__).resolve().parents[1]
    try:
        top = subprocess.run(["git", "-C", str(src), "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                             timeout=10)
        # the package must be this checkout's own tow3d_warp/ (not an install inside some other repository)
        if top.returncode != 0 or (Path(top.stdout.strip()) / "tow3d_warp").resolve() != src:
            return None
        rev = subprocess.run(["git", "-C", str(src), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", top.stdout.strip(), "status", "--porcelain", "--untracked-files=no",
                                "--", "tow3d_warp", "kernels"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    if rev.returncode != 0:
        return None
    return rev.stdout.strip() + ("+dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def device_description(device: torch.device) -> str:
    """The card's name for a CUDA device, else the CPU's model name and core count."""
    from ..hardware import device_description as describe

    return describe(device)



def _jsonable(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


# --------------------------------------------------------------------------------------------------------------
# results file


class ResultsStore:
    """``results.json``: a header and the finished entries, rewritten atomically after each ``put``."""

    def __init__(self, path: Path, header: dict, entries: dict, runs: list, extra: dict | None = None):
        self.path = Path(path)
        self.header = header
        self.entries = entries
        self.runs = runs
        self.extra = extra or {}

    @classmethod
    def read(cls, path) -> ResultsStore:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise EvalError(f"{path}: no results file (run `tow3d eval` with this --out first)") from None
        except json.JSONDecodeError as exc:
            raise EvalError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}); move it away to start "
                            f"afresh") from None
        if not isinstance(d, dict) or d.get("format") != RESULTS_FORMAT:
            raise EvalError(f"{path}: not a tow3d eval results file (no 'format': {RESULTS_FORMAT!r})")
        if d.get("format_version") != RESULTS_FORMAT_VERSION:
            raise EvalError(f"{path}: unsupported results format version {d.get('format_version')!r}")
        header = {k: d.get(k) for k in ("suite", "models", "settings")}
        return cls(path, header, dict(d.get("entries") or {}), list(d.get("runs") or []), d.get("report"))

    @classmethod
    def open(cls, path, header: dict) -> ResultsStore:
        """Open for a run with ``header``: a new file, or an existing one whose header agrees."""
        path = Path(path)
        if not path.exists():
            return cls(path, header, {}, [])
        store = cls.read(path)
        old, new = store.header, header
        if (old.get("suite") or {}).get("digest") != new["suite"]["digest"]:
            raise EvalError(f"{path}: was written for suite {old.get('suite', {}).get('name')!r} with digest "
                            f"{str((old.get('suite') or {}).get('digest'))[:12]}, not {new['suite']['name']!r} "
                            f"{new['suite']['digest'][:12]}; use another --out")
        for cat, sha in new["models"].items():
            was = (old.get("models") or {}).get(cat)
            if was is not None and was != sha:
                raise EvalError(f"{path}: its {cat} entries were computed with another {cat} model (sha256 "
                                f"{was[:12]}, now {sha[:12]}); use another --out")
        for m in sorted({e.get("method") for e in store.entries.values()} - {None}):
            was, now = config_digest_of(old, m), config_digest_of(new, m)
            if was != now:
                raise EvalError(f"{path}: its {m} entries were computed with another EditConfig ("
                                f"{_defaults_note(was)}; this run's, the engine's defaults with its --set overrides, "
                                f"is {now}); use another --out")
        a, b = shared_settings(old.get("settings")), shared_settings(new["settings"])
        if a != b:
            diff = [f"{k} {a.get(k)!r} there, {b.get(k)!r} here" for k in sorted(set(a) | set(b))
                    if a.get(k) != b.get(k)]
            raise EvalError(f"{path}: was written with other settings ({'; '.join(diff)}); rerun with the same "
                            f"flags or use another --out")
        store.header = {**old, "models": {**(old.get("models") or {}), **new["models"]}, "settings": new["settings"]}
        return store

    def to_dict(self) -> dict:
        return {"format": RESULTS_FORMAT, "format_version": RESULTS_FORMAT_VERSION, **self.header,
                "runs": self.runs, "entries": self.entries, **({"report": self.extra} if self.extra else {})}

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path) as tmp:
            tmp.write_text(json.dumps(_jsonable(self.to_dict()), indent=1) + "\n")

    def put(self, key: str, entry: dict) -> None:
        self.entries[key] = entry
        self.save()


# --------------------------------------------------------------------------------------------------------------
# one task


def _mesh_stats(mesh) -> dict:
    from ..metrics import connected_components, watertight
    from .suite import mesh_main_fraction

    v, f = mesh.verts, mesh.faces
    if f.shape[0] == 0:
        return {"verts": int(v.shape[0]), "faces": 0, "empty": True}
    vd = v.double()
    fl = f.long()
    area = float(0.5 * torch.linalg.cross(vd[fl[:, 1]] - vd[fl[:, 0]], vd[fl[:, 2]] - vd[fl[:, 0]]).norm(dim=1).sum())
    return {"verts": int(v.shape[0]), "faces": int(f.shape[0]), "empty": False,
            "components": connected_components(v.cpu(), f.cpu()), "watertight": watertight(v.cpu(), f.cpu()),
            "area": area, "main_fraction": mesh_main_fraction(v, f),
            "bbox_min": v.min(0).values.tolist(), "bbox_max": v.max(0).values.tolist()}


def _surface(mesh, n: int, seed: int):
    from ..metrics import sample_surface

    if mesh.faces.shape[0] == 0:
        return None
    return sample_surface(mesh.verts.detach().double().cpu(), mesh.faces.detach().cpu(), n, seed=seed)


def _chamfer(a, b) -> float | None:
    from ..metrics import chamfer_l1

    if a is None or b is None:
        return None
    return chamfer_l1(a[0], b[0])


def _to_uint8(images: torch.Tensor) -> torch.Tensor:
    return (images.clamp(0, 1) * 255).round().to(torch.uint8)


@dataclass
class _TaskContext:
    """What every method of one task shares: the start mesh, its renders, samples and references."""

    task: SuiteTask
    model: object
    ws: tuple | None
    mesh0: object
    renders0: torch.Tensor
    surface0: tuple | None
    gt_refs: dict | None = None  # name -> surface samples of the ground-truth references
    gt_base: dict | None = None


class _Runner:
    def __init__(self, settings: EvalSettings, suite: Suite, store: ResultsStore, device: torch.device, log):
        self.s = settings
        self.suite = suite
        self.store = store
        self.device = device
        self.log = log
        self.models: dict = {}
        self.encoders: dict = {}
        self.perceptual = None
        self.lpips = None
        self.out = Path(settings.out)

    # ------------------------------------------------------------------ shared resources

    def model(self, category: str):
        from ..models import load_default

        if category not in self.models:
            self.models[category] = load_default(category, self.device)
        return self.models[category]

    def encoder(self, name: str):
        from ..encoders import load_encoder

        if name not in self.encoders:
            self.encoders[name] = load_encoder(name, device=self.device)
        return self.encoders[name]

    def metric_net(self):
        from .metrics_image import EffNetPerceptual, LpipsAlex

        if self.perceptual is None:
            self.perceptual = EffNetPerceptual(self.s.render_resolution, device=self.device)
            if self.s.lpips_weights is not None:
                self.lpips = LpipsAlex(self.s.lpips_weights, device=self.device)
        return self.perceptual

    # ------------------------------------------------------------------ per task

    def context(self, task: SuiteTask) -> _TaskContext:
        from ..edit import EditSession
        from .metrics_image import render_views

        model = self.model(task.category)
        ws = None
        if task.kind == "ground-truth":
            lat = task.load_latent(self.device)
            ws = (lat["ws_geo"], lat["ws_tex"])
            session = EditSession(model, ws=ws)
        else:
            session = EditSession(model, seed=int(task.task["seed"]), truncation_psi=task.task.get("psi"))
        mesh0 = session.mesh
        renders0 = render_views(mesh0.verts, mesh0.faces, mesh0.rgb, self.s.n_views, self.s.render_resolution)
        ctx = _TaskContext(task, model, ws, mesh0, renders0, _surface(mesh0, self.s.surface_points, 0))
        stem = _file_stem(task.id, "original")
        (self.out / "renders").mkdir(parents=True, exist_ok=True)
        torch.save(_to_uint8(renders0), self.out / "renders" / f"{stem}.pt")
        self._preview(self.out / "previews" / f"{stem}.png", mesh0, torch.tensor(task.handles),
                      torch.tensor(task.targets))
        if task.kind == "ground-truth":
            ctx.gt_refs, ctx.gt_base = self._gt_references(task, model, lat, ctx.surface0)
        return ctx

    def _gt_references(self, task: SuiteTask, model, lat: dict, surface0) -> tuple[dict, dict]:
        from ..data.procedural import ProceduralShape

        gt = task.ground_truth
        with torch.no_grad():
            intended = model.generator.mesh(lat["intended_ws_geo"], lat["intended_ws_tex"])
        n = self.s.surface_points
        refs = {"intended_fit": _surface(intended, n, 2), "original_fit": surface0}
        for name, key in (("intended_true", "edited"), ("original_true", "source")):
            tm = ProceduralShape.from_dict(gt[key]).mesh(64, device=self.device)  # where Warp can run
            from ..metrics import sample_surface

            refs[name] = sample_surface(torch.tensor(tm.vertices, dtype=torch.float64),
                                        torch.tensor(tm.faces, dtype=torch.int64), n, seed=3 if "int" in name else 4)
        base = {"chamfer_original_fit_to_intended_fit": _chamfer(refs["original_fit"], refs["intended_fit"]),
                "chamfer_original_fit_to_original_true": _chamfer(refs["original_fit"], refs["original_true"]),
                "chamfer_intended_fit_to_intended_true": _chamfer(refs["intended_fit"], refs["intended_true"]),
                "chamfer_original_true_to_intended_true": _chamfer(refs["original_true"], refs["intended_true"])}
        return refs, base

    def _preview(self, path: Path, mesh, handles, targets) -> None:
        from ..export import write_png
        from ..timeline import render_points_preview

        path.parent.mkdir(parents=True, exist_ok=True)
        img = render_points_preview(mesh.verts, mesh.faces, ((mesh.rgb + 1) / 2).clamp(0, 1), handles=handles,
                                    targets=targets, resolution=self.s.preview_resolution)
        write_png(path, img)

    # ------------------------------------------------------------------ per (task, method)

    def config(self, task: SuiteTask, method: str):
        from ..edit import config_for_method

        kw = dict(task.task.get("config") or {})
        kw.pop("method", None)
        kw.update(self.s.config)
        kw["max_iters"] = self.s.max_iters if self.s.max_iters is not None else kw.get("max_iters",
                                                                                        DEFAULT_MAX_ITERS)
        if isinstance(kw.get("rows"), list):
            kw["rows"] = tuple(kw["rows"])
        if task.task.get("keep") is not None:
            from ..edit import KeepRegion

            kw["keep"] = KeepRegion.from_dict(task.task["keep"])
        return config_for_method(method, **kw)

    def run_one(self, ctx: _TaskContext, method: str, bar=None) -> dict:
        from ..edit import EditError, EditSession
        from ..geometry import closest_points_on_mesh

        task = ctx.task
        cfg = self.config(task, method)
        entry = {"task": task.id, "method": method, "category": task.category, "split": task.split,
                 "kind": task.kind, "size": task.size, "displacement": task.displacement,
                 "n_handles": task.n_handles, "max_iters": cfg.max_iters, "stop_distance": cfg.stop_distance,
                 "device": str(self.device)}
        enc = self.encoder(cfg.encoder) if cfg.semantic else None
        if ctx.ws is not None:
            session = EditSession(ctx.model, ws=ctx.ws, encoder=enc)
        else:
            session = EditSession(ctx.model, seed=int(task.task["seed"]), truncation_psi=task.task.get("psi"),
                                  encoder=enc)
        first = last = None
        t0 = time.perf_counter()
        try:
            snap = session.set_drag(task.handles, task.targets, snap_tolerance=cfg.snap_tolerance)
            entry["snap_distances"] = snap.distances.tolist()
            retried = []  # the iterations after which each of the hold's retries started again (EditConfig.hold_retry)
            continued = []  # ... after which the attempt went on without the far-field terms (retry_continue)
            for state in session.run(cfg, meshes=False):  # only the last state's mesh is measured
                first = state if first is None else first
                last = state
                if state.restarted:
                    retried.append(state.iteration - 1)
                if state.continued:
                    continued.append(state.iteration - 1)
                if bar is not None:
                    # each of the hold's retries: as many more; a continuation: retry_continue more
                    limit = cfg.max_iters * (1 + len(retried)) + cfg.retry_continue * len(continued)
                    bar.set_postfix_str(f"it {state.iteration}/{limit} dist {state.max_distance:.4f}",
                                        refresh=False)
                    bar.refresh()
        except (EditError, FloatingPointError, RuntimeError) as exc:
            entry.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                         iterations=None if last is None else last.iteration, reached=False,
                         wall_time_s=time.perf_counter() - t0, finished_at=_now(), run=len(self.store.runs) - 1)
            return entry
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        mesh = last.mesh
        stem = _file_stem(task.id, method)
        (self.out / "latents").mkdir(parents=True, exist_ok=True)
        ws_geo, ws_tex = session.ws
        torch.save({"ws_geo": ws_geo.cpu(), "ws_tex": ws_tex.cpu()}, self.out / "latents" / f"{stem}.pt")
        self._preview(self.out / "previews" / f"{stem}.png", mesh, last.handles, last.targets)
        entry.update(status="ok", error=None, iterations=int(last.iteration), stop_reason=last.stop_reason,
                     reached=bool(last.max_distance <= cfg.stop_distance),
                     initial_distances=first.distances.tolist(), final_distances=last.distances.tolist(),
                     final_max_distance=last.max_distance, wall_time_s=wall,
                     time_per_iteration_s=wall / max(1, last.iteration), final_losses=dict(last.losses),
                     final_lr=last.lr, hold_retry_at=retried[0] if retried else None, hold_retries_at=retried,
                     continued_at=continued[0] if continued else None)
        if mesh.faces.shape[0]:
            _, d_surf, _ = closest_points_on_mesh(last.targets, mesh.verts, mesh.faces)
            entry["target_surface_distances"] = d_surf.tolist()
        else:
            entry["target_surface_distances"] = None
        entry["edited_mesh"] = _mesh_stats(mesh)
        entry["image"] = self._image_metrics(ctx, mesh, stem)
        entry["mesh"] = self._mesh_metrics(ctx, mesh)
        if task.kind == "ground-truth":
            entry["ground_truth"] = self._gt_metrics(ctx, mesh)
        entry["metrics_time_s"] = time.perf_counter() - t1
        entry["finished_at"] = _now()
        entry["run"] = len(self.store.runs) - 1
        return entry

    def _image_metrics(self, ctx: _TaskContext, mesh, stem: str) -> dict:
        from .metrics_image import psnr, render_views, ssim

        views = render_views(mesh.verts, mesh.faces, mesh.rgb, self.s.n_views, self.s.render_resolution)
        torch.save(_to_uint8(views), self.out / "renders" / f"{stem}.pt")
        a, b = views, ctx.renders0
        net = self.metric_net()
        per = {"psnr": psnr(a, b).tolist(), "ssim": ssim(a, b).tolist(),
               "effnet_perceptual": net.distance(a.to(self.device), b.to(self.device)).tolist()}
        if self.lpips is not None:
            per["lpips"] = self.lpips.distance(a, b).tolist()
        out = {k: sum(v) / len(v) for k, v in per.items()}
        out["per_view"] = per
        return out

    def _mesh_metrics(self, ctx: _TaskContext, mesh) -> dict:
        from ..metrics import surface_metrics

        edited = _surface(mesh, self.s.surface_points, 1)
        if edited is None or ctx.surface0 is None:
            return {"chamfer_l1": None, "hausdorff": None, "normal_consistency": None}
        m = surface_metrics(edited[0], edited[1], ctx.surface0[0], ctx.surface0[1])
        return {k: m[k] for k in ("chamfer_l1", "hausdorff", "normal_consistency", "accuracy", "completeness")}

    def _gt_metrics(self, ctx: _TaskContext, mesh) -> dict:
        edited = _surface(mesh, self.s.surface_points, 1)
        out = {f"chamfer_to_{name}": _chamfer(edited, ref) for name, ref in ctx.gt_refs.items()}
        for kind in ("fit", "true"):
            a, b = out[f"chamfer_to_intended_{kind}"], out[f"chamfer_to_original_{kind}"]
            out[f"closer_to_intended_{kind}"] = None if a is None or b is None else bool(a < b)
        out.update(ctx.gt_base)
        return out


# --------------------------------------------------------------------------------------------------------------
# the whole run


def _check_settings(s: EvalSettings) -> None:
    from ..edit import METHODS

    for m in s.methods:
        if m not in METHODS:
            raise EvalError(f"unknown method {m!r} (choose from {', '.join(METHOD_ORDER)})")
    if not s.methods:
        raise EvalError("no method given")
    for c in s.categories:
        if c not in CATEGORIES:
            raise EvalError(f"unknown category {c!r} (choose from {', '.join(CATEGORIES)})")
    if not s.categories:
        raise EvalError("no category given")
    if s.split not in ("tune", "heldout", "all"):
        raise EvalError(f"unknown split {s.split!r} (choose from tune, heldout, all)")
    for name, v, lo in (("limit", s.limit, 1), ("max_iters", s.max_iters, 0), ("n_views", s.n_views, 1),
                        ("render_resolution", s.render_resolution, 32), ("surface_points", s.surface_points, 100),
                        ("fd_samples", s.fd_samples, 2), ("preview_resolution", s.preview_resolution, 32)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < lo):
            raise EvalError(f"{name} must be an integer >= {lo}, got {v!r}")


def _model_shas(categories) -> dict:
    from ..models import model_path
    from .suite import _sha256

    out = {}
    for c in categories:
        p = model_path(c)
        if not p.is_file():
            raise EvalError(f"{p}: no default {c} model is shipped in this install")
        out[c] = _sha256(p)
    return out


def select_tasks(settings: EvalSettings, suite: Suite) -> list[SuiteTask]:
    tasks = suite.select(split=settings.split, categories=settings.categories, tasks=settings.tasks,
                         limit=settings.limit)
    if not tasks:
        what = f"--split {settings.split} --categories {','.join(settings.categories)}"
        if settings.tasks:
            what += f" --tasks {','.join(settings.tasks)}"
        raise EvalError(f"no task of suite {suite.name!r} matches {what}")
    return tasks


def run_evaluation(settings: EvalSettings, *, argv=None, report_path=None, log=None) -> dict:
    """Run the pending (task, method) entries, then write the report. Returns a summary dict
    ``{"results", "report", "done", "ran", "failed", "interrupted"}``. Raises EvalError / SuiteError for bad input
    (before any edit runs)."""
    from .report import write_report

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    _check_settings(settings)
    suite = load_suite(settings.suite)
    tasks = select_tasks(settings, suite)
    device = torch.device(settings.device)
    out = Path(settings.out)
    cats = sorted({t.category for t in tasks}, key=CATEGORIES.index)
    header = {"suite": {"name": suite.name, "version": suite.version, "digest": suite.digest,
                        "root": str(suite.root)},
              "models": _model_shas(cats), "settings": settings.key()}
    stale = [c for c in cats if (suite.manifest.get("models") or {}).get(c, {}).get("sha256") not in
             (None, header["models"][c])]
    for c in stale:
        log(f"warning: suite {suite.name!r} was built from another {c} model than the shipped one; handles may be "
            f"off its meshes (such tasks fail at the snap check): rebuild it with "
            f"`python -m tow3d_warp.evaluation.suite --rebuild`")
    store = ResultsStore.open(out / "results.json", header)
    if settings.lpips_weights is not None:
        from .metrics_image import LpipsAlex

        LpipsAlex(settings.lpips_weights)  # fail on a bad file before any edit runs
    if settings.fid_weights is not None:
        from .metrics_image import TorchScriptFeatures

        TorchScriptFeatures(settings.fid_weights)
    pairs = [(t, m) for t in tasks for m in settings.methods]
    pending = [(t, m) for t, m in pairs if entry_key(t.id, m) not in store.entries]
    store.runs.append({"started": _now(), "argv": list(argv) if argv is not None else None,
                       "device": str(device), "device_name": device_description(device),
                       "threads": torch.get_num_threads(), "versions": package_versions(),
                       "engine": engine_revision(),
                       "pending": len(pending), "selected": len(pairs), "suite_built_for_other_models": stale})
    store.save()
    log(f"{out}: {len(pairs)} (task, method) entries selected, {len(pairs) - len(pending)} already done, "
        f"{len(pending)} to run")
    runner = _Runner(settings, suite, store, device, log)
    bar = None
    if settings.progress and pending:
        from tqdm import tqdm

        bar = tqdm(total=len(pairs), initial=len(pairs) - len(pending), unit="edit", dynamic_ncols=True,
                   file=sys.stderr, desc="tow3d eval")
    ran = failed = 0
    interrupted = False
    try:
        current = None
        ctx = None
        for task, method in pending:
            if current != task.id:
                ctx = runner.context(task)
                current = task.id
            if bar is not None:
                bar.set_description_str(f"{task.id} {method}"[:40], refresh=True)
            entry = runner.run_one(ctx, method, bar)
            store.put(entry_key(task.id, method), entry)
            ran += 1
            failed += entry["status"] != "ok"
            if bar is not None:
                bar.update(1)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
    store.runs[-1].update(finished=_now(), ran=ran, failed=failed, interrupted=interrupted)
    store.save()
    if interrupted:
        log(f"{out}/results.json: interrupted; {len(store.entries)} entries kept, rerun the same command to go on")
        return {"results": store.path, "report": None, "done": len(store.entries), "ran": ran, "failed": failed,
                "interrupted": True}
    report = write_report(store, settings, suite, runner=runner, report_path=report_path, log=log)
    return {"results": store.path, "report": report, "done": len(store.entries), "ran": ran, "failed": failed,
            "interrupted": False}


_ASSET_DIRS = ("latents", "previews", "renders", "cache")


def _copy_atomic(src: Path, dest: Path) -> None:
    import shutil

    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest) as tmp:
        shutil.copy2(src, tmp)


def merge_results(out, sources, methods=None) -> tuple[ResultsStore, int]:
    """Merge the entries of other result folders (runs split over processes or machines, e.g. one per method)
    into ``out`` (created from the first source when it has no results.json); with ``methods``, only the
    entries of those methods are taken from the sources. Every source must have been run on the same suite
    (digest) with the same result-changing settings (those of ``shared_settings``) and models as ``out``, and the
    entries of one method must all come from the same EditConfig: the defaults with the overrides the method reads
    (``config_digest_of``, per method; two configurations that cannot be known are refused too); an entry present in
    two places with different contents is refused, and nothing is written when a check fails. For each entry
    added, the runs it came from are appended (indices remapped) and its files (``<task>__<method>.*`` under
    latents/, previews/, renders/ and cache/emb/) are copied over whatever ``out`` holds under that name (leftovers
    of an interrupted run there); shared files (the originals' renders, the FD reference sets) are copied where
    ``out`` has none. Sources that are ``out`` itself or repeat an earlier source are skipped. Returns (store,
    entries added).

    One exception to the one-configuration rule: entries of a method whose configuration is that of the entries
    already taken with RETRY_ONLY_FIELDS at their leaving-out values (``carry_digest``; e.g. a run from before
    ``retry_metric`` existed) are taken where their edit finished in its first attempt, which those fields never
    change, marked ``carried_from`` (their own digest); the others (retried, continued or failed edits) are left
    out, to be run. An entry of the configuration itself that comes later replaces a carried one."""
    out = Path(out)
    target_path = out / "results.json"
    seen = {out.resolve()}
    folders = []
    for d in sources:
        r = Path(d).resolve()
        if r not in seen:
            seen.add(r)
            folders.append(Path(d))
    srcs = [ResultsStore.read(d / "results.json") for d in folders]
    if target_path.exists():
        store = ResultsStore.read(target_path)
    elif srcs:
        store = ResultsStore(target_path, dict(srcs[0].header), {}, [])
    else:
        raise EvalError("nothing to merge: give at least one result folder other than --out")
    entries, runs, models = dict(store.entries), list(store.runs), dict(store.header.get("models") or {})
    # the EditConfig digest of each method's entries, and the file it was first seen in; the defaults digest and
    # the overrides of that file
    digests = {e["method"]: (config_digest_of(store.header, e["method"]), target_path)
               for e in entries.values() if "method" in e}
    recorded = {m: (defaults_digest_of(store.header, m), overrides_of(store.header, m)) for m in digests}
    added: dict[str, tuple[Path, str]] = {}  # entry key -> (source folder, file stem) of every entry taken
    for src, folder in zip(srcs, folders):
        a, b = store.header, src.header
        if (a.get("suite") or {}).get("digest") != (b.get("suite") or {}).get("digest"):
            raise EvalError(f"{src.path}: was run on another suite (digest "
                            f"{str((b.get('suite') or {}).get('digest'))[:12]}) than {target_path} "
                            f"({str((a.get('suite') or {}).get('digest'))[:12]})")
        sa, sb = shared_settings(a.get("settings")), shared_settings(b.get("settings"))
        if sa != sb:
            diff = [k for k in sorted(set(sa) | set(sb)) if sa.get(k) != sb.get(k)]
            raise EvalError(f"{src.path}: was run with other settings than {target_path} (differ: "
                            f"{', '.join(diff)})")
        taken = {k: e for k, e in src.entries.items() if methods is None or e.get("method") in methods}
        carried = set()  # methods whose entries here are of the configuration without the retry-only fields
        for m in sorted({e.get("method") for e in taken.values()} - {None}):
            d = config_digest_of(b, m)
            if m not in digests:
                digests[m] = (d, src.path)
                recorded[m] = (defaults_digest_of(b, m), overrides_of(b, m))
            elif d is not None and d == carry_digest(m, *recorded[m], digests[m][0]):
                carried.add(m)
            elif digests[m][0] != d or d is None:  # two configurations not known are not known to be one
                raise EvalError(f"{src.path}: its {m} entries were computed with another EditConfig "
                                f"({_defaults_note(d)}) than those in {digests[m][1]} "
                                f"({_defaults_note(digests[m][0])})")
        for cat, sha in (b.get("models") or {}).items():
            if models.get(cat) not in (None, sha):
                raise EvalError(f"{src.path}: its {cat} entries come from another {cat} model (sha256 {sha[:12]}, "
                                f"{target_path} has {models[cat][:12]})")
            models[cat] = sha
        run_map: dict[int, int] = {}
        for key, e in taken.items():
            if e.get("method") in carried:
                if key in entries or not _first_attempt_finished(e):
                    continue  # (a retried edit of the other configuration: not this one's)
                e = {**e, "carried_from": config_digest_of(b, e["method"])}
            if key in entries and entries[key].get("carried_from") and not e.get("carried_from"):
                del entries[key]  # (a carried entry gives way to one run with the configuration itself)
            if key in entries:
                same = {k: v for k, v in entries[key].items() if k != "run"} == \
                    {k: v for k, v in e.items() if k != "run"}
                if not same:
                    raise EvalError(f"entry {key!r} is in {src.path} and already in {target_path} with other "
                                    f"results; merge one of them only")
                continue
            e = dict(e)
            r = e.get("run")
            if isinstance(r, int) and 0 <= r < len(src.runs):
                if r not in run_map:
                    run_map[r] = len(runs)
                    runs.append(src.runs[r])
                e["run"] = run_map[r]
            entries[key] = e
            added[key] = (folder, _file_stem(e["task"], e["method"]) if "task" in e and "method" in e else None)
    # every check passed: write the files, then the results
    out.mkdir(parents=True, exist_ok=True)
    for folder, stem in added.values():
        if stem is None:
            continue
        for sub in ("latents", "previews", "renders", "cache/emb"):
            for f in (folder / sub).glob(f"{stem}.*"):
                if f.is_file():
                    _copy_atomic(f, out / sub / f.name)
    for folder in {f for f, _ in added.values()}:
        for sub in _ASSET_DIRS:
            base = folder / sub
            if base.is_dir():
                for f in base.rglob("*"):
                    dest = out / sub / f.relative_to(base)
                    if f.is_file() and not dest.exists():
                        _copy_atomic(f, dest)
    settings = {**(store.header.get("settings") or {}),
                "edit_defaults": {m: recorded[m][0] for m in sorted(digests)},
                "edit_config": {m: d for m, (d, _) in sorted(digests.items())},
                "edit_overrides": {m: recorded[m][1] for m in sorted(digests)}}
    store.header = {**store.header, "models": models, "settings": settings}
    store.entries, store.runs = entries, runs
    store.save()
    return store, len(added)


def _asdict(s: EvalSettings) -> dict:
    d = dataclasses.asdict(s)
    d["out"] = str(d["out"])
    return d
