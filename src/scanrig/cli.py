"""The `scanrig` command line.

Every failure a user can cause is one line on stderr, `scanrig: error: <input>: <reason>`,
and exit status 2; nothing half-written is left behind.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from .io import ScanError, load_scan, write_points_ply
from .limits import ScanLimits

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as every other failure
        print(f"scanrig: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _interior(args) -> int:
    from .interior import interior_cloud

    def one(name):
        path = Path(name)
        scan = load_scan(path, units=args.units)
        cloud = interior_cloud(scan, n_spheres=args.n_spheres)
        target = _out_dir(args, path) / f"{path.stem}.interior.ply"
        # in the input's own frame and units, radius too
        write_points_ply(target, cloud.centers_in_input(), radius=cloud.radii / scan.scale)
        return f"{len(cloud)} interior points (units {scan.units}) -> {target}"

    return _each_input(args.inputs, one)


def _out_dir(args, path: Path) -> Path:
    return Path(args.out) if args.out else path.parent


def _each_input(inputs, one) -> int:
    """Run `one(path) -> summary` on every input; a failure is one line on stderr and
    does not stop the others. Exit 2 if any failed."""
    failed = 0
    for name in inputs:
        try:
            start = time.perf_counter()
            summary = one(name)
            print(f"{name}: {summary} in {time.perf_counter() - start:.2f} s")
        except ScanError as error:
            print(f"scanrig: error: {name}: {error}", file=sys.stderr)
            failed += 1
        except OSError as error:
            from .batch import failure_reason

            print(f"scanrig: error: {name}: {failure_reason(error)}", file=sys.stderr)
            failed += 1
    return EXIT_USAGE if failed else EXIT_OK


RIG_FORMATS = ("glb", "json", "bvh")
SKELETON_HELP = ("where the joints go: scanrig (the training skeleton, the default), a shipped convention "
                 "(biped: 3ds Max Biped; makehuman) or a .json from fit-skeleton")


def _rig_request(args):
    """(formats, RigOptions, ExportOptions) from the options `rig` and `batch` share, or
    None after one error line for a bad --out, --format, --up or --skeleton."""
    from . import storage
    from .conventions import resolve
    from .export import ExportOptions
    from .pipeline import RigOptions, parse_up

    if args.out and not storage.is_url(args.out) and Path(args.out).exists() and not Path(args.out).is_dir():
        print(f"scanrig: error: --out {args.out}: a file, not a folder", file=sys.stderr)
        return None
    formats = [f.strip() for f in args.format.split(",") if f.strip()]
    if not formats or any(f not in RIG_FORMATS for f in formats):
        print(f"scanrig: error: --format {args.format}: choose from {', '.join(RIG_FORMATS)}", file=sys.stderr)
        return None
    try:
        parse_up(args.up)
    except ScanError as error:
        print(f"scanrig: error: --up {args.up}: {error}", file=sys.stderr)
        return None
    try:  # read here: batch workers get the convention itself, not a path they may not see
        skeleton = resolve(args.skeleton)
    except ScanError as error:
        print(f"scanrig: error: --skeleton {args.skeleton}: {error}", file=sys.stderr)
        return None
    export = ExportOptions(bvh_units=args.bvh_units, bone_names=args.bone_names, keep_frame=args.keep_frame,
                           rest_pose=args.rest_pose)
    return formats, RigOptions(units=args.units, up=args.up, orient=not args.no_orient, skeleton=skeleton), export


def _rig(args) -> int:
    from . import storage
    from .batch import apart, rig_files

    request = _rig_request(args)
    if request is None:
        return EXIT_USAGE
    formats, options, export = request
    inputs = list(dict.fromkeys(args.inputs))  # a scan named twice is rigged once
    stems = dict(zip(inputs, apart(inputs, [storage.join(args.out or storage.parent(name), storage.stem(name))
                                            for name in inputs])))

    def one(name):
        outputs = [f"{stems[name]}.rig.{f}" for f in formats] + ([f"{stems[name]}.rig.png"] if args.preview else [])
        rigged = rig_files(name, outputs, options, export)
        low, missing = rigged["low_confidence"], rigged["missing_files"]
        return (f"21 joints (units {rigged['units']}{', low confidence: ' + ' '.join(low) if low else ''}"
                f"{', files it names not found: ' + ' '.join(missing) if missing else ''}) -> {', '.join(outputs)}")

    return _each_input(inputs, one)


def _batch(args) -> int:
    from . import storage
    from .batch import run_batch, summary_table

    request = _rig_request(args)
    if request is None:
        return EXIT_USAGE
    formats, options, export = request
    if args.workers < 1:
        print("scanrig: error: --workers must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    limits = _limits(args)
    if limits is None:
        return EXIT_USAGE
    options = dataclasses.replace(options, limits=limits)
    try:
        summary = run_batch(args.inputs, args.out, formats=formats, preview=args.preview, options=options,
                            workers=args.workers, scheduler=args.scheduler, progress=not args.quiet,
                            export=export)
    except (ConnectionError, OSError, ScanError) as error:
        print(f"scanrig: error: {args.out}: {error}" if isinstance(error, ScanError) else f"scanrig: error: {error}",
              file=sys.stderr)
        return EXIT_USAGE
    for name, reason in summary["failed"]:
        print(f"scanrig: error: {name}: {reason}", file=sys.stderr)
    print(summary_table(summary))
    print(f"log -> {storage.join(args.out, 'batch.jsonl')}")
    return EXIT_USAGE if summary["failed"] else EXIT_OK


def _serve(args) -> int:
    from .serve import serve

    limits = _limits(args)
    if limits is None:
        return EXIT_USAGE
    try:
        serve(args.host, args.port, jobs_dir=args.jobs, limits=limits, workers=args.workers,
              token=args.token or os.environ.get("SCANRIG_TOKEN"), web_dir=args.web_dir, keep_days=args.keep_days)
    except ScanError as error:
        print(f"scanrig: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK


def _eval(args) -> int:
    import json

    from .conventions import resolve
    from .eval import (by_subset, evaluate, is_synthetic, load_cases, own_conventions, rig_each, summarise,
                       variants)

    if not Path(args.data).is_dir():
        print(f"scanrig: error: {args.data}: no such dataset folder", file=sys.stderr)
        return EXIT_USAGE
    cases = load_cases(args.data, rotate_mode=args.rotate, damage=args.damage, repeats=args.repeats,
                       seed=args.seed, limit=args.limit)
    try:
        if args.skeleton == "own":
            if is_synthetic(args.data):
                raise ScanError("--skeleton own needs a realval-style folder (subjects to leave out)")
            pipelines = variants(False)
            records = own_conventions(rig_each(cases, pipelines["scanrig"], progress=not args.quiet))
        else:
            skeleton = resolve(args.skeleton)
            pipelines = {name: dataclasses.replace(options, skeleton=skeleton)
                         for name, options in variants(args.ablations).items()}
            records = evaluate(cases, pipelines, progress=not args.quiet)
    except ScanError as error:
        print(f"scanrig: error: --skeleton {args.skeleton}: {error}", file=sys.stderr)
        return EXIT_USAGE
    if not records["scanrig"]:
        print(f"scanrig: error: {args.data}: no test cases found", file=sys.stderr)
        return EXIT_USAGE
    run = {"data": str(args.data), "rotate": args.rotate, "damage": args.damage,
           "repeats": args.repeats, "seed": args.seed, "skeleton": str(args.skeleton)}
    summaries = {name: summarise(r) for name, r in records.items()}
    shown = dict(summaries)
    if not is_synthetic(args.data):  # realval's subsets (rocketbox, makehuman) each in their own
        shown.update({f"{name} / {subset}": summarise(part) for name, r in records.items()
                      for subset, part in by_subset(r).items()})
    print(json.dumps({"run": run, **{name: {k: v for k, v in s.items() if not k.startswith("per_joint")}
                                     for name, s in shown.items()}}, indent=1))
    if args.report:
        from .report import write_report
        again = load_cases(args.data, rotate_mode=args.rotate, damage=args.damage, repeats=args.repeats,
                           seed=args.seed, limit=args.limit)
        write_report(args.report, records, summaries, run, cases=again)
        print(f"report -> {args.report}")
    return EXIT_OK


def _fit_skeleton(args) -> int:
    from .conventions import fit
    from .eval import fitting_examples, load_cases, rig_each, subject_of, variants

    if not Path(args.data).is_dir():
        print(f"scanrig: error: {args.data}: no such folder", file=sys.stderr)
        return EXIT_USAGE
    cases = load_cases(args.data, rotate_mode=args.rotate, damage=args.damage, repeats=args.repeats,
                       seed=args.seed, subjects=args.subjects)
    rigged = list(rig_each(cases, variants(False)["scanrig"], progress=not args.quiet))
    for case, found in rigged:
        if isinstance(found, str):
            print(f"scanrig: warning: {case.name}: left out ({found})", file=sys.stderr)
    try:
        convention = fit(fitting_examples(rigged), args.name or Path(args.out).stem)
    except ScanError as error:
        print(f"scanrig: error: {args.data}: {error} (subjects {args.subjects!r} with rest_joints.json)",
              file=sys.stderr)
        return EXIT_USAGE
    convention.save(args.out)
    print(f"{args.out}: skeleton {convention.name!r} fitted on {convention.examples} rigged scans "
          f"of {len({subject_of(case) for case, _ in rigged})} subjects")
    return EXIT_OK


def _animate(args) -> int:
    from .animate import animate, write_preview_strip

    for path in (args.rig, args.motion):
        if not Path(path).is_file():
            print(f"scanrig: error: {path}: file not found", file=sys.stderr)
            return EXIT_USAGE
    try:
        frames, seconds = animate(args.rig, args.motion, args.out)
        if args.preview:
            write_preview_strip(args.out, Path(args.out).with_suffix(".png"))
    except ValueError as error:  # it names the file at fault
        print(f"scanrig: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as error:
        print(f"scanrig: error: {error.filename or args.out}: {error.strerror or error}", file=sys.stderr)
        return EXIT_USAGE
    print(f"{args.out}: {frames} frames, {seconds:.1f} s of {Path(args.motion).name}")
    return EXIT_OK


def _lacks_extra(command: str, modules) -> bool:
    """True, after one error line naming what to install, when a module of the
    command's extra (pyproject's optional dependencies of that name) is missing."""
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        print(f"scanrig: error: {command} needs {', '.join(missing)}: pip install 'scanrig[{command}]'",
              file=sys.stderr)
    return bool(missing)


def _input_shares(text: str) -> dict:
    """'points:0.1,soup:0.05' -> {'points': 0.1, 'soup': 0.05}, checked."""
    from .synth.damage import INPUT_KINDS

    shares = {}
    for item in text.split(","):
        kind, _, share = item.partition(":")
        if kind not in INPUT_KINDS or kind == "mesh":
            raise ValueError(f"no input kind {kind!r}; known: {', '.join(k for k in INPUT_KINDS if k != 'mesh')}")
        try:
            shares[kind] = float(share)
        except ValueError:
            raise ValueError(f"{item!r} is not KIND:SHARE") from None
        if not 0.0 <= shares[kind] <= 1.0:
            raise ValueError(f"the share of {kind} must be between 0 and 1")
    if sum(shares.values()) > 1.0 + 1e-9:
        raise ValueError("the shares add up to more than 1")
    return dict(sorted(shares.items()))


def _synth(args) -> int:
    if _lacks_extra("synth", ("anny", "torch")):
        return EXIT_USAGE
    from .synth.dataset import DatasetError, synthesize
    from .synth.sample import MOTIONS

    if args.n < 1:
        print("scanrig: error: --n must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    motions = Path(args.motions or MOTIONS)
    params = {}
    if args.clips:
        params["clips"] = sorted(set(args.clips.split(",")))
        unknown = [c for c in params["clips"] if not (motions / f"{c}.bvh").is_file()]
        if unknown:
            print(f"scanrig: error: no clip {unknown[0]}.bvh in {motions}", file=sys.stderr)
            return EXIT_USAGE
    if args.mocap_share is not None:
        if not 0.0 <= args.mocap_share <= 1.0:
            print("scanrig: error: --mocap-share must be between 0 and 1", file=sys.stderr)
            return EXIT_USAGE
        params["mocap_share"] = args.mocap_share
    if args.input_kinds:
        try:
            params["input_kinds"] = _input_shares(args.input_kinds)
        except ValueError as error:
            print(f"scanrig: error: --input-kinds: {error}", file=sys.stderr)
            return EXIT_USAGE
    try:
        summary = synthesize(args.out, args.n, args.seed, workers=args.workers,
                             scheduler=args.scheduler, params=params, motions=motions,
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
    if args.model == "confidence":
        return _train_confidence(args)
    if args.model == "search":
        return _train_search(args)
    if _lacks_extra("train", ("torch",)):
        return EXIT_USAGE
    from .train import train_orient, train_refine, train_segment, train_skeleton_frame, train_skin

    for folder in args.data:
        if not (Path(folder) / "manifest.json").exists():
            print(f"scanrig: error: {folder}: not a dataset from scanrig synth (no manifest.json)", file=sys.stderr)
            return EXIT_USAGE
    if len(args.data) > 1 and args.model not in ("segment", "orient", "frame"):
        print(f"scanrig: error: train {args.model} takes one --data folder", file=sys.stderr)
        return EXIT_USAGE
    data = args.data[0]
    if args.model == "orient":
        metrics = train_orient(args.data, args.out, epochs_up=args.epochs_up, epochs_facing=args.epochs_facing,
                               epochs_refine=args.epochs_refine, epochs_flip=args.epochs_flip, seed=args.seed,
                               lr_facing=args.lr or 5e-4,
                               init=args.init, progress=not args.quiet)
    elif args.model == "segment":
        metrics = train_segment(args.data, args.out, epochs=args.epochs or 20, seed=args.seed, lr=args.lr or 1e-3,
                                init=args.init, progress=not args.quiet)
    elif args.model == "refine":
        metrics = train_refine(data, args.out, epochs=args.epochs or 40, seed=args.seed, lr=args.lr or 1e-3,
                               init=args.init, progress=not args.quiet)
    elif args.model == "frame":
        metrics = train_skeleton_frame(args.data, args.out, epochs=args.epochs or 600, seed=args.seed,
                                       lr=args.lr or 2e-3, turns=args.turns[0], progress=not args.quiet)
    else:
        metrics = train_skin(data, args.out, epochs=args.epochs or 40, seed=args.seed,
                             predicted=args.predicted, progress=not args.quiet)
    print(f"{args.out}: validation {metrics}")
    return EXIT_OK


def _train_confidence(args) -> int:
    """Fit the confidence's calibration on rigged scans of each --data folder (a
    synthetic dataset's val split, or a folder shaped like realval), --turns SO(3)
    turns each with scan damage, and of a realval-shaped folder's meshes in the data
    engine's poses, --posed-turns each (given as each of --posed-kinds, or with scan
    damage); the rigs are cached beside --out."""
    import json

    from .confidence import calibration_error, fit_sets, fitting_set
    from .eval import is_synthetic
    from .io import atomic_write
    from .synth.damage import check_input_kinds

    if len(args.turns) not in (1, len(args.data)):
        print("scanrig: error: train confidence takes one --turns, or one per --data folder", file=sys.stderr)
        return EXIT_USAGE
    turns = args.turns * len(args.data) if len(args.turns) == 1 else args.turns
    kinds = tuple(args.posed_kinds.split(",")) if args.posed_kinds else None
    try:
        check_input_kinds(kinds or ())
    except ValueError as error:
        print(f"scanrig: error: --posed-kinds: {error}", file=sys.stderr)
        return EXIT_USAGE
    sets, names = [], []
    for folder, turn_count in zip(args.data, turns):
        if not Path(folder).is_dir():
            print(f"scanrig: error: {folder}: not a folder", file=sys.stderr)
            return EXIT_USAGE
        cache = Path(args.out + ".cases") / Path(folder).resolve().name
        runs = [(folder, turn_count, False)]
        if args.posed_turns and not is_synthetic(folder):  # a synthetic dataset's scans are posed already
            runs.append((f"{folder} (posed)", args.posed_turns, True))
        for name, count, posed in runs:
            place = cache.with_name(cache.name + "-posed" + "".join(f"-{k}" for k in kinds or ())) if posed else cache
            sets.append(fitting_set(folder, place, turns=count, seed=args.seed, posed=posed,
                                    kinds=kinds if posed else None, progress=not args.quiet))
            names.append(name)
            if not len(sets[-1]["near"]):
                print(f"scanrig: error: {name}: no scan to fit on", file=sys.stderr)
                return EXIT_USAGE
    meta = {"data": [Path(f).name for f in args.data], "turns": turns, "posed_turns": args.posed_turns,
            "posed_kinds": list(kinds or ()),
            "seed": args.seed, "scans": [len(s["near"]) for s in sets]}
    calibration = fit_sets(sets, meta=meta)
    with atomic_write(Path(args.out), "w") as f:
        json.dump(calibration.to_json(), f, indent=1)
    for name, found in zip(names, sets):
        error = calibration_error(calibration.probability(found["evidence"]), found["near"])
        print(f"{args.out}: {name}: {len(found['near'])} scans, expected calibration error on them {error:.3f}")
    return EXIT_OK


def _train_search(args) -> int:
    """Fit the frame search's plausibility on the readings around the first frame of
    each --data folder's val scans, --turns SO(3) turns each; the readings are cached
    beside --out."""
    import json

    from .eval import load_cases
    from .frames import collect, fit_plausibility
    from .io import atomic_write

    if len(args.data) != 1 or not (Path(args.data[0]) / "manifest.json").exists():
        print("scanrig: error: train search takes one --data folder from scanrig synth", file=sys.stderr)
        return EXIT_USAGE
    folder = args.data[0]
    cases = load_cases(folder, rotate_mode="so3", damage="scan", repeats=args.turns[0], seed=args.seed, split="val")
    records = collect(cases, Path(args.out + ".cases") / Path(folder).resolve().name, progress=not args.quiet)
    if not records:
        print(f"scanrig: error: {folder}: no val scan to fit on", file=sys.stderr)
        return EXIT_USAGE
    model = fit_plausibility(records, meta={"data": Path(folder).name, "turns": args.turns[0], "seed": args.seed})
    with atomic_write(Path(args.out), "w") as f:
        json.dump(model.to_json(), f, indent=1)
    print(f"{args.out}: {model.meta['scans']} scans, PCK@5cm {model.meta['pck_first']:.4f} in the first frame, "
          f"{model.meta['pck_searched']:.4f} searched ({model.meta['readings_per_scan']:.2f} readings a scan), "
          f"sure at {model.sure}")
    return EXIT_OK


def _add_export(parser):
    from .export import BONE_NAMES, BVH_UNITS, REST_POSES

    parser.add_argument("--bone-names", default="scanrig", choices=BONE_NAMES,
                        help="the GLB's and BVH's bone names (default scanrig: the 21 names of the JSON)")
    parser.add_argument("--rest-pose", default="scan", choices=REST_POSES,
                        help="the GLB's and BVH's rest pose: the scan's own (default), or re-posed to a T- or A-pose")
    parser.add_argument("--keep-frame", action="store_true",
                        help="write the GLB in the input's own frame and units (default: metres, +Y up, facing +Z)")
    parser.add_argument("--bvh-units", default="cm", choices=tuple(BVH_UNITS), help="the .rig.bvh's units (default cm)")


def _add_limits(parser):
    """The per-scan limits (limits.ScanLimits) that batch and serve enforce."""
    default = ScanLimits()
    group = parser.add_argument_group("per-scan limits (a scan over one fails with its reason)")
    group.add_argument("--max-file-mb", type=float, default=default.max_bytes / 2 ** 20, help="the scan's file (default %(default)g)")
    group.add_argument("--max-points", type=int, default=default.max_points, help="a point cloud's (default %(default)d)")
    group.add_argument("--max-faces", type=int, default=default.max_faces, help="a mesh's (default %(default)d)")
    group.add_argument("--max-seconds", type=float, default=default.max_seconds,
                       help="to rig one scan and write its files (default %(default)g)")
    group.add_argument("--max-memory-gb", type=float, default=default.max_memory / 2 ** 30,
                       help="memory of its own while rigging one scan (default %(default)g)")


def _limits(args) -> ScanLimits | None:
    """The limits asked for, or None after one error line for a bad one."""
    try:
        return ScanLimits(max_bytes=int(args.max_file_mb * 2 ** 20), max_points=args.max_points,
                          max_faces=args.max_faces, max_seconds=args.max_seconds,
                          max_memory=int(args.max_memory_gb * 2 ** 30))
    except ScanError as error:
        print(f"scanrig: error: {error}", file=sys.stderr)
        return None


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="scanrig", description="Rig raw 3D human scans automatically.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    rig = sub.add_parser("rig", help="find the 21 joints of scans and write the rig")
    rig.add_argument("inputs", nargs="+", metavar="INPUT", help="mesh or point cloud files")
    rig.add_argument("--out", help="output folder (default: beside each input)")
    rig.add_argument("--units", default="auto", choices=["auto", "m", "cm", "mm"])
    rig.add_argument("--up", default="auto", help="the up axis when known: auto, x, y, z, -x, -y, -z")
    rig.add_argument("--no-orient", action="store_true",
                     help="skip orientation: take the input's +Y as up and +Z as the front")
    rig.add_argument("--format", default="glb,json", help=f"outputs, comma-separated: {', '.join(RIG_FORMATS)}")
    rig.add_argument("--preview", action="store_true", help="also write <stem>.rig.png (front and side)")
    rig.add_argument("--skeleton", default="scanrig", help=SKELETON_HELP)
    _add_export(rig)
    rig.set_defaults(run=_rig)

    batch = sub.add_parser("batch", help="rig many scans on a Dask cluster, resumably")
    batch.add_argument("inputs", nargs="+", metavar="INPUT", help="scan files, folders (searched recursively) or globs")
    batch.add_argument("--out", required=True, help="output folder (a folder input's sub-folders are kept)")
    batch.add_argument("--scheduler", help="address of a running Dask scheduler (default: a local cluster)")
    batch.add_argument("--workers", type=int, default=2, help="local worker processes")
    batch.add_argument("--units", default="auto", choices=["auto", "m", "cm", "mm"])
    batch.add_argument("--up", default="auto", help="the up axis when known: auto, x, y, z, -x, -y, -z")
    batch.add_argument("--no-orient", action="store_true", help="as for rig")
    batch.add_argument("--format", default="glb,json", help=f"outputs, comma-separated: {', '.join(RIG_FORMATS)}")
    batch.add_argument("--preview", action="store_true", help="also write <name>.rig.png")
    batch.add_argument("--skeleton", default="scanrig", help=SKELETON_HELP)
    _add_export(batch)
    batch.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_limits(batch)
    batch.set_defaults(run=_batch)

    serve = sub.add_parser("serve", help="a web app: upload scans, inspect and correct the rig, download it")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--jobs", default="scanrig-jobs", help="folder for uploads and results (kept until deleted)")
    serve.add_argument("--workers", type=int, default=1, help="rigging processes (each holds the models)")
    serve.add_argument("--token", help="needed by every request (default: none on localhost, a random one beyond "
                                       "it); also from $SCANRIG_TOKEN")
    serve.add_argument("--keep-days", type=float, default=30,
                       help="remove jobs untouched for this long, at start-up and hourly (0: keep all)")
    serve.add_argument("--web-dir", help="a folder where `npm ci` ran with scanrig's web/package.json and "
                                         "package-lock.json (default: the three.js the package ships)")
    _add_limits(serve)
    serve.set_defaults(run=_serve)

    anim = sub.add_parser("animate", help="retarget a BVH motion onto a rigged GLB")
    anim.add_argument("rig", metavar="RIG.glb", help="a GLB from scanrig rig")
    anim.add_argument("motion", metavar="MOTION.bvh",
                      help="a BVH clip (CMU, MakeHuman, Mixamo or Unreal bone names)")
    anim.add_argument("-o", "--out", required=True, help="the animated GLB to write")
    anim.add_argument("--preview", action="store_true", help="also write OUT.png, a strip of poses")
    anim.set_defaults(run=_animate)

    ev = sub.add_parser("eval", help="rig a dataset and score it (DESIGN.md section 5)")
    ev.add_argument("--data", required=True, help="a scanrig synth folder or a realval-style folder")
    ev.add_argument("--rotate", default="so3", choices=["none", "yaw", "so3"])
    ev.add_argument("--damage", default="scan", choices=["none", "scan"])
    ev.add_argument("--repeats", type=int, default=1, help="differently turned copies of each scan")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--limit", type=int, help="at most this many cases")
    ev.add_argument("--report", help="write a Markdown report here (figures beside it)")
    ev.add_argument("--ablations", action="store_true",
                    help="also the paper's ablations and the template baseline, on the same clouds")
    ev.add_argument("--skeleton", default="scanrig",
                    help=SKELETON_HELP + "; or own: each realval subset (rocketbox_, makehuman_) in its convention "
                    "fitted on its other subjects, leave one subject out")
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(run=_eval)

    fitting = sub.add_parser("fit-skeleton", help="fit a skeleton convention from rigged meshes")
    fitting.add_argument("--data", required=True,
                         help="a realval-style folder: one folder per subject, rest.ply and rest_joints.json")
    fitting.add_argument("--out", required=True, help="the convention's .json (give it to --skeleton)")
    fitting.add_argument("--name", help="the convention's name (default: the file's stem)")
    fitting.add_argument("--subjects", default="*", help="a glob of the subjects' folder names")
    fitting.add_argument("--repeats", type=int, default=10, help="differently turned and damaged copies of each")
    fitting.add_argument("--rotate", default="so3", choices=["none", "yaw", "so3"])
    fitting.add_argument("--damage", default="scan", choices=["none", "scan"])
    fitting.add_argument("--seed", type=int, default=0)
    fitting.add_argument("--quiet", action="store_true")
    fitting.set_defaults(run=_fit_skeleton)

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
    synth.add_argument("--clips", help="pose from these clips only: comma-separated names of the motions folder's BVH files, without .bvh")
    synth.add_argument("--mocap-share", type=float, help="share of poses from the clips (default 0.4; the rest are procedural)")
    synth.add_argument("--input-kinds", metavar="KIND:SHARE,...",
                       help="give these shares of the samples as other kinds of input than a mesh "
                            "(synth.damage.INPUT_KINDS: points, scanner_8, soup, ...); default none")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(run=_synth)

    train = sub.add_parser("train", help="train the models on a synthetic dataset")
    train.add_argument("model", choices=["orient", "segment", "refine", "frame", "skin", "confidence", "search"])
    train.add_argument("--data", required=True, nargs="+",
                       help="a dataset folder from scanrig synth (segment, orient, frame: several, trained on all, validated on the first; "
                            "confidence: several, its val split, or folders shaped like realval)")
    train.add_argument("--out", required=True, help="weights file (a checkpoint beside it resumes)")
    train.add_argument("--epochs-up", type=int, default=150)
    train.add_argument("--epochs-facing", type=int, default=180)
    train.add_argument("--epochs-refine", type=int, default=100, help="orient: up refinement epochs")
    train.add_argument("--epochs-flip", type=int, default=80, help="orient: half-turn check epochs")
    train.add_argument("--epochs", type=int,
                       help="segment (default 20), refine and skin (default 40), frame (default 600): epochs")
    train.add_argument("--turns", type=int, nargs="+", default=[1],
                       help="frame: each train scan through the pipeline this many times, randomly turned after the first; "
                            "confidence: SO(3) turns per scan, one for all --data folders or one for each; "
                            "search: SO(3) turns per val scan")
    train.add_argument("--posed-turns", type=int, default=0,
                       help="confidence: also each mesh of a folder shaped like realval in this many of the data "
                            "engine's poses (SO(3) turns, scan damage)")
    train.add_argument("--posed-kinds", metavar="KIND,...",
                       help="confidence: each posed mesh given as each of these kinds of input "
                            "(synth.damage.INPUT_KINDS: mesh, holes, noise, soup, ...) instead of scan damage")
    train.add_argument("--predicted", action="store_true",
                       help="skin: train on the pipeline's own sphere labels and joints, not the true ones")
    train.add_argument("--lr", type=float, help="peak learning rate, cosine decay (segment, refine: default 1e-3; "
                       "frame: 2e-3; orient: of the facing stage, default 5e-4)")
    train.add_argument("--init", help="orient, segment, refine: start from these weights (fine-tuning)")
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
