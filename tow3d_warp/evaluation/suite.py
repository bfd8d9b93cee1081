"""Benchmark suites of drag tasks: loading (:func:`load_suite`) and building the default one
(:func:`build_default_suite`, ``python -m tow3d_warp.evaluation.suite --rebuild``).

A suite is a folder ``suites/<name>/`` (shipped inside the package) or any folder holding::

    manifest.json      {"format": "tow3d-eval-suite", "format_version": 1, "name", "version", "digest",
                        "models": {category: {"sha256"}}, "rules": {...}, "seeds": {...},
                        "tasks": [{"id", "file", "split": "tune"|"heldout", "kind": "drag"|"ground-truth",
                                   "category", "size", "n_handles", "latent"?, "ground_truth"?}, ...]}
    tasks/<id>.json    one task file each, in exactly the format ``tow3d edit --task`` reads
                       (tow3d_warp.edit_cli.check_task): category, seed, handles, targets and the informative keys
                       id, name, displacement, tags, notes; no method (the runner sets it) and no config.
    gt/<id>.pt         ground-truth tasks only: {"ws_geo", "ws_tex"} the latent fitted to the original procedural
                       shape (where the drag starts) and {"intended_ws_geo", "intended_ws_tex"} the latent fitted to
                       the intended (edited) shape. ``tow3d edit --task`` cannot start from a latent file (its task
                       format has no such key); ``tow3d eval`` loads it.

Drag tasks: shapes from fixed seeds of the shipped default models; handles are vertices of the largest connected
piece of the generated mesh on a named part (:data:`PARTS`; e.g. a chair's back top = the highest vertex in the
back half), so they lie on the mesh (distance 0 up to the 5-decimal rounding of the JSON); targets at
:data:`SIZES` displacements along a part's directions (the first direction, in the task's rotation of the list,
that keeps the target inside [-0.49, 0.49]^3). Ground-truth tasks: a procedural shape (tow3d_warp.data.procedural)
and a one-parameter edit of it (:data:`GT_SPECS`), both inverted into the generator with
:func:`tow3d_warp.fit.fit_latent`; the drag has a handle on every part the parameter moves
(:func:`~tow3d_warp.data.procedural.handle_points`: both side edges of a table top for its width, the seat front
and the back top for a chair's leg length), each snapped onto the fitted mesh, each target its handle plus that
point's true displacement. One handle alone would not say such an edit: dragging one edge of a table top widens it
to one side, while the intended shape widens both ways (suite version 1 had that one handle only). The rules are
also written into the manifest.

A model change invalidates a suite (handles no longer on the mesh, latents fitted to another generator): the
manifest records each model file's sha256, tests check that every handle is within the engine's snap tolerance
of the shipped model's mesh, and ``--rebuild`` regenerates the suite (same seeds scanned, same rules).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..metrics import component_labels

__all__ = [
    "BOUND",
    "CATEGORIES",
    "GT_SPECS",
    "PARTS",
    "SIZES",
    "SUITES_DIR",
    "SUITE_VERSION",
    "Suite",
    "SuiteError",
    "SuiteTask",
    "build_default_suite",
    "drag_tasks_for_seed",
    "find_parts",
    "known_suites",
    "load_suite",
    "mesh_main_fraction",
]

SUITES_DIR = Path(__file__).resolve().parent / "suites"
SUITE_FORMAT = "tow3d-eval-suite"
SUITE_FORMAT_VERSION = 1
#: version of the default suite's rules; bump when the rules (not just the models) change
SUITE_VERSION = 2
CATEGORIES = ("chair", "table", "car")
SPLITS = ("tune", "heldout")
KINDS = ("drag", "ground-truth")
#: targets must stay inside this box (the generator's volume is [-0.5, 0.5]^3)
BOUND = 0.49
#: displacement sizes in generator units
SIZES = {"small": 0.03, "medium": 0.06, "large": 0.10}
_S = math.sqrt(0.5)
#: per category: part name -> preferred target directions (a task rotates the list by its variant)
PARTS = {
    "chair": {
        "back_top": ((0, 1, 0), (0, 0, -1), (0, _S, -_S)),
        "front_foot": ((1, 0, 0), (0, 0, 1), (_S, 0, _S)),
        "rear_foot": ((-1, 0, 0), (0, 0, -1), (-_S, 0, -_S)),
    },
    "table": {
        "top_corner": ((0, 1, 0), (_S, 0, _S), (1, 0, 0)),
        "top_edge": ((-1, 0, 0), (0, 1, 0), (0, -1, 0)),
        "foot": ((-_S, 0, -_S), (-1, 0, 0), (0, 0, -1)),
    },
    "car": {
        "roof": ((0, 1, 0), (0, -1, 0)),
        "front_bumper": ((0, 0, 1), (0, 0, -1)),
        "rear_bumper": ((0, 0, -1), (0, 0, 1)),
    },
}
_PART_RULES = {
    "chair": {"back_top": "highest vertex with z below the centre (the back half; the front faces +z)",
              "front_foot": "among vertices within 0.04 of the lowest, x and z above the centre: max (x - cx) + (z - cz)",
              "rear_foot": "among vertices within 0.04 of the lowest, x and z below the centre: max (cx - x) + (cz - z)"},
    "table": {"top_corner": "among vertices within 0.04 of the highest: max (x - cx) + (z - cz)",
              "top_edge": "among vertices within 0.04 of the highest and |z - cz| < 0.05: min x",
              "foot": "among vertices within 0.04 of the lowest, x and z below the centre: max (cx - x) + (cz - z)"},
    "car": {"roof": "among vertices with |x - cx| < 0.05: max y",
            "front_bumper": "among vertices with |x - cx| < 0.05: max z",
            "rear_bumper": "among vertices with |x - cx| < 0.05: min z"},
}
#: the task plan per category: (seed index, part indices, size, direction variant); seeds 0-3 tune, 0-1 held-out
_TUNE_PLAN = ((0, (0,), "small", 0), (0, (0, 1), "medium", 0), (1, (1,), "large", 0), (1, (2,), "small", 0),
              (2, (0,), "large", 1), (2, (2,), "medium", 1), (3, (1,), "medium", 1), (3, (0, 2), "small", 1))
_HELDOUT_PLAN = ((0, (0,), "medium", 0), (0, (1,), "small", 1), (1, (2,), "large", 0), (1, (0, 1), "medium", 1))
N_TUNE_SEEDS, N_HELDOUT_SEEDS = 4, 2
SEED_SCAN = tuple(range(41))
MIN_MAIN_FRACTION = 0.90
#: ground-truth tasks per category: (split, procedural parameter); seeds from GT_SEED_START[split] upwards
GT_SPECS = {
    "chair": (("tune", "back_height"), ("tune", "leg_length"), ("heldout", "back_height")),
    "table": (("tune", "top_width"), ("tune", "height"), ("heldout", "top_width")),
    "car": (("tune", "roof_height"), ("tune", "length"), ("heldout", "roof_height")),
}
GT_SEED_START = {"tune": 7000, "heldout": 8000}
GT_DISPLACEMENT = 0.06
GT_MAX_SNAP = 0.015
GT_MAX_TRIES = 6
GT_FIT_STEPS = 300


class SuiteError(ValueError):
    """A suite that cannot be found or used; the message names the file and the problem."""


# --------------------------------------------------------------------------------------------------------------
# loading


@dataclass(frozen=True)
class SuiteTask:
    """One task of a suite.

    ``task`` is the task file's dict (the format ``tow3d edit --task`` reads); ``latent`` the ground-truth latent
    file (None for drag tasks); ``ground_truth`` the manifest's record of the intended edit (None for drag tasks).
    """

    id: str
    category: str
    split: str
    kind: str
    size: str
    path: Path
    task: dict
    latent: Path | None = None
    ground_truth: dict | None = None

    @property
    def name(self) -> str:
        return str(self.task.get("name", self.id))

    @property
    def handles(self) -> list:
        return self.task["handles"]

    @property
    def targets(self) -> list:
        return self.task["targets"]

    @property
    def displacement(self) -> float:
        return float(self.task.get("displacement", float("nan")))

    @property
    def n_handles(self) -> int:
        return len(self.task["handles"])

    def load_latent(self, device=None) -> dict:
        """The ground-truth latents ``{"ws_geo", "ws_tex", "intended_ws_geo", "intended_ws_tex"}`` (float32)."""
        if self.latent is None:
            raise SuiteError(f"task {self.id} is not a ground-truth task: it has no latent")
        try:
            d = torch.load(self.latent, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise SuiteError(f"{self.latent}: latent file of task {self.id} not found") from None
        except Exception as exc:  # noqa: BLE001 - torch raises many types for broken files
            raise SuiteError(f"{self.latent}: cannot read the latent of task {self.id} ({type(exc).__name__})") \
                from None
        keys = ("ws_geo", "ws_tex", "intended_ws_geo", "intended_ws_tex")
        if not isinstance(d, dict) or any(not isinstance(d.get(k), torch.Tensor) for k in keys):
            raise SuiteError(f"{self.latent}: must hold tensors {', '.join(keys)}")
        return {k: d[k].float().to(device) for k in keys}


@dataclass(frozen=True)
class Suite:
    name: str
    version: int
    digest: str
    root: Path
    tasks: tuple
    manifest: dict

    def ids(self) -> list[str]:
        return [t.id for t in self.tasks]

    def select(self, *, split: str = "all", categories=None, tasks=None, limit: int | None = None) -> list[SuiteTask]:
        """Tasks in suite order filtered by split ("tune", "heldout" or "all"), categories, task ids/names
        (exact, or fnmatch patterns such as ``chair-t0*``), then at most ``limit`` per category."""
        import fnmatch

        out = []
        per_cat: dict[str, int] = {}
        for t in self.tasks:
            if split != "all" and t.split != split:
                continue
            if categories is not None and t.category not in categories:
                continue
            if tasks is not None and not any(fnmatch.fnmatchcase(t.id, p) or t.name == p for p in tasks):
                continue
            if limit is not None and per_cat.get(t.category, 0) >= limit:
                continue
            per_cat[t.category] = per_cat.get(t.category, 0) + 1
            out.append(t)
        return out


def known_suites() -> list[str]:
    """Names of the suites shipped in the package."""
    if not SUITES_DIR.is_dir():
        return []
    return sorted(p.name for p in SUITES_DIR.iterdir() if (p / "manifest.json").is_file())


def _suite_root(name_or_path) -> Path:
    s = os.fspath(name_or_path)
    cand = SUITES_DIR / s
    if "/" not in s and (cand / "manifest.json").is_file():
        return cand
    p = Path(s).expanduser()
    if (p / "manifest.json").is_file():
        return p
    if p.is_file() and p.name == "manifest.json":
        return p.parent
    known = ", ".join(known_suites()) or "(none)"
    raise SuiteError(f"unknown suite {s!r} (shipped suites: {known}; or give a folder holding manifest.json)")


def _digest(root: Path, entries: list[dict]) -> str:
    """sha256 over the task files' bytes and the ground-truth latents' tensor values, in task order."""
    h = hashlib.sha256()
    for e in entries:
        h.update(e["id"].encode())
        h.update((root / e["file"]).read_bytes())
        if e.get("latent"):
            d = torch.load(root / e["latent"], map_location="cpu", weights_only=True)
            for k in sorted(d):
                if isinstance(d[k], torch.Tensor):
                    h.update(k.encode())
                    h.update(d[k].float().contiguous().numpy().tobytes())
    return h.hexdigest()


def load_suite(name_or_path="default", *, verify_digest: bool = True) -> Suite:
    """Load a suite by name (a folder under ``suites/``) or path; every task file is read with
    ``tow3d_warp.edit_cli.load_task`` and checked further (category, one target per handle, targets in the box,
    unique ids, split, kind, latent files). Raises :class:`SuiteError` naming the file and the problem."""
    from ..edit_cli import TaskError, load_task

    root = _suite_root(name_or_path)
    mpath = root / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise SuiteError(f"{mpath}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    except OSError as exc:
        raise SuiteError(f"{mpath}: cannot read ({exc.strerror})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SUITE_FORMAT:
        raise SuiteError(f"{mpath}: not a suite manifest (no 'format': {SUITE_FORMAT!r})")
    if manifest.get("format_version") != SUITE_FORMAT_VERSION:
        raise SuiteError(f"{mpath}: unsupported suite format version {manifest.get('format_version')!r} "
                         f"(this tow3d_warp reads version {SUITE_FORMAT_VERSION})")
    entries = manifest.get("tasks")
    if not isinstance(entries, list) or not entries:
        raise SuiteError(f"{mpath}: 'tasks' must be a non-empty list")
    tasks, seen = [], set()
    for i, e in enumerate(entries):
        where = f"{mpath}: task {i}"
        if not isinstance(e, dict) or not all(isinstance(e.get(k), str) for k in ("id", "file", "split", "kind",
                                                                                   "category")):
            raise SuiteError(f"{where}: needs string fields id, file, split, kind, category")
        tid = e["id"]
        if tid in seen:
            raise SuiteError(f"{where}: duplicate task id {tid!r}")
        seen.add(tid)
        if e["split"] not in SPLITS:
            raise SuiteError(f"{where} ({tid}): split must be one of {', '.join(SPLITS)}, got {e['split']!r}")
        if e["kind"] not in KINDS:
            raise SuiteError(f"{where} ({tid}): kind must be one of {', '.join(KINDS)}, got {e['kind']!r}")
        try:
            task = load_task(root / e["file"])
        except TaskError as exc:
            raise SuiteError(str(exc)) from None
        src = str(root / e["file"])
        cat = task.get("category")
        if cat != e["category"] or cat not in CATEGORIES:
            raise SuiteError(f"{src}: category {cat!r} does not match the manifest's {e['category']!r} or is not "
                             f"one of {', '.join(CATEGORIES)}")
        for key in ("handles", "targets"):
            if key not in task:
                raise SuiteError(f"{src}: missing {key!r}")
        if len(task["handles"]) != len(task["targets"]):
            raise SuiteError(f"{src}: {len(task['handles'])} handles but {len(task['targets'])} targets")
        for t in task["targets"]:
            if max(abs(float(x)) for x in t) > BOUND + 1e-9:
                raise SuiteError(f"{src}: target {t} lies outside [-{BOUND}, {BOUND}]^3")
        latent = None
        if e["kind"] == "ground-truth":
            if not isinstance(e.get("latent"), str) or not isinstance(e.get("ground_truth"), dict):
                raise SuiteError(f"{where} ({tid}): a ground-truth task needs 'latent' (file) and 'ground_truth'")
            latent = root / e["latent"]
            if not latent.is_file():
                raise SuiteError(f"{latent}: latent file of task {tid} not found")
        elif "seed" not in task:
            raise SuiteError(f"{src}: a drag task needs a 'seed'")
        tasks.append(SuiteTask(tid, cat, e["split"], e["kind"], str(e.get("size", "")), root / e["file"], task,
                               latent, e.get("ground_truth")))
    digest = _digest(root, entries)
    if verify_digest and manifest.get("digest") not in (None, digest):
        raise SuiteError(f"{mpath}: the task files do not match the manifest's digest (edited by hand? rebuild "
                         f"with `python -m tow3d_warp.evaluation.suite --rebuild`, or set 'digest' to null)")
    return Suite(str(manifest.get("name", root.name)), int(manifest.get("version", 0)), digest, root, tuple(tasks),
                 manifest)


# --------------------------------------------------------------------------------------------------------------
# finding parts on a generated mesh


def _main_component(verts: torch.Tensor, faces: torch.Tensor) -> tuple[np.ndarray, float]:
    """(vertices of the largest piece by area (K, 3) float64, its share of the total area)."""
    v = verts.detach().double().cpu()
    f = faces.detach().long().cpu()
    if f.shape[0] == 0:
        return np.zeros((0, 3)), 0.0
    label = component_labels(f, v.shape[0])
    area = 0.5 * torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).norm(dim=1)
    face_label = label[f[:, 0]]
    uniq, inv = torch.unique(face_label, return_inverse=True)
    per = torch.zeros(uniq.numel(), dtype=torch.float64).index_add_(0, inv, area)
    best = int(torch.argmax(per))
    total = float(per.sum())
    keep = torch.unique(f[face_label == uniq[best]].reshape(-1))
    return v[keep].numpy(), (float(per[best]) / total if total > 0 else 0.0)


def mesh_main_fraction(verts: torch.Tensor, faces: torch.Tensor) -> float:
    """Share of the surface area in the largest connected piece (the suite's seed-selection score)."""
    return _main_component(verts, faces)[1]


def find_parts(category: str, verts: torch.Tensor, faces: torch.Tensor) -> dict[str, list[float]]:
    """The named parts (:data:`PARTS`, rules in the module's ``_PART_RULES``) of a generated mesh: part name ->
    a vertex of its largest connected piece, as ``[x, y, z]`` floats."""
    if category not in PARTS:
        raise SuiteError(f"unknown category {category!r} (choose from {', '.join(CATEGORIES)})")
    v, _ = _main_component(verts, faces)
    if v.shape[0] == 0:
        raise SuiteError(f"the {category} mesh is empty: no parts to find")
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    c = (v.min(0) + v.max(0)) / 2
    cx, cz = c[0], c[2]

    def pick(mask, score, fallback_mask=None):
        m = mask if mask.any() else (fallback_mask if fallback_mask is not None and fallback_mask.any()
                                     else np.ones_like(mask))
        s = np.where(m, score, -np.inf)
        return v[int(np.argmax(s))].tolist()

    low = y < y.min() + 0.04
    high = y > y.max() - 0.04
    central = np.abs(x - cx) < 0.05
    if category == "chair":
        return {"back_top": pick(z < cz, y),
                "front_foot": pick(low & (x > cx) & (z > cz), (x - cx) + (z - cz), low),
                "rear_foot": pick(low & (x < cx) & (z < cz), (cx - x) + (cz - z), low)}
    if category == "table":
        return {"top_corner": pick(high, (x - cx) + (z - cz)),
                "top_edge": pick(high & (np.abs(z - cz) < 0.05), -x, high),
                "foot": pick(low & (x < cx) & (z < cz), (cx - x) + (cz - z), low)}
    return {"roof": pick(central, y), "front_bumper": pick(central, z), "rear_bumper": pick(central, -z)}


def _target(category: str, part: str, handle, size: float, variant: int) -> list[float]:
    dirs = PARTS[category][part]
    k = variant % len(dirs)
    for d in dirs[k:] + dirs[:k]:
        t = [h + size * di for h, di in zip(handle, d)]
        if max(abs(ti) for ti in t) <= BOUND:
            return t
    raise SuiteError(f"no direction of part {part} keeps a {size} displacement of {handle} inside "
                     f"[-{BOUND}, {BOUND}]^3")


def _r(p) -> list[float]:
    return [round(float(x), 5) for x in p]


def drag_tasks_for_seed(category: str, seed: int, parts: dict, plan_rows, split: str) -> list[dict]:
    """The task dicts (without id) of one seed for the given plan rows ``(part indices, size, variant)``."""
    names = list(PARTS[category])
    out = []
    for part_idx, size, variant in plan_rows:
        ps = [names[i] for i in part_idx]
        handles = [_r(parts[p]) for p in ps]
        targets = [_r(_target(category, p, h, SIZES[size], variant)) for p, h in zip(ps, handles)]
        what = " + ".join(p.replace("_", " ") for p in ps)
        out.append({
            "name": f"{category} seed {seed}: {what}, {size} ({SIZES[size]:g})",
            "category": category, "seed": int(seed), "handles": handles, "targets": targets,
            "displacement": SIZES[size],
            "tags": ["drag", split, size, "single" if len(ps) == 1 else "multi", *ps],
        })
    return out


# --------------------------------------------------------------------------------------------------------------
# building the default suite


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_json(path: Path, obj) -> None:
    from ..export import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1) + "\n")


def _select_seeds(fractions: dict[int, float]) -> tuple[list[int], list[int]]:
    ranked = sorted(fractions, key=lambda s: (-round(fractions[s], 6), s))
    eligible = [s for s in ranked if fractions[s] >= MIN_MAIN_FRACTION]
    pool = (eligible + [s for s in ranked if s not in eligible])[:N_TUNE_SEEDS + N_HELDOUT_SEEDS]
    held = [pool[i] for i in (2, 5) if i < len(pool)]
    tune = [s for s in pool if s not in held]
    return tune, held


def _gt_value(shape, name: str) -> tuple[float, float]:
    """(new value, resulting handle displacement) of an edit of ``name`` whose handle moves ~GT_DISPLACEMENT."""
    from ..data.procedural import edit_range, handle_point

    cur = float(getattr(shape.params, name))
    h0 = np.array(handle_point(shape.category, shape.params, name))
    eps = 0.01
    h1 = np.array(handle_point(shape.category, shape.params.with_changes(**{name: cur + eps}), name))
    rate = float(np.linalg.norm(h1 - h0)) / eps
    delta = GT_DISPLACEMENT / max(rate, 1e-6)
    lo, hi = edit_range(shape, name)
    if cur + delta <= hi:
        value = cur + delta
    elif cur - delta >= lo:
        value = cur - delta
    else:
        value = hi if hi - cur >= cur - lo else lo
    h2 = np.array(handle_point(shape.category, shape.params.with_changes(**{name: value}), name))
    return float(value), float(np.linalg.norm(h2 - h0))


def gt_drag(mesh, shape, edit) -> tuple[list, list, list[float]]:
    """(handles, targets, snap distances) of a ground-truth drag on ``mesh`` (the original's fitted mesh): the points
    :func:`~tow3d_warp.data.procedural.handle_points` gives for the edited parameter (every part it moves), each
    snapped onto ``mesh``; each target is its snapped handle plus that point's true displacement, kept in the box."""
    from ..data.procedural import handle_points
    from ..geometry import closest_points_on_mesh

    h_true = np.array(handle_points(shape.category, shape.params, edit.name), dtype=np.float64)
    t_true = np.array(handle_points(shape.category, edit.edited.params, edit.name), dtype=np.float64)
    snapped, dist, _ = closest_points_on_mesh(torch.tensor(h_true, dtype=torch.float32), mesh.verts, mesh.faces)
    h = snapped.double().cpu().numpy()
    t = np.clip(h + (t_true - h_true), -BOUND, BOUND)
    return [_r(q) for q in h], [_r(q) for q in t], [float(d) for d in dist]


def _build_gt_task(model, category: str, split: str, param: str, seed_start: int, *, fit_steps: int, log,
                   used: set) -> tuple[dict, dict, dict]:
    """(task dict, manifest ground_truth record, latent dict) of one ground-truth task."""
    from ..data.procedural import edit_shape, handle_points, make_shape
    from ..fit import fit_latent, target_sdf_loss

    trained = set(model.shape_names)
    tried = []
    seed = seed_start
    while len(tried) < GT_MAX_TRIES:
        if f"{category}-seed{seed}" in trained or (category, seed) in used:
            seed += 1
            continue
        shape = make_shape(category, seed)
        value, disp = _gt_value(shape, param)
        if disp < 0.5 * GT_DISPLACEMENT:
            tried.append({"seed": seed, "rejected": f"the {param} range allows only a {disp:.3f} displacement"})
            log(f"  {category} seed {seed} rejected: {tried[-1]['rejected']}")
            seed += 1
            continue
        edit = edit_shape(shape, param, value)
        log(f"  fit {category} seed {seed} ({param} {edit.old_value:.4f} -> {edit.new_value:.4f}, "
            f"handle moves {disp:.4f})")
        fit0 = fit_latent(model, shape, steps=fit_steps, seed=0)
        handles, targets, snap = gt_drag(fit0.mesh(model), shape, edit)
        if max(snap) > GT_MAX_SNAP:
            i = int(np.argmax(snap))
            tried.append({"seed": seed, "rejected": f"the fitted mesh is {snap[i]:.4f} from handle point {i + 1} "
                                                    f"(more than {GT_MAX_SNAP})"})
            log(f"    rejected: {tried[-1]['rejected']}")
            seed += 1
            continue
        fit1 = fit_latent(model, edit.edited, steps=fit_steps, seed=0, init=(fit0.ws_geo, fit0.ws_tex))
        used.add((category, seed))
        task = {
            "name": f"{category} procedural seed {seed}: {param.replace('_', ' ')} {edit.old_value:.3f} -> "
                    f"{edit.new_value:.3f} (ground truth)",
            "category": category, "handles": handles, "targets": targets, "displacement": round(disp, 5),
            "tags": ["ground-truth", split, param],
        }
        gt = {
            "param": param, "procedural_seed": seed, "old_value": edit.old_value, "new_value": edit.new_value,
            "handle_true": _r(edit.handle), "target_true": _r(edit.target),
            "handles_true": [_r(q) for q in handle_points(category, shape.params, param)],
            "targets_true": [_r(q) for q in handle_points(category, edit.edited.params, param)],
            "snap_distance": [round(d, 6) for d in snap],
            "source": edit.source.to_dict(), "edited": edit.edited.to_dict(),
            "fit": {"steps": fit_steps, "seed": 0, "mode": fit0.mode, "intended_init": "the original's fit",
                    "sdf_loss_original": target_sdf_loss(model, fit0.ws_geo, shape),
                    "sdf_loss_intended": target_sdf_loss(model, fit1.ws_geo, edit.edited)},
            "rejected_seeds": tried,
        }
        latent = {"ws_geo": fit0.ws_geo.float().cpu().contiguous(), "ws_tex": fit0.ws_tex.float().cpu().contiguous(),
                  "intended_ws_geo": fit1.ws_geo.float().cpu().contiguous(),
                  "intended_ws_tex": fit1.ws_tex.float().cpu().contiguous()}
        return task, gt, latent
    raise SuiteError(f"no usable procedural {category} seed for a {param} ground-truth task from {seed_start} "
                     f"({GT_MAX_TRIES} tries: {tried})")


def _rules() -> dict:
    return {
        "seed_selection": (f"scan seeds {SEED_SCAN[0]}..{SEED_SCAN[-1]} of the shipped default model (its truncation "
                           f"psi); score = share of the mesh's surface area in its largest connected piece (faces "
                           f"sharing a vertex index); seeds with score >= {MIN_MAIN_FRACTION} ranked by score "
                           f"(ties: lower seed), the best {N_TUNE_SEEDS + N_HELDOUT_SEEDS} taken (topped up by rank "
                           f"if fewer qualify); ranks 3 and 6 are held out, ranks 1, 2, 4, 5 tune"),
        "handles": "a vertex of the largest connected piece, on a named part: " + json.dumps(_PART_RULES),
        "targets": (f"handle + size * direction, sizes {SIZES}; directions per part {json.dumps(PARTS)}; a task "
                    f"takes the first direction (from its variant on, cyclically) keeping the target inside "
                    f"[-{BOUND}, {BOUND}]^3; coordinates rounded to 5 decimals"),
        "plan": {"tune": [list(r) for r in _TUNE_PLAN], "heldout": [list(r) for r in _HELDOUT_PLAN],
                 "row": "(seed index, part indices into the category's PARTS order, size, direction variant)"},
        "ground_truth": (f"per category {json.dumps(GT_SPECS)}; procedural seeds from {GT_SEED_START}[split] + 100 k "
                         f"upwards for the k-th task (k = 1, 2, ...) of a split, "
                         f"skipping the model's training shapes and seeds whose fitted mesh is more than "
                         f"{GT_MAX_SNAP} from one of the parameter's handle points (procedural.handle_points: "
                         f"one on every part the parameter moves, e.g. both side edges of a table top for its "
                         f"width); the parameter moves so that its first handle point moves ~{GT_DISPLACEMENT} (up "
                         f"if the edit range allows, else down); fit_latent (w+, {GT_FIT_STEPS} steps, seed 0) of "
                         f"the original from the mean latent and of the intended shape from the original's fit; "
                         f"drag handles = the handle points snapped onto the original's fitted mesh, each target = "
                         f"its handle + that point's true displacement (suite version 1 had the first handle only)"),
    }


def build_default_suite(out_dir=None, *, categories=CATEGORIES, seeds=SEED_SCAN, fit_steps: int = GT_FIT_STEPS,
                        ground_truth: bool = True, device=None, log=None) -> Path:
    """(Re)build the default suite into ``out_dir`` (default: the package's ``suites/default``), replacing it.

    Deterministic for given models (the seeds, parts and targets follow the rules above; the latent fits are
    deterministic on one device). Takes about 1 minute for the drag tasks plus ~1 minute per ground-truth task on
    one CPU thread. Returns the folder."""
    from ..models import load_default, model_path

    log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    out = Path(out_dir) if out_dir is not None else SUITES_DIR / "default"
    stage = out.with_name(f".{out.name}.building")
    if stage.exists():
        import shutil

        shutil.rmtree(stage)
    (stage / "tasks").mkdir(parents=True)
    entries, seeds_info, models = [], {}, {}
    for cat in categories:
        model = load_default(cat, device)
        models[cat] = {"file": f"tow3d_warp/models/{cat}.pt", "sha256": _sha256(model_path(cat)),
                       "truncation_psi": model.truncation_psi}
        log(f"{cat}: scanning seeds {seeds[0]}..{seeds[-1]}")
        fractions, meshes = {}, {}
        for s in seeds:
            m = model.mesh(int(s))
            fractions[int(s)] = mesh_main_fraction(m.verts, m.faces)
            meshes[int(s)] = m
        tune, held = _select_seeds(fractions)
        seeds_info[cat] = {"scanned": [int(seeds[0]), int(seeds[-1])],
                           "main_fraction": {str(s): round(f, 4) for s, f in fractions.items()},
                           "tune": tune, "heldout": held}
        log(f"  tune seeds {tune}, held-out seeds {held}")
        n = {"tune": 0, "heldout": 0}
        for split, seed_list, plan in (("tune", tune, _TUNE_PLAN), ("heldout", held, _HELDOUT_PLAN)):
            for si, part_idx, size, variant in plan:
                if si >= len(seed_list):
                    continue
                seed = seed_list[si]
                m = meshes[seed]
                parts = find_parts(cat, m.verts, m.faces)
                (task,) = drag_tasks_for_seed(cat, seed, parts, [(part_idx, size, variant)], split)
                n[split] += 1
                tid = f"{cat}-{'t' if split == 'tune' else 'h'}{n[split]:02d}"
                task = {"id": tid, **task}
                _write_json(stage / "tasks" / f"{tid}.json", task)
                entries.append({"id": tid, "file": f"tasks/{tid}.json", "split": split, "kind": "drag",
                                "category": cat, "size": size, "n_handles": len(task["handles"])})
        del meshes
        if ground_truth:
            used: set = set()
            ng = {"tune": 0, "heldout": 0}
            for split, param in GT_SPECS[cat]:
                ng[split] += 1
                tid = f"{cat}-g{'t' if split == 'tune' else 'h'}{ng[split]:02d}"
                task, gt, latent = _build_gt_task(model, cat, split, param,
                                                  GT_SEED_START[split] + 100 * ng[split], fit_steps=fit_steps,
                                                  log=log, used=used)
                task = {"id": tid, **task, "notes": f"ground-truth task: starts from the latent fitted to the "
                                                    f"procedural shape, gt/{tid}.pt (tow3d eval loads it; "
                                                    f"tow3d edit --task has no latent key and would use seed 0)"}
                _write_json(stage / "tasks" / f"{tid}.json", task)
                (stage / "gt").mkdir(exist_ok=True)
                torch.save(latent, stage / "gt" / f"{tid}.pt")
                size = min(SIZES, key=lambda k: abs(SIZES[k] - task["displacement"]))
                entries.append({"id": tid, "file": f"tasks/{tid}.json", "split": split, "kind": "ground-truth",
                                "category": cat, "size": size, "n_handles": len(task["handles"]), "latent": f"gt/{tid}.pt",
                                "ground_truth": gt})
    manifest = {
        "format": SUITE_FORMAT, "format_version": SUITE_FORMAT_VERSION, "name": out.name, "version": SUITE_VERSION,
        "digest": _digest(stage, entries),
        "built_by": "python -m tow3d_warp.evaluation.suite --rebuild",
        "models": models, "rules": _rules(), "seeds": seeds_info,
        "splits": {s: [e["id"] for e in entries if e["split"] == s] for s in SPLITS},
        "tasks": entries,
    }
    _write_json(stage / "manifest.json", manifest)
    if out.exists():
        import shutil

        old = out.with_name(f".{out.name}.old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(out, old)
        os.replace(stage, out)
        shutil.rmtree(old)
    else:
        os.replace(stage, out)
    log(f"{out}: {len(entries)} tasks ({sum(e['split'] == 'tune' for e in entries)} tune, "
        f"{sum(e['split'] == 'heldout' for e in entries)} held-out; "
        f"{sum(e['kind'] == 'ground-truth' for e in entries)} ground-truth)")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tow3d_warp.evaluation.suite",
                                description="Build (or list) the evaluation suites.")
    p.add_argument("--rebuild", action="store_true", help="rebuild the default suite from the shipped models")
    p.add_argument("--out", default=None, help="folder to build into (default: the package's suites/default)")
    p.add_argument("--categories", default=",".join(CATEGORIES), help="comma-separated (default: all)")
    p.add_argument("--fit-steps", type=int, default=GT_FIT_STEPS, help=f"latent-fit steps (default {GT_FIT_STEPS})")
    p.add_argument("--no-ground-truth", action="store_true", help="drag tasks only (no latent fits)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = p.parse_args(argv)
    cats = tuple(c for c in args.categories.split(",") if c)
    bad = [c for c in cats if c not in CATEGORIES]
    if bad:
        p.error(f"unknown category {bad[0]!r} (choose from {', '.join(CATEGORIES)})")
    if not args.rebuild:
        for name in known_suites():
            s = load_suite(name)
            print(f"{name}: version {s.version}, {len(s.tasks)} tasks, digest {s.digest[:12]}")
        return 0
    torch.set_num_threads(max(1, args.threads))
    build_default_suite(args.out, categories=cats, fit_steps=args.fit_steps, ground_truth=not args.no_ground_truth)
    return 0


if __name__ == "__main__":
    sys.exit(main())
