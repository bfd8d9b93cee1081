"""``tow3d eval``: run the evaluation suite (every method on every task), resumably, and write the report.

    tow3d eval --suite default --methods drag3d,tow3d,structure-only,semantic-only --out reports/full
    tow3d eval --categories chair --limit 1 --methods drag3d,tow3d --max-iters 5 --out reports/quick
    tow3d eval --out reports/full --report-only          # rewrite the report from results.json
    tow3d eval --out reports/full --merge-from reports/part_a --merge-from reports/part_b   # join split runs

Exit status: 0 when every selected entry is in results.json and the report is written (edits that failed, e.g.
diverged, are results and are listed in the report), 2 for bad input (nothing runs), 130 when interrupted (the
finished entries are kept; the same command resumes).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_USAGE, EXIT_INTERRUPTED = 0, 2, 130
PROG = "tow3d eval"


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(message)


def _parser() -> _Parser:
    from .runner import DEFAULT_MAX_ITERS, METHOD_ORDER

    p = _Parser(prog=PROG, description="Evaluate ToW3D against the Drag3D baseline and the ablations on a suite of "
                                       "drag tasks; resumable; writes results.json, report.md and figures.",
                epilog="Exit status: 0 done (failed edits are reported, not fatal), 2 bad input, 130 interrupted "
                       "(rerun the same command to resume).")
    p.add_argument("--suite", default="default", help="a shipped suite name or a suite folder (default: default)")
    p.add_argument("--methods", default=",".join(METHOD_ORDER),
                   help="comma-separated methods (default: all four: drag3d,structure-only,semantic-only,tow3d); "
                        "with --merge-from, only these methods' entries are taken")
    p.add_argument("--categories", default="chair,table,car", help="comma-separated categories (default: all)")
    p.add_argument("--split", default="all", help="tune, heldout or all (default)")
    p.add_argument("--tasks", default=None, help="comma-separated task ids or names (fnmatch patterns allowed)")
    p.add_argument("--limit", type=int, default=None, help="at most N tasks per category (in suite order)")
    p.add_argument("--max-iters", type=int, default=DEFAULT_MAX_ITERS,
                   help=f"iteration limit of every edit (default {DEFAULT_MAX_ITERS})")
    p.add_argument("--device", default=None, help="cpu (default) or cuda:N")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--out", default=None, help="output folder (default reports/<suite>); reused to resume")
    p.add_argument("--report", default=None, help="where to write the markdown report (default OUT/report.md); "
                                                  "figures go to <report stem>_figures/ beside it")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report from OUT/results.json")
    p.add_argument("--views", type=int, default=6, help="evaluation views per mesh (default 6)")
    p.add_argument("--render-res", type=int, default=128, help="evaluation render size in px (default 128, >= 32)")
    p.add_argument("--surface-points", type=int, default=10000,
                   help="surface samples per mesh for Chamfer/Hausdorff (default 10000)")
    p.add_argument("--fd-samples", type=int, default=32,
                   help="unedited samples per category for the FD reference set (default 32)")
    p.add_argument("--preview-res", type=int, default=192, help="size of the qualitative figure's tiles")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override an EditConfig field for every edit (repeatable), e.g. --set n_views=4")
    p.add_argument("--lpips-weights", default=None, help="a local LPIPS-AlexNet state dict: adds real LPIPS")
    p.add_argument("--fid-weights", default=None, help="a local TorchScript Inception feature network: adds FID")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--merge-from", action="append", default=[], metavar="DIR",
                   help="merge the entries of another result folder (same suite, settings and models) into --out "
                        "and rewrite the report; repeatable; runs no edits (for runs split over processes or "
                        "machines)")
    return p


def _csv(text: str | None) -> tuple | None:
    if text is None:
        return None
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _parse_set(items) -> dict:
    from ..edit import EditError, parse_overrides

    try:
        out = parse_overrides(items, exclude=("keep", "structure", "semantic", "max_iters"))
    except EditError as exc:
        raise _UsageError(str(exc)) from None
    if "rows" in out:
        out["rows"] = list(out["rows"])  # as stored in results.json
    return out


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise _UsageError(f"--out {out}: is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _UsageError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise _UsageError(f"--out {out}: the folder is not writable")


def eval_main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = _parser()
    try:
        try:
            args = p.parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        return _main(p, args, argv)
    except _UsageError as exc:
        p.print_usage(sys.stderr)
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _main(p, args, argv) -> int:
    from ..edit import EditConfig, EditError
    from .metrics_image import WeightsError
    from .runner import EvalError, EvalSettings, ResultsStore, _check_settings, run_evaluation
    from .suite import SuiteError, load_suite

    if args.threads is not None and args.threads < 1:
        raise _UsageError(f"--threads must be >= 1, got {args.threads}")
    if args.max_iters is not None and args.max_iters < 0:
        raise _UsageError(f"--max-iters must be >= 0, got {args.max_iters}")
    config = _parse_set(args.set)
    try:
        EditConfig(**{k: tuple(v) if k == "rows" else v for k, v in config.items()})
    except (EditError, TypeError) as exc:
        raise _UsageError(str(exc)) from None
    device = "cpu"
    if args.device is not None:
        import torch

        try:
            dev = torch.device(args.device)
        except (RuntimeError, ValueError):
            raise _UsageError(f"invalid --device {args.device!r} (use cpu or cuda:N)") from None
        if dev.type not in ("cpu", "cuda"):
            raise _UsageError(f"--device {args.device}: only cpu and cuda devices are supported")
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise _UsageError(f"--device {args.device}: CUDA is not available on this machine")
        device = str(dev)
    out = Path(args.out) if args.out is not None else Path("reports") / Path(args.suite).name
    settings = EvalSettings(
        out=out, suite=args.suite, methods=_csv(args.methods) or (), categories=_csv(args.categories) or (),
        split=args.split, tasks=_csv(args.tasks), limit=args.limit, max_iters=args.max_iters, device=device,
        n_views=args.views, render_resolution=args.render_res, surface_points=args.surface_points,
        fd_samples=args.fd_samples, config=config, lpips_weights=args.lpips_weights, fid_weights=args.fid_weights,
        preview_resolution=args.preview_res, progress=not args.no_progress)
    try:
        _check_settings(settings)
        suite = load_suite(settings.suite)
    except (EvalError, SuiteError) as exc:
        raise _UsageError(str(exc)) from None
    if args.report is not None:
        rp = Path(args.report)
        if rp.suffix.lower() != ".md":
            raise _UsageError(f"--report {rp}: the report is markdown, give a .md path")
        _check_out(rp.parent if str(rp.parent) else Path("."))
    if args.merge_from or args.report_only:
        # the report recomputes FD from the entries' renders at these settings: they must be the run's
        for d in args.merge_from:
            if not (Path(d) / "results.json").is_file():
                raise _UsageError(f"--merge-from {d}: no results.json there")
        first = out / "results.json"
        if not first.is_file() and args.merge_from:
            first = Path(args.merge_from[0]) / "results.json"
        try:
            was = ResultsStore.read(first).header.get("settings") or {}
        except EvalError as exc:
            raise _UsageError(str(exc)) from None
        # the EditConfig (the engine's defaults, --set) is per method, and the report runs no edit: merging checks
        # it per folder and method
        from .runner import shared_settings

        now, was = shared_settings(settings.key()), shared_settings(was)
        if args.set:
            print("tow3d eval: note: --set has no effect with --report-only or --merge-from: each method's EditConfig "
                  "is the one its entries ran with (the report's settings line names it)", file=sys.stderr)
        if was != now:
            diff = [f"{k} {was.get(k)!r} there, {now.get(k)!r} here"
                    for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)]
            raise _UsageError(f"{first}: was run with other settings ({'; '.join(diff)}); give the run's flags")
    if args.merge_from:
        from .runner import merge_results

        _check_out(out)
        try:
            store, added = merge_results(out, args.merge_from, methods=settings.methods)
        except EvalError as exc:
            raise _UsageError(str(exc)) from None
        print(f"{store.path}: {added} entries merged from {len(args.merge_from)} folder(s), {len(store.entries)} in all")
    if args.report_only or args.merge_from:
        from .report import write_report

        try:
            store = ResultsStore.read(out / "results.json")
            path = write_report(store, settings, suite, report_path=args.report)
        except (EvalError, WeightsError) as exc:
            raise _UsageError(str(exc)) from None
        print(f"{path}: report written from {store.path} ({len(store.entries)} entries)")
        return EXIT_OK
    _check_out(out)
    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        summary = run_evaluation(settings, argv=argv, report_path=args.report)
    except (EvalError, SuiteError, WeightsError) as exc:
        raise _UsageError(str(exc)) from None
    if summary["interrupted"]:
        return EXIT_INTERRUPTED
    print(f"{summary['results']}: {summary['done']} entries ({summary['ran']} run now, {summary['failed']} failed "
          f"now); report {summary['report']}")
    return EXIT_OK
