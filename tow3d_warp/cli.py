"""The `tow3d` command line: the one place that turns flags into a device and a config."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="tow3d", description="ToW3D point-based mesh editing with Warp kernels")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("profile", help="time each Warp op against its torch reference", add_help=False)
    sub.add_parser("train", help="train a default generator (auto-decoder) for a category", add_help=False)
    sub.add_parser("sample", help="write a generated mesh (.usdc/.usda/.obj/.glb/.ply) or a contact sheet (.png)",
                   add_help=False)
    sub.add_parser("edit", help="drag handles to targets (ToW3D or the Drag3D baseline); writes a USD timeline",
                   add_help=False)
    sub.add_parser("usd-info", help="summarise an edit's USD timeline; render a filmstrip of its frames",
                   add_help=False)
    sub.add_parser("serve", help="the browser editor: click handles, drag targets, Run/Stop/Undo, export",
                   add_help=False)
    sub.add_parser("eval", help="run the evaluation suite (Drag3D vs ToW3D and ablations) and write the report",
                   add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "profile":
        from .profile import main as profile_main

        return profile_main(rest)
    if cmd == "train":
        return train_main(rest)
    if cmd == "sample":
        return sample_main(rest)
    if cmd == "edit":
        from .edit_cli import edit_main

        return edit_main(rest)
    if cmd == "usd-info":
        from .timeline import usd_info_main

        return usd_info_main(rest)
    if cmd == "serve":
        from .serve import serve_main

        return serve_main(rest)
    if cmd == "eval":
        from .evaluation.cli import eval_main

        return eval_main(rest)
    parser.print_usage(sys.stderr)
    print(f"tow3d: error: unknown command {cmd!r} (choose from: profile, train, sample, edit, usd-info, serve, eval)",
          file=sys.stderr)
    return 2


# --------------------------------------------------------------------------------------------------------------
# tow3d train / tow3d sample

_CATEGORIES = ("chair", "table", "car")


def _device(parser: argparse.ArgumentParser, name: str | None):
    """The torch device of a --device flag (default cpu), or a parser error."""
    import torch

    if name is None:
        return torch.device("cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, ValueError):
        parser.error(f"invalid --device {name!r} (use cpu or cuda:N)")
    if dev.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {name}: CUDA is not available on this machine")
    if dev.type not in ("cpu", "cuda"):
        parser.error(f"--device {name}: only cpu and cuda devices are supported")
    return dev


def _config_overrides(parser: argparse.ArgumentParser, items: list[str]) -> dict:
    from dataclasses import fields

    from .generator import GeneratorConfig

    types = {f.name: f.type for f in fields(GeneratorConfig)}
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            parser.error(f"--config expects KEY=VALUE with KEY a GeneratorConfig field ({', '.join(types)}), "
                         f"got {item!r}")
        try:
            out[key] = float(value) if "float" in str(types[key]) else int(value)
        except ValueError:
            parser.error(f"--config {key}: not a number: {value!r}")
    return out


def train_main(argv) -> int:
    """``tow3d train``: see ``tow3d train --help``."""
    p = argparse.ArgumentParser(prog="tow3d train", description="Train a default generator (auto-decoder on "
                                "procedural shapes plus the sweethome train split) and write its model file.")
    p.add_argument("--category", required=True, help="chair, table or car")
    p.add_argument("--steps", type=int, default=None, help="optimisation steps (default 2000)")
    p.add_argument("--minutes", type=float, default=None,
                   help="wall-clock budget of the training loop; the run stops and exports when it is spent")
    p.add_argument("--device", default=None, help="cpu (default) or cuda:N")
    p.add_argument("--out", default=None, help="output folder (default usd_out/train/<category>)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--seed", type=int, default=None, help="seed of the initialisation and sampling (default 0)")
    p.add_argument("--batch", type=int, default=None, help="shapes per step (default 4)")
    p.add_argument("--export-model", default=None, help="final model file (default <out>/model.pt)")
    p.add_argument("--procedural", type=int, default=64, help="procedural shapes (seeds 0..N-1), default 64")
    p.add_argument("--no-sweethome", action="store_true", help="procedural shapes only")
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints (default 100)")
    p.add_argument("--psi", type=float, default=None, help="default truncation psi stored in the model file")
    p.add_argument("--config", action="append", default=[], metavar="KEY=VALUE",
                   help="override a GeneratorConfig field of the default architecture (repeatable)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainSettings field (repeatable), e.g. --set code_noise=0.5")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; 1 is faster on a CPU shared with other jobs)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.category not in _CATEGORIES:
        p.error(f"unknown category {args.category!r} (choose from {', '.join(_CATEGORIES)})")
    device = _device(p, args.device)
    if args.threads is not None:
        if args.threads < 1:
            p.error(f"--threads must be >= 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)

    import dataclasses

    from .models import default_config
    from .train import TrainError, TrainSettings, train

    kw = {"category": args.category}
    for flag, key in (("steps", "steps"), ("minutes", "max_minutes"), ("seed", "seed"), ("batch", "batch"),
                      ("checkpoint_every", "checkpoint_every"), ("psi", "truncation_psi")):
        if getattr(args, flag) is not None:
            kw[key] = getattr(args, flag)
    ftypes = {f.name: f.type for f in dataclasses.fields(TrainSettings)}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep or key not in ftypes or key == "category":
            p.error(f"--set expects KEY=VALUE with KEY a TrainSettings field, got {item!r}")
        try:
            if str(ftypes[key]) == "bool":
                if value.lower() not in ("0", "1", "true", "false"):
                    raise ValueError(value)
                kw[key] = value.lower() in ("1", "true")
            else:
                kw[key] = int(value) if str(ftypes[key]) == "int" else float(value)
        except ValueError:
            p.error(f"--set {key}: not a valid value: {value!r}")
    try:
        settings = TrainSettings(**kw)
        config = default_config(**_config_overrides(p, args.config)) if args.config else None
    except (TypeError, ValueError) as exc:
        p.error(str(exc))
    out = args.out or f"usd_out/train/{args.category}"
    try:
        result = train(settings, out, config=config, device=device, resume=args.resume,
                       export_path=args.export_model, progress=not args.no_progress,
                       n_procedural=args.procedural, sweethome=not args.no_sweethome)
    except (TrainError, ValueError, OSError) as exc:
        print(f"tow3d train: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tow3d train: interrupted; resume with --resume", file=sys.stderr)
        return 130
    losses = ", ".join(f"{k} {v:.4f}" for k, v in result.losses.items())
    print(f"{result.model_path}: {result.steps} steps, {result.wall_time_s / 60:.1f} min; {losses}")
    return 0


def sample_main(argv) -> int:
    """``tow3d sample``: see ``tow3d sample --help``."""
    p = argparse.ArgumentParser(prog="tow3d sample", description="Write a generated mesh with vertex colours, or a "
                                "4x4 contact sheet of 16 seeds.")
    p.add_argument("--category", default=None, help="chair, table or car (the shipped default model)")
    p.add_argument("--checkpoint", default=None, help="a model file of your own (tow3d train's model.pt)")
    p.add_argument("--seed", default="0", help="non-negative integer seed (the first of 16 with --sheet)")
    p.add_argument("--out", default=None,
                   help="mesh file: .usdc, .usda, .usd, .obj, .glb or .ply (default usd_out/<category><seed>.usdc)")
    p.add_argument("--sheet", default=None, help="write a 4x4 contact sheet of 16 seeds to this .png instead")
    p.add_argument("--psi", type=float, default=None, help="truncation psi (default: the model's)")
    p.add_argument("--device", default=None, help="cpu (default) or cuda:N")
    p.add_argument("--resolution", type=int, default=192, help="pixels per contact-sheet tile (default 192)")
    args = p.parse_args(argv)
    if args.checkpoint is None and args.category is None:
        p.error("give --category (chair, table, car) or --checkpoint PATH")
    if args.category is not None and args.category not in _CATEGORIES:
        p.error(f"unknown category {args.category!r} (choose from {', '.join(_CATEGORIES)})")
    try:
        seed = int(args.seed, 10)
    except ValueError:
        seed = -1
    if seed < 0 or not args.seed.strip().isdigit():
        p.error(f"--seed must be a non-negative integer, got {args.seed!r}")
    if args.sheet is not None and args.out is not None:
        p.error("give either --out or --sheet, not both")
    if args.resolution < 16 or args.resolution > 2048:
        p.error(f"--resolution must lie in [16, 2048], got {args.resolution}")
    device = _device(p, args.device)

    from pathlib import Path

    from .export import ExportError, check_output_path, write_mesh, write_png
    from .models import ModelFileError, load_default, load_model

    name = args.category or Path(args.checkpoint).stem
    if args.sheet is not None:
        target, exts = args.sheet, (".png",)
    else:
        target, exts = args.out, None
        if target is None:
            Path("usd_out").mkdir(exist_ok=True)
            target = f"usd_out/{name}{seed}.usdc"
    try:
        target = check_output_path(target, exts) if exts else check_output_path(target)
    except ExportError as exc:
        p.error(str(exc))
    try:
        model = load_model(args.checkpoint, device) if args.checkpoint else load_default(args.category, device)
    except ModelFileError as exc:
        print(f"tow3d sample: error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.sheet is not None:
            from .export import contact_sheet

            sheet = contact_sheet(model, list(range(seed, seed + 16)), resolution=args.resolution,
                                  truncation_psi=args.psi)
            write_png(target, sheet)
            print(f"{target}: seeds {seed}-{seed + 15}, {sheet.shape[1]}x{sheet.shape[0]}")
        else:
            mesh = model.mesh(seed, args.psi)
            colors = ((mesh.rgb + 1.0) / 2.0).clamp(0.0, 1.0)
            write_mesh(target, mesh.verts, mesh.faces, colors)
            print(f"{target}: seed {seed}, {mesh.verts.shape[0]} vertices, {mesh.faces.shape[0]} faces")
    except (ExportError, OSError) as exc:
        print(f"tow3d sample: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
