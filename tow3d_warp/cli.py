"""The `tow3d` command line: the one place that turns flags into a device and a config."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="tow3d", description="ToW3D point-based mesh editing with Warp kernels")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.add_parser("profile", help="time each Warp op against its torch reference", add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "profile":
        from .profile import main as profile_main

        return profile_main(rest)
    parser.print_usage(sys.stderr)
    print(f"tow3d: error: unknown command {cmd!r} (choose from: profile)", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
