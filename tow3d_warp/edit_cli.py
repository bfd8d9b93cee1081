"""``tow3d edit``: one drag edit of a default (or own) model, written as a USD timeline.

Task files (``--task task.json``; the evaluation suite uses the same format)::

    {"category": "chair", "seed": 3,               # or "checkpoint": "path/to/model.pt"
     "handles": [[x, y, z], ...], "targets": [[x, y, z], ...],
     "method": "tow3d",                            # tow3d | drag3d | structure-only | semantic-only
     "config": {"max_iters": 100, ...},            # any EditConfig field
     "keep": {"kind": "sphere", "center": [x, y, z], "radius": r}}   # optional

Flags given on the command line override the task file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
_CATEGORIES = ("chair", "table", "car")


class TaskError(ValueError):
    """A task file that cannot be used, with the file and the problem named."""


def load_task(path) -> dict:
    """Read and check a task file (see the module docstring); returns a dict with the keys present."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TaskError(f"{path}: task file not found") from None
    except OSError as exc:
        raise TaskError(f"{path}: cannot read task file ({exc.strerror})") from None
    try:
        task = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TaskError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    return check_task(task, str(path))


def check_task(task, source: str = "task") -> dict:
    known = {"category", "checkpoint", "seed", "handles", "targets", "method", "config", "keep", "name", "psi",
             "notes", "id", "displacement", "tags"}
    if not isinstance(task, dict):
        raise TaskError(f"{source}: a task must be a JSON object")
    unknown = sorted(set(task) - known)
    if unknown:
        raise TaskError(f"{source}: unknown key(s) {', '.join(unknown)}")
    for key in ("handles", "targets"):
        if key in task:
            pts = task[key]
            if (not isinstance(pts, list) or not pts or not all(
                    isinstance(p, list) and len(p) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                                for x in p) for p in pts)):
                raise TaskError(f"{source}: '{key}' must be a non-empty list of [x, y, z] numbers")
    if "seed" in task and (isinstance(task["seed"], bool) or not isinstance(task["seed"], int) or task["seed"] < 0):
        raise TaskError(f"{source}: 'seed' must be a non-negative integer, got {task['seed']!r}")
    if "config" in task and not isinstance(task["config"], dict):
        raise TaskError(f"{source}: 'config' must be an object of EditConfig fields")
    return task


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tow3d edit",
        description="Drag handle points of a generated mesh to target points (ToW3D: drag locally, shove "
                    "globally) and write every iteration as a time sample of one USD stage.",
        epilog="Exit status: 0 when the edit ran and its outputs were written (also when the handles stopped "
               "short of the stop distance at --max-iters: the summary says so), 1 when the engine failed (e.g. "
               "diverged), 2 for bad input (nothing is written), 130 when interrupted (the stage keeps every "
               "finished iteration).")
    p.add_argument("--category", default=None, help="chair, table or car (a shipped default model)")
    p.add_argument("--checkpoint", default=None, help="a model file of your own (tow3d train's model.pt)")
    p.add_argument("--seed", default=None, help="non-negative integer seed of the shape (default 0)")
    p.add_argument("--psi", type=float, default=None, help="truncation psi of the seed (default: the model's)")
    p.add_argument("--handle", nargs=3, type=float, action="append", metavar=("X", "Y", "Z"), default=None,
                   help="a handle point on the surface (repeat for several handles)")
    p.add_argument("--target", nargs=3, type=float, action="append", metavar=("X", "Y", "Z"), default=None,
                   help="the target of the handle of the same order (repeat)")
    p.add_argument("--method", default=None, choices=("tow3d", "drag3d", "structure-only", "semantic-only"),
                   help="tow3d (default) or the Drag3D baseline; the ablations are structure-only, semantic-only")
    p.add_argument("--no-structure", action="store_true", help="turn the structure adaption module off")
    p.add_argument("--no-hold", action="store_true",
                   help="turn the far-field hold and metric off (hold_weight 0, far_metric 0): for an edit meant to "
                        "change the whole shape (taller, longer legs), which they would block until their retry")
    p.add_argument("--no-semantic", action="store_true", help="turn the semantic preservation module off")
    p.add_argument("--max-iters", type=int, default=None,
                   help="iteration limit (default 200; with the far-field hold or metric on, a drag that has not "
                        "reached its targets by then starts again with less of them for as many more: the metric "
                        "weakened (retry_metric), then the hold alone, then neither)")
    p.add_argument("--lr", type=float, default=None,
                   help="Adam learning rate the drag step starts at (default 2e-3; it rises up to lr_max = 8e-3 "
                        "when a drag would not finish in time, --set lr_boost=1 keeps it fixed)")
    p.add_argument("--keep-sphere", nargs=4, type=float, metavar=("X", "Y", "Z", "R"), default=None,
                   help="hold the shape inside this sphere fixed")
    p.add_argument("--keep-box", nargs=6, type=float, metavar=("X", "Y", "Z", "HX", "HY", "HZ"), default=None,
                   help="hold the shape inside this box (centre, half extents) fixed")
    p.add_argument("--encoder", default=None, choices=("efficientnet-lite0", "clip"),
                   help="image encoder of the semantic loss (default efficientnet-lite0, shipped; clip needs "
                        "--clip-weights)")
    p.add_argument("--clip-weights", default=None, metavar="PATH",
                   help="a local CLIP ViT image-tower file (open_clip/OpenAI state dict, TorchScript or "
                        "safetensors); CLIP weights are never downloaded")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any EditConfig field (repeatable), e.g. --set n_views=4")
    p.add_argument("--task", default=None, help="a task .json (see docs/EDITING.md); flags override it")
    p.add_argument("--out", default=None, help="the USD timeline (.usdc, default usd_out/edit.usdc)")
    p.add_argument("--export", default=None, choices=("obj", "glb", "ply"),
                   help="also write the edited mesh beside the stage in this format")
    p.add_argument("--device", default=None, help="cpu (default) or cuda:N")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-png", action="store_true", help="skip the before/after PNG renders")
    return p


def _parse_set(p, items, base: dict) -> dict:
    from .edit import EditError, parse_overrides

    try:
        return {**base, **parse_overrides(items)}
    except EditError as exc:
        p.error(str(exc))


def edit_main(argv) -> int:
    p = _parser()
    args = p.parse_args(argv)
    prog = "tow3d edit"

    # ---------------------------------------------------------------- gather and check every input first
    task = {}
    if args.task is not None:
        try:
            task = load_task(args.task)
        except TaskError as exc:
            p.error(str(exc))
    category = args.category or (task.get("category") if args.checkpoint is None else None)
    checkpoint = args.checkpoint or (task.get("checkpoint") if args.category is None else None)
    if category is None and checkpoint is None:
        p.error("give --category (chair, table, car), --checkpoint PATH or a --task with one of them")
    if category is not None and category not in _CATEGORIES:
        p.error(f"unknown category {category!r} (choose from {', '.join(_CATEGORIES)})")
    seed = task.get("seed", 0)
    if args.seed is not None:
        if not args.seed.strip().isdigit():
            p.error(f"--seed must be a non-negative integer, got {args.seed!r}")
        seed = int(args.seed)
    handles = args.handle if args.handle is not None else task.get("handles")
    targets = args.target if args.target is not None else task.get("targets")
    if not handles:
        p.error("give at least one --handle X Y Z (or 'handles' in the task file)")
    if not targets:
        p.error("give one --target X Y Z per handle (or 'targets' in the task file)")
    if len(handles) != len(targets):
        p.error(f"{len(handles)} handles but {len(targets)} targets: give one --target per --handle")
    for name, pts in (("handle", handles), ("target", targets)):
        for i, pt in enumerate(pts):
            if not all(math.isfinite(x) for x in pt):
                p.error(f"{name} {i} is not finite: {list(pt)}")
    if args.max_iters is not None and args.max_iters < 0:
        p.error(f"--max-iters must be >= 0, got {args.max_iters}")
    if args.threads is not None and args.threads < 1:
        p.error(f"--threads must be >= 1, got {args.threads}")

    from .cli import _device
    from .edit import EditError, KeepRegion, config_for_method
    from .export import ExportError, check_output_path

    device = _device(p, args.device)
    method = args.method or task.get("method", "tow3d")
    kw = dict(task.get("config", {}))
    kw.pop("method", None)
    if args.max_iters is not None:
        kw["max_iters"] = args.max_iters
    if args.lr is not None:
        kw["lr"] = args.lr
    if args.encoder is not None:
        kw["encoder"] = args.encoder
    elif args.clip_weights is not None:
        kw["encoder"] = "clip"
    kw = _parse_set(p, args.set, kw)
    if args.no_hold:
        kw["hold_weight"] = 0.0
        kw["far_metric"] = 0.0
    if "rows" in kw and isinstance(kw["rows"], list):
        kw["rows"] = tuple(kw["rows"])
    try:
        keep = task.get("keep")
        if args.keep_sphere is not None and args.keep_box is not None:
            p.error("give at most one of --keep-sphere and --keep-box")
        if args.keep_sphere is not None:
            keep = KeepRegion.sphere(args.keep_sphere[:3], args.keep_sphere[3])
        elif args.keep_box is not None:
            keep = KeepRegion.box(args.keep_box[:3], args.keep_box[3:])
        elif keep is not None:
            keep = KeepRegion.from_dict(keep)
        kw["keep"] = keep
        config = config_for_method(method, **kw)
        if args.no_structure or args.no_semantic:
            config = config.replace(structure=config.structure and not args.no_structure,
                                    semantic=config.semantic and not args.no_semantic)
    except (EditError, TypeError) as exc:
        p.error(str(exc))
    out = args.out
    if out is None:
        Path("usd_out").mkdir(exist_ok=True)
        out = "usd_out/edit.usdc"
    try:
        out = check_output_path(out, (".usdc", ".usd", ".usda"))
    except ExportError as exc:
        p.error(str(exc))
    stem = out.with_suffix("")
    side = {"before": Path(f"{stem}_before.png"), "after": Path(f"{stem}_after.png")}
    export_path = Path(f"{stem}.{args.export}") if args.export else None

    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    from .models import ModelFileError, load_default, load_model

    try:
        model = load_model(checkpoint, device) if checkpoint else load_default(category, device)
    except ModelFileError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    from .edit import EditSession, continue_message, retry_message

    encoder = None
    if config.semantic:
        from .encoders import EncoderError, load_encoder

        try:
            encoder = load_encoder(config.encoder, weights=args.clip_weights, device=device)
        except (EncoderError, ValueError) as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
    try:
        session = EditSession(model, seed=seed, truncation_psi=args.psi if args.psi is not None else task.get("psi"),
                              encoder=encoder)
        snap = session.set_drag(handles, targets, snap_tolerance=config.snap_tolerance)
    except EditError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for i, d in enumerate(snap.distances.tolist()):
        if d > 1e-4:
            print(f"handle {i} snapped {d:.4f} onto the surface at "
                  f"({', '.join(f'{x:.4f}' for x in snap.snapped[i].tolist())})")

    # ---------------------------------------------------------------- run, one USD time sample per iteration
    from .timeline import TimelineWriter

    name = category or Path(checkpoint).stem
    meta = {"model": name, "seed": seed, "method": config.method, "device": str(device),
            "handles_given": snap.given.tolist(), "handles": snap.snapped.tolist(),
            "targets": session.targets.tolist(), "command": "tow3d edit " + " ".join(argv)}
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=config.max_iters, desc=f"{config.method} {name}#{seed}", unit="it", leave=True,
                   dynamic_ncols=True)
    # the far-field metric's Jacobian comes after iteration 0, before the first step (docs/EDITING.md)
    jacobian = session.metric_takes_jacobian(config)
    told = session.run_config(config)  # what the messages say of the retries: the ladder the run takes
    first = last = None
    n_retry = 0
    continued = False
    t0 = time.perf_counter()
    status = EXIT_OK
    try:
        with TimelineWriter(out, fps=24.0, config=config.to_dict(), metadata=meta) as writer:
            for k, state in enumerate(session.run(config)):
                _write_state(writer, k, state)
                first = state if first is None else first
                last = state
                if state.restarted or state.continued:
                    n_retry += state.restarted
                    continued = continued or state.continued
                    msg = (f"{continue_message(told)} (retry_continue)" if state.continued
                           else f"{retry_message(told, n_retry)} (hold_retry)")
                    if bar is not None:
                        bar.total += config.retry_continue if state.continued else config.max_iters
                        bar.write(msg)
                    else:
                        print(msg)
                if bar is not None and k > 0:
                    bar.update(1)
                    bar.set_postfix_str(_postfix(state), refresh=False)
                if k == 0 and jacobian and state.stop_reason is None:
                    msg = ("taking the far-field metric's Jacobian (one generator pass per optimised latent "
                           "coordinate) ...")
                    if bar is not None:
                        bar.write(msg)
                    else:
                        print(msg)
    except KeyboardInterrupt:
        status = EXIT_INTERRUPTED
    except (FloatingPointError, RuntimeError) as exc:
        if bar is not None:
            bar.close()
        print(f"{prog}: error: {exc}", file=sys.stderr)
        if last is not None:
            print(f"{out}: holds the {last.iteration + 1} iterations before the failure", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    if last is None:
        print(f"{prog}: interrupted before the first iteration; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED

    # ---------------------------------------------------------------- outputs beside the stage
    try:
        if not args.no_png:
            _write_render(side["before"], first)
            _write_render(side["after"], last)
        if export_path is not None:
            from .export import write_mesh

            m = last.mesh
            write_mesh(export_path, m.verts, m.faces, ((m.rgb + 1) / 2).clamp(0, 1))
    except (ExportError, OSError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    n_it = last.iteration
    reached = last.max_distance <= config.stop_distance
    print(f"{out}: {n_it + 1} frames ({n_it} iterations, {wall:.1f} s, {n_it / max(wall, 1e-9):.2f} it/s), "
          f"method {config.method}")
    for i, (h, t, d0, d) in enumerate(zip(last.handles.tolist(), last.targets.tolist(), first.distances.tolist(),
                                          last.distances.tolist())):
        print(f"  handle {i}: distance {d0:.4f} -> {d:.4f} (target ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}))")
    if status == EXIT_INTERRUPTED:
        print(f"{prog}: interrupted; the stage holds the {n_it + 1} finished frames", file=sys.stderr)
    elif not reached:
        times = "twice" if n_retry == 1 else f"{n_retry + 1} times"
        limit = (f"--max-iters {config.max_iters}" + (f" ({times}: hold_retry)" if n_retry else "")
                 + (f" and {config.retry_continue} more going on (retry_continue)" if continued else ""))
        print(f"  stopped at {limit} before the stop distance {config.stop_distance:g} "
              f"(largest distance {last.max_distance:.4f})")
    else:
        print(f"  reached the stop distance {config.stop_distance:g}")
    if not args.no_png:
        print(f"  renders: {side['before']}, {side['after']}")
    if export_path is not None:
        print(f"  mesh: {export_path}")
    return status


def _postfix(state) -> str:
    l = state.losses
    parts = [f"dist {state.max_distance:.4f}", f"motion {l['motion']:.4f}"]
    if l.get("sdf"):
        parts.append(f"sdf {l['sdf']:.4f}")
    if l.get("structure"):
        parts.append(f"geo {l['structure']:.4f}")
    if l.get("semantic"):
        parts.append(f"sem {l['semantic']:.4f}")
    return ", ".join(parts)


def _write_state(writer, frame: int, state) -> None:
    m = state.mesh
    writer.write_frame(frame, m.verts, m.faces, ((m.rgb + 1) / 2).clamp(0, 1), handles=state.handles,
                       targets=state.targets, structure=state.structure, scalars=state.scalars(),
                       arrays={"distances": state.distances})


def _write_render(path: Path, state) -> None:
    from .export import write_png
    from .timeline import render_points_preview

    m = state.mesh
    img = render_points_preview(m.verts, m.faces, ((m.rgb + 1) / 2).clamp(0, 1), handles=state.handles,
                                targets=state.targets, resolution=384)
    write_png(path, img)
