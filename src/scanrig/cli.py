"""The `scanrig` command line.

Every failure a user can cause is one line on stderr, `scanrig: error: <input>: <reason>`,
and exit status 2; nothing half-written is left behind.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .io import ScanError, load_scan, write_points_ply

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as every other failure
        print(f"scanrig: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _interior(args) -> int:
    from .interior import interior_cloud

    failed = 0
    for name in args.inputs:
        path = Path(name)
        try:
            start = time.perf_counter()
            scan = load_scan(path, units=args.units)
            cloud = interior_cloud(scan, n_spheres=args.n_spheres)
            out_dir = Path(args.out) if args.out else path.parent
            target = out_dir / f"{path.stem}.interior.ply"
            # in the input's own frame and units, radius too
            write_points_ply(target, cloud.centers_in_input(), radius=cloud.radii / scan.scale)
            print(f"{name}: {len(cloud)} interior points (units {scan.units}) -> {target} "
                  f"in {time.perf_counter() - start:.2f} s")
        except ScanError as error:
            print(f"scanrig: error: {name}: {error}", file=sys.stderr)
            failed += 1
        except OSError as error:
            print(f"scanrig: error: {name}: cannot write output ({error.strerror})", file=sys.stderr)
            failed += 1
    return EXIT_USAGE if failed else EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="scanrig", description="Rig raw 3D human scans automatically.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    interior = sub.add_parser("interior", help="write the interior point cloud of scans")
    interior.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh or point cloud files")
    interior.add_argument("--out", help="output folder (default: beside each input)")
    interior.add_argument("--units", default="auto", choices=["auto", "m", "cm", "mm"])
    interior.add_argument("--n-spheres", type=int, default=2200, help="about how many points")
    interior.set_defaults(run=_interior)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("scanrig: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # a bug, not the user's fault: still one line
        print(f"scanrig: internal error: {type(error).__name__}: {error}", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
