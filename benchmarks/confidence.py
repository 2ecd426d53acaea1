"""Gross errors and how well the joints' confidence tells them: realval under seeded SO(3)
turns with scan damage, as `scanrig eval` makes its cases.

    python benchmarks/confidence.py [--data ../shared/data/realval] [--repeats 10] [--seed 0]
                                    [--cache data/confidence] [--calibration FILE]
                                    [--fit-data SYNTH_DIR --fit-turns 2 --fit-posed-turns 3
                                     --fit-posed-kinds mesh,holes,noise,soup,truncated,points,scanner_4]
                                    (the posed defaults: the shipped calibration's own, from its meta)

Per case it keeps each joint's error and evidence (resumable: one file per case in
--cache, named by the code's git commit, so a re-run after a change starts afresh).
Prints the scans with a joint over 20 cm off (which joint, how far, its confidence),
PCK@5cm of the hands and elbows, and the calibration of the confidence as the
probability that a joint is within 5 cm, for the shipped calibration (or
--calibration's) and for the segmentation's attention alone (the evidence's first
feature). The shipped calibration was fitted on realval: with --fit-data, each
subject's confidence comes instead from a calibration fitted as the shipped one was
(`scanrig train confidence`: SYNTH_DIR's val split and realval, at rest and in
--fit-posed-turns of the data engine's poses per mesh, each as --fit-posed-kinds of
input) without that subject, so that the
figures are those of scans the fit never saw; the posed scans are scored so too. For
each: a reliability table (ten equal confidence bins: joints, mean confidence, share
within 5 cm), the expected calibration error over those bins, the share of joints over
10 cm off that have confidence under 0.5, and the share of joints with confidence 0.8 or
more that are within 5 cm.
Targets (the gross-errors issue): no joint over 20 cm on any scan, hands PCK@5cm >=
0.97, >= 80 % of joints over 10 cm below 0.5, >= 97 % of joints at 0.8 or more within
5 cm, ECE <= 0.05.
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from scanrig.confidence import (NEAR_M, SYNTHETIC_WEIGHT, Calibration, as_fitting_set,  # noqa: E402
                                calibration_error, fit_sets, fitting_set, rigged_evidence, shipped_calibration)
from scanrig.eval import load_cases  # noqa: E402
from scanrig.skeleton import JOINT_INDEX, JOINT_NAMES  # noqa: E402

BINS = 10


def commit() -> str:
    out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "src"], capture_output=True, text=True)
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def calibration_report(title, confidence, errors) -> None:
    near, conf = (errors <= NEAR_M).reshape(-1), confidence.reshape(-1)
    print(f"\n{title}\n\n| confidence | joints | mean confidence | within 5 cm |\n|---|---:|---:|---:|")
    which = np.minimum((conf * BINS).astype(int), BINS - 1)
    for b in range(BINS):
        inside = which == b
        if inside.any():
            print(f"| {b / BINS:.1f}-{(b + 1) / BINS:.1f} | {inside.sum()} | {conf[inside].mean():.3f} | "
                  f"{near[inside].mean():.3f} |")
    far, sure = errors.reshape(-1) > 0.10, conf >= 0.8
    print(f"\nexpected calibration error: {calibration_error(conf, near, BINS):.3f}")
    print(f"joints over 10 cm off with confidence < 0.5: {np.mean(conf[far] < 0.5):.3f} ({far.sum()} joints)")
    print(f"joints with confidence >= 0.8 within 5 cm: {np.mean(near[sure]):.3f} ({sure.sum()} joints)")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", default=str(ROOT / "data" / "confidence"))
    parser.add_argument("--calibration", help="a calibration file to score instead of the shipped one")
    parser.add_argument("--fit-data", help="a synthetic dataset: score calibrations fitted on its val split and "
                        "the other subjects of --data, leaving each subject out")
    parser.add_argument("--fit-turns", type=int, default=2, help="--fit-data's turns per scan")
    shipped = shipped_calibration().meta  # the defaults: the shipped calibration's recipe
    parser.add_argument("--fit-posed-turns", type=int, default=shipped["posed_turns"],
                        help="with --fit-data: each mesh of --data in this many of the data engine's poses too, "
                             "fitted on and scored leaving each subject out")
    parser.add_argument("--fit-posed-kinds", default=",".join(shipped["posed_kinds"]),
                        help="the posed meshes as these kinds of input (synth.damage.INPUT_KINDS); "
                             "'scan': with scan damage")
    args = parser.parse_args()
    start, version = time.perf_counter(), commit()
    cases = list(load_cases(args.data, rotate_mode="so3", damage="scan", repeats=args.repeats, seed=args.seed))
    got = rigged_evidence(cases, Path(args.cache) / version, progress=True)
    posed = None  # the realval meshes posed, with --fit-data
    rigged, errors, evidence = got["records"], got["errors"], got["evidence"]
    if args.fit_data:
        synthetic = fitting_set(args.fit_data, Path(args.cache) / version / "fit_data", turns=args.fit_turns,
                                seed=args.seed, progress=True)
        real = as_fitting_set(got, synthetic=False)
        sets = [synthetic, real]
        if args.fit_posed_turns:
            kinds = None if args.fit_posed_kinds == "scan" else tuple(args.fit_posed_kinds.split(","))
            posed_cases = load_cases(args.data, rotate_mode="so3", damage="scan", repeats=args.fit_posed_turns,
                                     seed=args.seed, posed=True, kinds=kinds)
            posed_got = rigged_evidence(posed_cases, Path(args.cache) / version / "posed", progress=True)
            posed = as_fitting_set(posed_got, synthetic=False)
            sets.append(posed)
            posed_confidence = np.zeros(posed_got["errors"].shape)
        confidence = np.zeros(errors.shape)
        for subject in sorted(set(real["subjects"])):
            held = real["subjects"] == subject
            calibration = fit_sets(sets, leave_out=subject)
            confidence[held] = calibration.probability(evidence[held])
            if posed is not None:
                held = posed["subjects"] == subject
                posed_confidence[held] = calibration.probability(posed["evidence"][held])
        title = (f"the confidence, fitted without the scan's subject ({args.fit_data} val x {args.fit_turns} "
                 f"at weight {SYNTHETIC_WEIGHT}, and the other subjects"
                 + (f", at rest and in {args.fit_posed_turns} poses each as {args.fit_posed_kinds})"
                    if posed is not None else ")"))
    else:
        calibration = (Calibration.from_json(json.loads(Path(args.calibration).read_text())) if args.calibration
                       else shipped_calibration())
        confidence = calibration.probability(evidence)
        title = f"the confidence ({args.calibration or 'shipped calibration'})"
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}; "
          f"commit {version}")
    print(f"data: {args.data}, {len(cases)} cases (SO(3), scan damage, {args.repeats} turns each, seed {args.seed}); "
          f"{len(cases) - len(rigged)} refused")
    print(f"CD-J2J {np.mean([r['cd_j2j'] for r in rigged]):.2f} %, precision@5cm "
          f"{100 * np.mean([r['precision'] for r in rigged]):.1f} %, PCK@5cm {100 * np.mean(errors <= 0.05):.1f} %, "
          f"L/R swaps {sum(r['lr_swap'] for r in rigged)}, facing median {np.median([r['facing_deg'] for r in rigged]):.1f} deg")
    gross = [(r["name"], JOINT_NAMES[k], e, c) for r, row, conf in zip(rigged, errors, confidence)
             for k, (e, c) in enumerate(zip(row, conf)) if e > 0.20]
    scans = sorted({g[0] for g in gross})
    print(f"\nscans with a joint over 20 cm off: {len(scans)} of {len(rigged)}")
    for name, joint, error, conf in gross:
        print(f"  {name}: {joint} {100 * error:.0f} cm, confidence {conf:.2f}")
    print("\n| joint | PCK@5cm |\n|---|---:|")
    for name in ("l_hand", "r_hand", "l_elbow", "r_elbow"):
        print(f"| {name} | {np.mean(errors[:, JOINT_INDEX[name]] <= 0.05):.3f} |")
    print(f"| all | {np.mean(errors <= 0.05):.3f} |")
    calibration_report(title, confidence, errors)
    if posed is not None:
        calibration_report(f"the same on the subjects in {args.fit_posed_turns} poses each ({len(posed['near'])} "
                           f"scans, PCK@5cm {np.mean(posed_got['errors'] <= NEAR_M):.3f})",
                           posed_confidence, posed_got["errors"])
    calibration_report("the segmentation's attention alone", evidence[..., 0], errors)
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
