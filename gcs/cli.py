"""`spider-gcs`: the ground-station command line.

One `_cmd_<name>(args) -> int` function per subcommand, registered on the subparsers by its
`_add_<name>(subparsers)` function; `build_parser` calls every function in `_SUBCOMMANDS`. A new
subcommand (up, fly, upload, ...) is one more `_add_*` / `_cmd_*` pair and one entry there.

Exit codes: 0 success, 2 usage error (argparse's own, or a request this build cannot serve).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


# ------------------------------------------------------------------------------------------ paper

def _add_paper(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper", help="fly every paper experiment with all three controllers; write tables and figures",
        description="Fly every experiment of missions/paper (every variant, MASMC/SMC/PID), write "
                    "results.json, tables.md (Tables 2-4, ours beside the paper's) and the figures to "
                    "--out, and print the tables.")
    p.add_argument("--in-process", action="store_true",
                   help="compose the SITL vehicle and the autopilot in this process (no sockets)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=_cmd_paper)


def _cmd_paper(args: argparse.Namespace) -> int:
    if not args.in_process:
        print("spider-gcs paper: error: the multi-process paper run is not available yet; use --in-process",
              file=sys.stderr)
        return 2
    from .paper import run_paper

    out = run_paper(args.out, in_process=True, progress=not args.no_progress)
    print(out["tables_md"])
    wall = out["meta"]["wall_s"]
    print(f"wrote {len(out['files'])} files to {args.out} "
          f"({out['meta']['flights']} flights, {wall['total']:.1f} s wall: "
          f"{wall['flights']:.1f} s flying, {wall['figures']:.1f} s figures)")
    return 0


# ------------------------------------------------------------------------------------------- main

_SUBCOMMANDS = (_add_paper,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spider-gcs", description="Rolling Spider SITL ground station")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse argv (default sys.argv[1:]) and run the subcommand; returns its exit code.

    Usage errors raise SystemExit(2) from argparse, as the console script expects.
    """
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
