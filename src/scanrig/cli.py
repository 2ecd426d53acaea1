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


def _synth(args) -> int:
    import importlib.util

    missing = [m for m in ("anny", "skimage", "fast_simplification") if importlib.util.find_spec(m) is None]
    if missing:
        print(f"scanrig: error: synth needs {', '.join(missing)}: pip install 'scanrig[synth]'",
              file=sys.stderr)
        return EXIT_USAGE
    from .synth.dataset import DatasetError, synthesize
    from .synth.sample import MOTIONS

    if args.n < 1:
        print("scanrig: error: --n must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    try:
        summary = synthesize(args.out, args.n, args.seed, workers=args.workers,
                             scheduler=args.scheduler, motions=args.motions or MOTIONS,
                             progress=not args.quiet)
    except DatasetError as error:
        print(f"scanrig: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    for index, reason in sorted(summary["failed"].items()):
        print(f"scanrig: error: sample {index}: {reason}", file=sys.stderr)
    print(f"{args.out}: {summary['made']} made, {summary['skipped']} already there, "
          f"{len(summary['failed'])} failed")
    return EXIT_INTERNAL if summary["failed"] else EXIT_OK


def _train(args) -> int:
    from .train import train_orient

    if not (Path(args.data) / "manifest.json").exists():
        print(f"scanrig: error: {args.data}: not a dataset from scanrig synth (no manifest.json)",
              file=sys.stderr)
        return EXIT_USAGE
    metrics = train_orient(args.data, args.out, epochs_up=args.epochs_up,
                           epochs_facing=args.epochs_facing, seed=args.seed, progress=not args.quiet)
    print(f"{args.out}: validation {metrics}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="scanrig", description="Rig raw 3D human scans automatically.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    interior = sub.add_parser("interior", help="write the interior point cloud of scans")
    interior.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh or point cloud files")
    interior.add_argument("--out", help="output folder (default: beside each input)")
    interior.add_argument("--units", default="auto", choices=["auto", "m", "cm", "mm"])
    interior.add_argument("--n-spheres", type=int, default=2200, help="about how many points")
    interior.set_defaults(run=_interior)

    synth = sub.add_parser("synth", help="make a synthetic dataset of damaged scans with ground truth")
    synth.add_argument("--n", type=int, required=True, help="number of samples (0..n-1)")
    synth.add_argument("--out", required=True, help="dataset folder (resumes if it exists)")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--workers", type=int, default=2, help="local worker processes (0: in this process)")
    synth.add_argument("--scheduler", help="address of a Dask scheduler to run on instead")
    synth.add_argument("--motions", help="folder of BVH clips to pose from (default ../shared/data/motions)")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(run=_synth)

    train = sub.add_parser("train", help="train the models on a synthetic dataset")
    train.add_argument("model", choices=["orient"])
    train.add_argument("--data", required=True, help="a dataset folder from scanrig synth")
    train.add_argument("--out", required=True, help="weights file (a checkpoint beside it resumes)")
    train.add_argument("--epochs-up", type=int, default=100)
    train.add_argument("--epochs-facing", type=int, default=60)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--quiet", action="store_true")
    train.set_defaults(run=_train)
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
