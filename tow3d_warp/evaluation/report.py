"""The markdown report of an evaluation: the paper's Tables 1-3, edit success, ground truth, a plain verdict against
the issue's goals, and PNG figures (a qualitative grid like the paper's Fig. 3 and per-metric bar charts).

Every table is computed per split (tuning and held-out reported separately) from ``results.json`` alone, plus
FD-EffNet (and FID) which need a reference set: ``fd_samples`` unedited samples (seeds ``REFERENCE_SEED0 + k``)
of each category's model, rendered from the same evaluation views; their renders and embeddings are cached under
``OUT/cache/``.

Averages are *paired*: a table's per-category mean of a metric runs over the drag tasks of that category for which
every method of the table has a finished ("ok") entry with that metric, so the methods are compared on the same
tasks; the "Average" row is the mean of the category means (as the paper's). Ground-truth tasks appear in the
edit-success and ground-truth tables, not in Tables 1-3. Mesh distances are reported x100 (the shapes live in
[-0.5, 0.5]^3, so 1.0 = 1 % of the box).
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import torch

from .figures import METHOD_LABELS, bar_chart, difference_plot, image_grid
from .runner import METHOD_ORDER, EvalSettings, ResultsStore, _file_stem, _now, _to_uint8
from .stats import binomial_two_sided, paired_difference

__all__ = ["GOALS", "REFERENCE_SEED0", "write_report"]

REFERENCE_SEED0 = 100_000
CAT_ORDER = ("chair", "car", "table")  # the paper's row order
SPLIT_TITLES = {"tune": "Tuning split", "heldout": "Held-out split"}
#: metric -> (label, higher is better, decimals)
METRICS = {
    "psnr": ("PSNR", True, 2),
    "ssim": ("SSIM", True, 3),
    "effnet_perceptual": ("EffNet-perceptual", False, 3),
    "lpips": ("LPIPS", False, 3),
    "fd_effnet": ("FD-EffNet", False, 1),
    "fid": ("FID (Inception)", False, 1),
    "hausdorff": ("HD x100", False, 2),
    "chamfer": ("CD-L1 x100", False, 3),
}
GOALS = {"hd_ratio": 0.5, "psnr_gain": 3.0, "reached_share": 0.95}
_ENTRY_METRICS = {
    "psnr": lambda e: e["image"]["psnr"],
    "ssim": lambda e: e["image"]["ssim"],
    "effnet_perceptual": lambda e: e["image"]["effnet_perceptual"],
    "lpips": lambda e: e["image"].get("lpips"),
    "hausdorff": lambda e: None if e["mesh"]["hausdorff"] is None else 100 * e["mesh"]["hausdorff"],
    "chamfer": lambda e: None if e["mesh"]["chamfer_l1"] is None else 100 * e["mesh"]["chamfer_l1"],
}


def _label(m: str) -> str:
    return METHOD_LABELS.get(m, m).replace(" (a)", "")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _mean(vs):
    vs = [v for v in vs if _finite(v)]
    return sum(vs) / len(vs) if vs else None


def _f(v, d: int) -> str:
    return "n/a" if not _finite(v) else f"{v:.{d}f}"


class _Resources:
    """Models and networks for the reference sets (shared with the runner when there is one)."""

    def __init__(self, settings: EvalSettings, runner=None):
        self.s = settings
        self.runner = runner
        self.device = torch.device(settings.device)
        self._models: dict = {}
        self._net = None
        self._fid = None

    def model(self, cat):
        if self.runner is not None:
            return self.runner.model(cat)
        from ..models import load_default

        if cat not in self._models:
            self._models[cat] = load_default(cat, self.device)
        return self._models[cat]

    def net(self):
        if self.runner is not None:
            return self.runner.metric_net()
        if self._net is None:
            from .metrics_image import EffNetPerceptual

            self._net = EffNetPerceptual(self.s.render_resolution, device=self.device)
        return self._net

    def fid(self):
        if self.s.fid_weights is None:
            return None
        if self._fid is None:
            from .metrics_image import TorchScriptFeatures

            self._fid = TorchScriptFeatures(self.s.fid_weights, device=self.device)
        return self._fid


class _Report:
    def __init__(self, store: ResultsStore, settings: EvalSettings, suite, res: _Resources, log):
        self.store = store
        self.s = settings
        self.suite = suite
        self.res = res
        self.log = log
        self.out = Path(settings.out)
        self.cache = self.out / "cache"
        self.entries = store.entries
        self.methods = [m for m in METHOD_ORDER if any(e["method"] == m for e in self.entries.values())]
        self.splits = [s for s in ("tune", "heldout") if any(e["split"] == s for e in self.entries.values())]
        self._emb: dict = {}
        self._ref: dict = {}
        self._fd: dict = {}
        self._diffs: dict = {}  # (split, metric, a, b, both_reached) -> differences(); the tables ask more than once
        self._shapes = {t.id: f"{t.category}-seed{t.task['seed']}" for t in getattr(suite, "tasks", ()) or ()
                        if "seed" in t.task}

    # ------------------------------------------------------------------ selections

    def tasks(self, split, cat, kind="drag") -> list[str]:
        ids = []
        for e in self.entries.values():
            if e["split"] == split and e["category"] == cat and e["kind"] == kind and e["task"] not in ids:
                ids.append(e["task"])
        return ids

    def entry(self, task, method):
        return self.entries.get(f"{task}/{method}")

    def cats(self, split) -> list[str]:
        return [c for c in CAT_ORDER if any(e["split"] == split and e["category"] == c for e in self.entries.values())]

    def paired(self, split, cat, methods, metric) -> list[str]:
        out = []
        for t in self.tasks(split, cat):
            es = [self.entry(t, m) for m in methods]
            if all(e is not None and e["status"] == "ok" for e in es):
                if metric in _ENTRY_METRICS and not all(_finite(_ENTRY_METRICS[metric](e)) for e in es):
                    continue
                out.append(t)
        return out

    def table_values(self, split, methods, metric) -> tuple[dict, dict]:
        """({(cat | "average", method): value}, {cat: n tasks})"""
        vals, ns = {}, {}
        for cat in self.cats(split):
            tasks = self.paired(split, cat, methods, metric)
            ns[cat] = len(tasks)
            for m in methods:
                if not tasks:
                    vals[(cat, m)] = None
                elif metric in ("fd_effnet", "fid"):
                    vals[(cat, m)] = self.frechet(cat, m, tasks, metric)
                else:
                    vals[(cat, m)] = _mean(_ENTRY_METRICS[metric](self.entry(t, m)) for t in tasks)
        for m in methods:
            vals[("average", m)] = _mean(vals[(c, m)] for c in self.cats(split))
        return vals, ns

    def image_metrics(self) -> list[str]:
        ms = ["psnr", "ssim", "effnet_perceptual"]
        if any("lpips" in (e.get("image") or {}) for e in self.entries.values()):
            ms.append("lpips")
        return ms

    def mesh_metrics(self) -> list[str]:
        ms = ["fd_effnet"]
        if self.s.fid_weights is not None:
            ms.append("fid")
        return ms + ["hausdorff", "chamfer"]

    # ------------------------------------------------------------------ Frechet distances

    def _embeddings(self, stem: str, kind: str) -> torch.Tensor | None:
        key = (stem, kind)
        if key in self._emb:
            return self._emb[key]
        path = self.cache / "emb" / f"{stem}.pt"
        d = torch.load(path, weights_only=True) if path.is_file() else {}
        if kind not in d:
            rpath = self.out / "renders" / f"{stem}.pt"
            if not rpath.is_file():
                return None
            imgs = torch.load(rpath, weights_only=True).float() / 255.0
            net = self.res.net() if kind == "effnet" else self.res.fid()
            d[kind] = net.embed(imgs.to(self.res.device))
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(d, path)
        self._emb[key] = d[kind]
        return d[kind]

    def _reference(self, cat: str, kind: str) -> torch.Tensor:
        from .metrics_image import render_views

        n, v, r = self.s.fd_samples, self.s.n_views, self.s.render_resolution
        stem = f"reference-{cat}-{n}x{v}-{r}px"
        key = (stem, kind)
        if key in self._ref:
            return self._ref[key]
        rpath = self.cache / f"{stem}.pt"
        if rpath.is_file():
            d = torch.load(rpath, weights_only=True)
        else:
            model = self.res.model(cat)
            imgs = []
            for k in range(n):
                mesh = model.mesh(REFERENCE_SEED0 + k)
                imgs.append(_to_uint8(render_views(mesh.verts, mesh.faces, mesh.rgb, v, r)))
            d = {"renders": torch.cat(imgs), "seeds": [REFERENCE_SEED0, REFERENCE_SEED0 + n - 1]}
        if kind not in d:
            net = self.res.net() if kind == "effnet" else self.res.fid()
            d[kind] = net.embed((d["renders"].float() / 255.0).to(self.res.device))
            rpath.parent.mkdir(parents=True, exist_ok=True)
            torch.save(d, rpath)
        self._ref[key] = d[kind]
        return d[kind]

    def frechet(self, cat, method, tasks, metric) -> float | None:
        from .metrics_image import frechet_distance_features

        kind = "effnet" if metric == "fd_effnet" else "fid"
        key = (cat, method, tuple(tasks), kind)
        if key in self._fd:
            return self._fd[key]
        value = None
        if kind == "effnet" or self.res.fid() is not None:
            feats = [self._embeddings(_file_stem(t, method), kind) for t in tasks]
            feats = [f for f in feats if f is not None]
            a = torch.cat(feats) if feats else None
            if a is not None and a.shape[0] >= 2:
                value = frechet_distance_features(a, self._reference(cat, kind))
        self._fd[key] = value
        return value

    # ------------------------------------------------------------------ markdown pieces

    def compare_methods(self) -> list[str]:
        pair = [m for m in ("drag3d", "tow3d") if m in self.methods]
        return pair or list(self.methods)

    def _table(self, split, methods, metrics, first_col="Category") -> list[str]:
        data = {k: self.table_values(split, methods, k) for k in metrics}
        head = [first_col]
        for m in methods:
            for k in metrics:
                lab, hib, _ = METRICS[k]
                head.append(f"{_label(m)} {lab} {'↑' if hib else '↓'}")
        head.append("tasks")
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for row in self.cats(split) + ["average"]:
            cells = [row.capitalize() if row != "average" else "**Average**"]
            for m in methods:
                for k in metrics:
                    vals, _ = data[k]
                    lab, hib, dec = METRICS[k]
                    v = vals.get((row, m))
                    others = [vals.get((row, o)) for o in methods if _finite(vals.get((row, o)))]
                    best = (max if hib else min)(others) if len(others) > 1 else None
                    txt = _f(v, dec)
                    cells.append(f"**{txt}**" if best is not None and _finite(v) and v == best else txt)
            ns = [data[k][1].get(row) for k in metrics] if row != "average" else [None]
            n_txt = "" if row == "average" else str(min(n for n in ns if n is not None))
            cells.append(n_txt)
            lines.append("| " + " | ".join(cells) + " |")
        return lines

    def ablation(self, split) -> list[str]:
        methods = self.methods
        metrics = self.image_metrics() + self.mesh_metrics()
        data = {k: self.table_values(split, methods, k)[0] for k in metrics}
        flags = {"drag3d": ("(a)", "-", "-"), "structure-only": ("(b)", "✓", "-"),
                 "semantic-only": ("(c)", "-", "✓"), "tow3d": ("ToW3D", "✓", "✓")}
        head = ["ID", "SA", "SP"] + [f"{METRICS[k][0]} {'↑' if METRICS[k][1] else '↓'}" for k in metrics]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for m in methods:
            cells = list(flags.get(m, (m, "?", "?")))
            for k in metrics:
                v = data[k].get(("average", m))
                others = [data[k].get(("average", o)) for o in methods if _finite(data[k].get(("average", o)))]
                best = (max if METRICS[k][1] else min)(others) if len(others) > 1 else None
                txt = _f(v, METRICS[k][2])
                cells.append(f"**{txt}**" if best is not None and _finite(v) and v == best else txt)
            lines.append("| " + " | ".join(cells) + " |")
        return lines

    def success_rows(self, split, method, kinds=("drag", "ground-truth")) -> dict:
        es = [e for e in self.entries.values() if e["split"] == split and e["method"] == method
              and e["kind"] in kinds]
        ok = [e for e in es if e["status"] == "ok"]
        r = {"n": len(es), "ok": len(ok), "reached": sum(bool(e.get("reached")) for e in es)}
        r["share"] = r["reached"] / r["n"] if r["n"] else None
        for key, sel in (("cat", "category"), ("size", "size")):
            for val in {e[sel] for e in es}:
                sub = [e for e in es if e[sel] == val]
                r[f"{key}:{val}"] = sum(bool(e.get("reached")) for e in sub) / len(sub)
        finals = [e["final_max_distance"] for e in ok]
        r["final_mean"] = _mean(finals)
        r["final_median"] = statistics.median(finals) if finals else None
        r["surface"] = _mean(max(e["target_surface_distances"]) for e in ok if e.get("target_surface_distances"))
        r["iters"] = _mean(e["iterations"] for e in ok)
        r["retries"] = sum(e.get("hold_retry_at") is not None for e in ok)
        devices = sorted({e.get("device", "?") for e in ok})
        per_dev = [(d, [e for e in ok if e.get("device", "?") == d]) for d in devices]
        if len(devices) > 1:  # times from different devices are not averaged together
            r["wall"] = "; ".join(f"{d} {_f(_mean(e['wall_time_s'] for e in x), 1)}" for d, x in per_dev)
            r["per_it"] = "; ".join(f"{d} {_f(_mean(e['time_per_iteration_s'] for e in x), 2)}" for d, x in per_dev)
        else:
            r["wall"] = _mean(e["wall_time_s"] for e in ok)
            r["per_it"] = _mean(e["time_per_iteration_s"] for e in ok)
        return r

    def success_table(self, split) -> list[str]:
        cats = self.cats(split)
        sizes = [s for s in ("small", "medium", "large") if any(e["split"] == split and e["size"] == s
                                                                for e in self.entries.values())]
        # results written before the far-field hold's retry have no hold_retry_at: no column for them
        retries = any("hold_retry_at" in e for e in self.entries.values())
        head = (["Method", "tasks (ok)", "reached ≤ stop"] + [f"{c}" for c in cats] + sizes
                + ["final dist mean", "median", "target–surface mean", "iterations"]
                + (["hold retries"] if retries else []) + ["wall s / edit", "s / it"])
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for m in self.methods:
            r = self.success_rows(split, m)
            pct = lambda v: "n/a" if v is None else f"{100 * v:.0f}%"
            cells = [_label(m), f"{r['n']} ({r['ok']})", f"{r['reached']}/{r['n']} ({pct(r['share'])})"]
            cells += [pct(r.get(f"cat:{c}")) for c in cats] + [pct(r.get(f"size:{s}")) for s in sizes]
            cells += [_f(r["final_mean"], 4), _f(r["final_median"], 4), _f(r["surface"], 4), _f(r["iters"], 1)]
            cells += [str(r["retries"])] if retries else []
            cells += [r["wall"] if isinstance(r["wall"], str) else _f(r["wall"], 1),
                      r["per_it"] if isinstance(r["per_it"], str) else _f(r["per_it"], 2)]
            lines.append("| " + " | ".join(cells) + " |")
        return lines

    def gt_table(self, split) -> list[str]:
        tasks = [t for c in self.cats(split) for t in self.tasks(split, c, "ground-truth")]
        if not tasks:
            return []
        head = ["Task", "Method", "reached", "CD→intended (fit)", "CD→original (fit)", "closer (fit)",
                "CD→intended (true)", "CD→original (true)", "closer (true)"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for t in tasks:
            base = None
            for m in self.methods:
                e = self.entry(t, m)
                if e is None:
                    continue
                if e["status"] != "ok":
                    lines.append(f"| {t} | {_label(m)} | failed: {e.get('error', '')[:60]} |" + " |" * 6)
                    continue
                g = e["ground_truth"]
                base, n_h = g, e.get("n_handles")
                yes = lambda v: "n/a" if v is None else ("yes" if v else "**no**")
                lines.append("| " + " | ".join([
                    t, _label(m), "yes" if e["reached"] else "no",
                    _f(_x100(g["chamfer_to_intended_fit"]), 3), _f(_x100(g["chamfer_to_original_fit"]), 3),
                    yes(g["closer_to_intended_fit"]),
                    _f(_x100(g["chamfer_to_intended_true"]), 3), _f(_x100(g["chamfer_to_original_true"]), 3),
                    yes(g["closer_to_intended_true"])]) + " |")
            if base is not None:
                handles = "" if n_h is None else f"{n_h} handle{'s' * (n_h != 1)}"
                lines.append(f"| {t} | *references* | {handles} | original fit ↔ intended fit "
                             f"{_f(_x100(base['chamfer_original_fit_to_intended_fit']), 3)} | fit error "
                             f"{_f(_x100(base['chamfer_original_fit_to_original_true']), 3)} (original), "
                             f"{_f(_x100(base['chamfer_intended_fit_to_intended_true']), 3)} (intended) | | "
                             f"original ↔ intended (true) "
                             f"{_f(_x100(base['chamfer_original_true_to_intended_true']), 3)} | | |")
        return lines

    def gt_counts(self, split, method) -> dict:
        out = {"n": 0, "fit": 0, "true": 0}
        for c in self.cats(split):
            for t in self.tasks(split, c, "ground-truth"):
                e = self.entry(t, method)
                if e is None:
                    continue
                out["n"] += 1
                if e["status"] == "ok":
                    out["fit"] += bool(e["ground_truth"]["closer_to_intended_fit"])
                    out["true"] += bool(e["ground_truth"]["closer_to_intended_true"])
        return out

    # ------------------------------------------------------------------ paired statistics

    def shape_of(self, task: str) -> str:
        """The generated shape a drag task edits, ``<category>-seed<seed>`` (the suite's plan puts two drag tasks on
        each shape, so tasks of one shape are not independent); the task id itself without a suite record."""
        return self._shapes.get(task, task)

    def differences(self, split, metric, a="drag3d", b="tow3d", both_reached=False) -> dict | None:
        """``stats.paired_difference`` of method b - method a on the paired drag tasks of ``split`` (a per-task
        metric; the Frechet distances are set-level and have no per-task difference); with ``both_reached``, only
        on the tasks that both methods finished (an unfinished edit changes less of the shape). The statistical
        units are the shapes (each shape's mean difference over its tasks), the categories the strata, so ``mean``
        is the difference of the tables' averages when every shape keeps all its tasks; the result adds ``tasks``
        and the per-task ``task_better`` / ``task_worse`` / ``task_ties`` counts."""
        key = (split, metric, a, b, both_reached)
        if key not in self._diffs:
            self._diffs[key] = self._differences(split, metric, a, b, both_reached)
        return self._diffs[key]

    def _differences(self, split, metric, a, b, both_reached) -> dict | None:
        diffs = self.task_differences(split, metric, a, b, both_reached)
        if diffs is None:
            return None
        hib = METRICS[metric][1]
        units = {}
        for cat, per_task in diffs.items():
            shapes: dict = {}
            for t, d in per_task.items():
                shapes.setdefault(self.shape_of(t), []).append(d)
            units[cat] = [sum(v) / len(v) for v in shapes.values()]
        r = paired_difference(units, higher_is_better=hib)
        if r is None:
            return None
        ds = [d for per_task in diffs.values() for d in per_task.values()]
        r["tasks"] = len(ds)
        r["task_better"] = sum((d > 0) if hib else (d < 0) for d in ds)
        r["task_ties"] = sum(d == 0 for d in ds)
        r["task_worse"] = len(ds) - r["task_better"] - r["task_ties"]
        return r

    def task_differences(self, split, metric, a="drag3d", b="tow3d", both_reached=False) -> dict | None:
        """{category: {task: b - a}} over the paired drag tasks (None for a set-level metric)."""
        if metric not in _ENTRY_METRICS:
            return None
        diffs = {}
        for cat in self.cats(split):
            ts = self.paired(split, cat, [a, b], metric)
            if both_reached:
                ts = [t for t in ts if self.entry(t, a).get("reached") and self.entry(t, b).get("reached")]
            if ts:
                diffs[cat] = {t: _ENTRY_METRICS[metric](self.entry(t, b)) - _ENTRY_METRICS[metric](self.entry(t, a))
                              for t in ts}
        return diffs

    def paired_figure(self, split, fig_dir: Path, rel: str) -> list[str]:
        rows = []
        for k in self.image_metrics() + self.mesh_metrics():
            diffs = self.task_differences(split, k)
            r = self.differences(split, k)
            if not diffs or r is None:
                continue
            lab, hib, _ = METRICS[k]
            sign = 1.0 if hib else -1.0
            lo, hi = (None, None) if r["lo"] is None else sorted((sign * r["lo"], sign * r["hi"]))
            rows.append((f"{lab} ({'ToW3D - Drag3D' if hib else 'Drag3D - ToW3D'})",
                         {c: [sign * v for v in vs.values()] for c, vs in diffs.items()}, sign * r["mean"], lo, hi))
        if not rows:
            return []
        name = f"paired_{split}.png"
        difference_plot(fig_dir / name, f"Paired differences per drag task, {SPLIT_TITLES[split]}", rows,
                        note="right of the line: ToW3D better; diamond: mean of the category means; bar: 95% CI "
                             "(over shapes)")
        return [f"![paired differences, {split}]({rel}/{name})", ""]

    def reached_pairs(self, split, a="drag3d", b="tow3d") -> dict:
        """Tasks (all kinds) of ``split`` with both methods' entries: how many only b / only a reached, and
        McNemar's exact p-value on those discordant pairs."""
        only_a = only_b = n = 0
        for e in self.entries.values():
            if e["split"] != split or e["method"] != b:
                continue
            ea = self.entry(e["task"], a)
            if ea is None:
                continue
            n += 1
            ra, rb = bool(ea.get("reached")), bool(e.get("reached"))
            only_a += ra and not rb
            only_b += rb and not ra
        return {"n": n, "only_a": only_a, "only_b": only_b, "p": binomial_two_sided(only_b, only_a + only_b)}

    @staticmethod
    def side(r, hib) -> int | None:
        """+1 where the 95% interval says method b is better, -1 where it says a is, 0 unresolved, None without
        an interval."""
        if r is None or r["lo"] is None:
            return None
        if (r["lo"] > 0) if hib else (r["hi"] < 0):
            return 1
        if (r["hi"] < 0) if hib else (r["lo"] > 0):
            return -1
        return 0

    @classmethod
    def resolved(cls, r, hib) -> str:
        return {None: "n/a", 1: "ToW3D better", -1: "Drag3D better", 0: "not resolved"}[cls.side(r, hib)]

    def variant_pairs(self, split) -> list[str]:
        """Each variant against the baseline, and ToW3D against each single-term variant: the paired mean
        difference and its 95% interval (shapes as units) of the image and mesh distances, and the tasks only one
        of the two finished."""
        pairs = [("drag3d", m) for m in ("structure-only", "semantic-only", "tow3d")]
        pairs += [(m, "tow3d") for m in ("structure-only", "semantic-only")]
        pairs = [(a, b) for a, b in pairs if a in self.methods and b in self.methods]
        if len(pairs) < 2 or self.reached_pairs(split, *pairs[0])["n"] == 0:
            return []
        metrics = ("psnr", "ssim", "hausdorff", "chamfer")
        head = (["Pair (b − a)", "drag tasks (shapes)"] + [f"{METRICS[k][0]} {'↑' if METRICS[k][1] else '↓'}"
                                                          for k in metrics] + ["reached: only b / only a"])
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for a, b in pairs:
            cells, n_txt = [], ""
            for k in metrics:
                r = self.differences(split, k, a, b)
                if r is None:
                    cells.append("n/a")
                    continue
                _, hib, dec = METRICS[k]
                n_txt = f"{r['tasks']} ({r['n']})"
                txt = f"{r['mean']:+.{dec}f}"
                if r["lo"] is not None:
                    txt += f" [{r['lo']:+.{dec}f}, {r['hi']:+.{dec}f}]"
                mark = {1: " **b better**", -1: " **a better**"}.get(self.side(r, hib), "")
                cells.append(txt + mark)
            rp = self.reached_pairs(split, a, b)
            lines.append(f"| {_label(b)} − {_label(a)} | {n_txt} | " + " | ".join(cells)
                         + f" | {rp['only_b']} / {rp['only_a']} (McNemar p {rp['p']:.2f}) |")
        return lines

    def paired_table(self, split) -> list[str]:
        if not {"drag3d", "tow3d"} <= set(self.methods):
            return []
        rp = self.reached_pairs(split)
        if rp["n"] == 0:
            return []
        head = ["Metric", "drag tasks (shapes)", "ToW3D − Drag3D", "95% CI", "t-test p",
                "tasks ToW3D better / worse / tied", "sign-test p (shapes)", "95% CI says"]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        pval = lambda p: "n/a" if p is None else ("< 0.001" if p < 0.001 else f"{p:.3f}")  # noqa: E731
        for both in (False, True):
            for k in self.image_metrics() + self.mesh_metrics():
                r = self.differences(split, k, both_reached=both)
                if r is None:
                    continue
                if both and r["tasks"] == (self.differences(split, k) or {}).get("tasks"):
                    continue  # every paired task was finished by both: the 'all' row says it
                lab, hib, dec = METRICS[k]
                ci = "n/a" if r["lo"] is None else f"[{r['lo']:+.{dec + 1}f}, {r['hi']:+.{dec + 1}f}]"
                lines.append(f"| {lab} {'↑' if hib else '↓'} | {'both reached' if both else 'all'}, {r['tasks']} "
                             f"({r['n']}) | {r['mean']:+.{dec + 1}f} | {ci} | {pval(r['p_t'])} | {r['task_better']} / "
                             f"{r['task_worse']} / {r['task_ties']} | {pval(r['p_sign'])} | "
                             f"{self.resolved(r, hib)} |")
        lines.append(f"| reached | all tasks, {rp['n']} | ToW3D only {rp['only_b']}, Drag3D only {rp['only_a']} | | "
                     f"| | McNemar exact (tasks) {pval(rp['p'])} | |")
        return lines

    # ------------------------------------------------------------------ verdict

    def verdict(self, split) -> list[str]:
        if not {"drag3d", "tow3d"} <= set(self.methods):
            return [("The verdict needs both Drag3D and ToW3D results; this run has "
                     f"{', '.join(_label(m) for m in self.methods)}.")]
        pair = ["drag3d", "tow3d"]
        lines, better_all, worse_avg = [], True, []
        metrics = self.image_metrics() + self.mesh_metrics()
        avgs = {}
        for k in metrics:
            vals, _ = self.table_values(split, pair, k)
            lab, hib, dec = METRICS[k]
            a, b = vals.get(("average", "drag3d")), vals.get(("average", "tow3d"))
            avgs[k] = (a, b)
            win = lambda x, y, hib=hib: _finite(x) and _finite(y) and (y > x if hib else y < x)
            wins = [c for c in self.cats(split) if win(vals.get((c, "drag3d")), vals.get((c, "tow3d")))]
            losses = [c for c in self.cats(split) if c not in wins and _finite(vals.get((c, "tow3d")))]
            if not (_finite(a) and _finite(b)):
                lines.append(f"- **{lab}**: no paired values.")
                better_all = False
                continue
            ok = win(a, b)
            better_all &= ok
            if not ok:
                worse_avg.append(lab)
            diff = b - a
            rel = f", {100 * diff / abs(a):+.0f}%" if a else ""
            txt = (f"- **{lab}**: ToW3D {'better' if ok else 'NOT better'} on average ({_f(b, dec)} vs Drag3D "
                   f"{_f(a, dec)}, {diff:+.{dec}f}{rel})")
            r = self.differences(split, k)
            if r is not None and r["lo"] is not None:
                verdict = self.resolved(r, hib)
                txt += (f"; paired 95% CI [{r['lo']:+.{dec + 1}f}, {r['hi']:+.{dec + 1}f}]: "
                        + (f"{verdict}" if verdict != "not resolved" else "**not resolved**"))
            elif r is not None:
                txt += "; paired 95% CI n/a (a category with fewer than two shapes)"
            if wins:
                txt += f"; better in {', '.join(wins)}"
            if losses:
                txt += "; not better in " + ", ".join(
                    f"{c} ({_f(vals.get((c, 'tow3d')), dec)} vs {_f(vals.get((c, 'drag3d')), dec)})" for c in losses)
            lines.append(txt + ".")
        sa, sb = self.success_rows(split, "drag3d"), self.success_rows(split, "tow3d")
        lines.append(f"- **Handles reaching the stop distance** (all tasks): ToW3D {sb['reached']}/{sb['n']}, "
                     f"Drag3D {sa['reached']}/{sa['n']}; mean final distance ToW3D {_f(sb['final_mean'], 4)} vs "
                     f"Drag3D {_f(sa['final_mean'], 4)}.")
        lines += ["", "Goals of the issue:", "", "| Goal | Drag3D | ToW3D | Result |", "|---|---|---|---|"]
        lines.append(f"| ToW3D better than Drag3D on every averaged metric ({', '.join(METRICS[k][0] for k in metrics)})"
                     f" | | | {'MET' if better_all else 'NOT MET (not better on: ' + ', '.join(worse_avg) + ')'} |")
        a, b = avgs.get("hausdorff", (None, None))
        if _finite(a) and _finite(b) and a > 0:
            lines.append(f"| Hausdorff halved (ToW3D ≤ {GOALS['hd_ratio']} × Drag3D) | {_f(a, 2)} | {_f(b, 2)} | "
                         f"{'MET' if b <= GOALS['hd_ratio'] * a else 'NOT MET'} (ratio {b / a:.2f}) |")
        a, b = avgs.get("psnr", (None, None))
        if _finite(a) and _finite(b):
            lines.append(f"| PSNR + {GOALS['psnr_gain']:g} dB | {_f(a, 2)} | {_f(b, 2)} | "
                         f"{'MET' if b - a >= GOALS['psnr_gain'] else 'NOT MET'} ({b - a:+.2f} dB) |")
        share = sb["share"] or 0.0
        lines.append(f"| ≥ {100 * GOALS['reached_share']:.0f}% of tasks with handles within "
                     f"{self._stop_distance():g} of targets | {sa['reached']}/{sa['n']} | {sb['reached']}/{sb['n']} | "
                     f"{'MET' if share >= GOALS['reached_share'] else 'NOT MET'} ({100 * share:.0f}%) |")
        ga, gb = self.gt_counts(split, "drag3d"), self.gt_counts(split, "tow3d")
        if gb["n"]:
            met = gb["fit"] == gb["n"] and gb["true"] == gb["n"]
            lines.append(f"| Ground-truth results closer to the intended shape than to the original (fit / true) "
                         f"| {ga['fit']}/{ga['n']} / {ga['true']}/{ga['n']} | {gb['fit']}/{gb['n']} / "
                         f"{gb['true']}/{gb['n']} | {'MET' if met else 'NOT MET'} |")
        return lines

    def _stop_distance(self) -> float:
        for e in self.entries.values():
            return float(e.get("stop_distance", 1e-3))
        return 1e-3

    # ------------------------------------------------------------------ figures

    def figures(self, split, fig_dir: Path, rel: str) -> list[str]:
        lines = []
        cols = self.compare_methods()
        rows = []
        for cat in self.cats(split):
            chosen = []
            drag = self.tasks(split, cat)
            for want in ("large", "multi"):
                for t in drag:
                    e = next((self.entry(t, m) for m in cols if self.entry(t, m)), None)
                    if e is None or t in chosen:
                        continue
                    if (want == "large" and e["size"] == "large" and e["n_handles"] == 1) or \
                            (want == "multi" and e["n_handles"] > 1):
                        chosen.append(t)
                        break
            has = lambda t: any(self.entry(t, m) for m in cols)
            chosen += [t for t in self.tasks(split, cat, "ground-truth") if has(t)][:1]
            if not chosen:
                chosen = [t for t in drag if has(t)][:1]
            for t in chosen:
                e = next(self.entry(t, m) for m in cols if self.entry(t, m))
                tiles = [self._png(t, "original")] + [self._png(t, m) for m in cols]
                label = f"{t}: {e['kind']}, {e['size']}, {e['n_handles']} handle{'s' * (e['n_handles'] > 1)}"
                rows.append((label, tiles))
        if rows:
            name = f"qualitative_{split}.png"
            image_grid(fig_dir / name, rows, ["Original"] + [_label(m) for m in cols],
                       title=f"{SPLIT_TITLES[split]}: handles blue (final, tracked), targets red")
            lines += [f"![qualitative comparison, {split}]({rel}/{name})", ""]
        groups = self.cats(split) + ["average"]
        charts = self.image_metrics() + self.mesh_metrics()
        for k in charts:
            vals, _ = self.table_values(split, self.methods, k)
            lab, hib, _ = METRICS[k]
            name = f"bars_{split}_{k}.png"
            bar_chart(fig_dir / name, f"{lab} ({'higher' if hib else 'lower'} is better), {SPLIT_TITLES[split]}",
                      groups, self.methods, vals, note="paired means over the drag tasks of each category")
            lines.append(f"![{lab}]({rel}/{name})")
        vals = {}
        for m in self.methods:
            r = self.success_rows(split, m)
            for c in self.cats(split):
                vals[(c, m)] = 100 * r.get(f"cat:{c}", 0.0)
            vals[("average", m)] = 100 * r["share"] if r["share"] is not None else None
        name = f"bars_{split}_reached.png"
        bar_chart(fig_dir / name, f"Tasks reaching the stop distance, % (higher is better), {SPLIT_TITLES[split]}",
                  groups, self.methods, vals, note="all tasks of the split (drag and ground truth); 'average' = all")
        lines.append(f"![reached]({rel}/{name})")
        vals = {}
        for m in self.methods:
            for c in self.cats(split):
                es = [e for e in self.entries.values() if e["split"] == split and e["method"] == m
                      and e["category"] == c and e["status"] == "ok"]
                vals[(c, m)] = _mean(e["wall_time_s"] for e in es)
            vals[("average", m)] = _mean(vals[(c, m)] for c in self.cats(split))
        name = f"bars_{split}_wall_time.png"
        bar_chart(fig_dir / name, f"Wall time per edit, s (lower is better), {SPLIT_TITLES[split]}", groups,
                  self.methods, vals, note="the engine's loop only (loading excluded)")
        lines += [f"![wall time]({rel}/{name})", ""]
        return lines

    def _png(self, task, method):
        p = self.out / "previews" / f"{_file_stem(task, method)}.png"
        return p if p.is_file() else None


def _x100(v):
    return None if v is None else 100 * v


def _assignments(overrides: dict) -> str:
    """``{"a": 1, "b": 2}`` -> ``"a=1, b=2"`` (sorted by key)."""
    return ", ".join(f"{k}={v}" for k, v in sorted(overrides.items()))


def _config_sentence(header: dict) -> str:
    """The EditConfig of each method of a results header, for the report's settings line: the digest of the
    configuration its edits ran with (``runner.edit_config_digest``) and the overrides it reads."""
    from .runner import METHOD_ORDER, config_digest_of, edit_defaults_digest, overrides_of

    s = header.get("settings") or {}
    rec = s.get("edit_config") if isinstance(s.get("edit_config"), dict) else s.get("edit_defaults")
    config = s.get("config") or {}
    given = f" EditConfig overrides {_assignments(config)}." if config else ""
    if not rec:  # files from before the digests
        return given
    if not isinstance(rec, dict):  # files from before the per-method digests: one for all
        return f" EditConfig defaults digest `{rec}`." + given
    parts = []
    for m in sorted(rec, key=lambda m: METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER)):
        over = overrides_of(header, m)
        d = config_digest_of(header, m)
        if d is not None and d == edit_defaults_digest(m):
            how = "this engine's defaults"
        elif over:
            how = f"the defaults of its runs with {_assignments(over)}"
        else:
            how = "the defaults of its runs"
        parts.append(f"{m} `{d if d is not None else 'not known'}` ({how})")
    return " EditConfig per method (the digest of the configuration its edits ran with): " + ", ".join(parts) + "."


def _carried_lines(entries) -> list[str]:
    """The report's lines on entries that ``merge_results`` carried over from a configuration without a retry-only
    field (``carried_from``): one per method and configuration."""
    carried: dict = {}
    for e in entries:
        if e.get("carried_from"):
            carried.setdefault((e["method"], e["carried_from"]), []).append(e)
    from .runner import RETRY_ONLY_FIELDS

    fields = ", ".join(RETRY_ONLY_FIELDS)
    return [f"- {len(ce)} {m} entries were carried over from runs of configuration `{d}` (`tow3d eval --merge-from`): "
            f"it differs from this one only in fields that act after a first attempt that hits max_iters ({fields}), "
            "and these edits ended in their first attempt, so they are this configuration's too; the other entries "
            "of the method were run with it." for (m, d), ce in sorted(carried.items())]


def _command(run) -> str:
    argv = run.get("argv")
    if argv is None:
        return "(called from Python)"
    import shlex

    return "tow3d eval " + " ".join(shlex.quote(a) for a in argv)


def write_report(store: ResultsStore, settings: EvalSettings, suite, *, runner=None, report_path=None,
                 log=None) -> Path:
    """Write the markdown report (default ``OUT/report.md``) and its figures (``<report stem>_figures/`` beside
    it). Returns the report's path."""
    log = log or (lambda msg: None)
    out = Path(settings.out)
    path = Path(report_path) if report_path is not None else out / "report.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig_dir = path.parent / f"{path.stem}_figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    rel = fig_dir.name
    rep = _Report(store, settings, suite, _Resources(settings, runner), log)
    es = list(store.entries.values())
    devices = sorted({e.get("device", "?") for e in es})
    L = [f"# Evaluation: suite `{suite.name}` v{suite.version}", ""]
    L.append(f"Written {_now()} from `{store.path}` ({len(es)} entries, "
             f"{sum(e['status'] != 'ok' for e in es)} failed). Suite digest `{suite.digest[:16]}`; models "
             + ", ".join(f"{c} `{sha[:12]}`" for c, sha in (store.header.get("models") or {}).items()) + ".")
    L += ["", "Runs (the first command produced the entries; later ones resumed it):", ""]
    for r in store.runs:
        L.append(f"- `{_command(r)}` — {r.get('started')}, "
                 + (f"engine {r['engine']}, " if r.get("engine") else "")  # recorded from the nineteenth session on
                 + f"device {r.get('device')} ({r.get('device_name')}), "
                 + (", ".join(f"{k} {v}" for k, v in r["versions"].items()) if r.get("versions")
                    else f"torch {r.get('torch')}")  # runs recorded before the versions were
                 + f"; ran {r.get('ran', '?')} of {r.get('pending', '?')} pending entries"
                 + (" (interrupted)" if r.get("interrupted") else ""))
    if len(devices) > 1:
        L.append(f"- Entries come from several devices ({', '.join(devices)}): compare wall times per device only.")
    L += _carried_lines(es)
    k = store.header.get("settings") or {}
    L += ["", (f"Settings: max_iters {k.get('max_iters')}, {k.get('n_views')} evaluation views at "
               f"{k.get('render_resolution')} px, {k.get('surface_points')} surface samples per mesh, FD reference "
               f"{settings.fd_samples} unedited samples x {settings.n_views} views per category."
               + _config_sentence(store.header)), ""]
    L += ["Metric definitions (details in `tow3d_warp/evaluation/metrics_image.py` and `report.py`):", "",
          "- Images: the edited and the original mesh rendered from the same evaluation views (azimuths 30 + 60 k "
          "degrees, elevation 25, between the semantic loss's views). PSNR and SSIM (Wang et al.: Gaussian "
          "window 11, sigma 1.5) per view, averaged. **EffNet-perceptual** is LPIPS's formula on ImageNet "
          "EfficientNet-Lite0 features with uniform layer weights — *not* LPIPS"
          + (" (real LPIPS-AlexNet from the supplied weights is reported too)." if "lpips" in rep.image_metrics()
             else "; real LPIPS needs `--lpips-weights`."),
          "- Meshes: Hausdorff (HD) and Chamfer-L1 (CD, Occupancy Networks' mean of the two directions) between "
          "surface samples of the edited and the original mesh, x100. **FD-EffNet** is the Frechet distance "
          "between Gaussian fits of EfficientNet-Lite0 embeddings of the edited meshes' renders and of renders of "
          "unedited samples of the same model — *not* FID; it is biased upwards at these sample counts and only "
          "comparable within one table"
          + (" (FID from the supplied Inception network is reported too)." if settings.fid_weights else
             "; real FID needs `--fid-weights`."),
          ("- EffNet-perceptual and FD-EffNet use the same network as ToW3D's semantic loss (variants (c) and "
           "ToW3D optimise a cosine distance of its pooled embeddings on other views), so they are not independent "
           "of that objective; PSNR, SSIM, HD and CD are."),
          ("- Edit success: 'reached' = every tracked handle within the stop distance (the engine's stop rule); "
           "'target–surface' = distance from each target to the edited surface (independent of the tracker), "
           "largest per task."), ""]
    for split in rep.splits:
        title = SPLIT_TITLES[split]
        L += [f"## {title}", ""]
        cmp_ = rep.compare_methods()
        L += [f"### Table 1 — images ({title.lower()})", ""] + rep._table(split, cmp_, rep.image_metrics()) + [""]
        L += [f"### Table 2 — meshes ({title.lower()})", ""] + rep._table(split, cmp_, rep.mesh_metrics()) + [""]
        L += [f"### Table 3 — ablation, average over categories ({title.lower()})", ""] + rep.ablation(split) + [""]
        L += [f"### Edit success ({title.lower()}, all tasks)", ""] + rep.success_table(split) + [""]
        vp = rep.variant_pairs(split)
        if vp:
            L += [f"### Table 3, paired — what each term adds ({title.lower()})", "",
                  ("Per drag task, the second method's value minus the first's, averaged as the tables (the mean "
                   "over categories), with the 95% confidence interval over shapes as in the paired differences "
                   "below; **b better** / **a better** where the interval excludes 0. The last column counts the "
                   "tasks (all kinds) that only one of the two finished."), ""]
            L += vp + [""]
        gt = rep.gt_table(split)
        if gt:
            L += [f"### Ground-truth tasks ({title.lower()})", "",
                  ("Chamfer-L1 x100 of the edited mesh to the intended shape (fit: the generator's fit of the "
                   "edited procedural shape; true: the procedural mesh) and to the original (its fit = the start "
                   "of the drag; its procedural mesh). 'closer' = nearer to the intended than to the original. "
                   "The references row gives the task's number of handles."),
                  ""]
            L += gt + [""]
        pt = rep.paired_table(split)
        if pt:
            L += [f"### Paired differences, ToW3D − Drag3D ({title.lower()})", "",
                  ("Per drag task, ToW3D's value minus Drag3D's; the mean is the difference of the averages above "
                   "(the mean over categories of the per-category mean differences). The 95% confidence interval "
                   "and the t-test take the categories as strata (Student's t, Welch-Satterthwaite degrees of "
                   "freedom; `tow3d_warp/evaluation/stats.py`) and the shapes as units: the suite puts two "
                   "drag tasks on each generated shape, so each shape's mean difference counts once; the sign "
                   "test (exact, ties left out) counts shapes too, without assuming a distribution. They measure "
                   "the spread over these shapes only, not differences between devices or repeated runs; about "
                   "ten rows are tested at once with no correction, and the tuning split is the one the defaults "
                   "were tuned on. With two to four shapes per category an unresolved difference is not evidence "
                   "of no difference. 'both reached': only the drag tasks that both methods finished (an "
                   "unfinished edit changes less of the shape; a selection on an outcome, so read it as a "
                   "description); the reached row counts all tasks."), ""]
            L += pt + [""] + rep.paired_figure(split, fig_dir, rel)
        L += [f"### Verdict ({title.lower()})", ""] + rep.verdict(split) + [""]
        L += [f"### Figures ({title.lower()})", ""] + rep.figures(split, fig_dir, rel)
    failed = [e for e in es if e["status"] != "ok"]
    if failed:
        L += ["## Failed entries", ""] + [f"- {e['task']} / {e['method']}: {e.get('error')}" for e in failed] + [""]
    store.extra = {"written": _now(), "report": str(path)}
    store.save()
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(L) + "\n")
    tmp.replace(path)
    log(f"{path}: report written (figures in {fig_dir})")
    return path
