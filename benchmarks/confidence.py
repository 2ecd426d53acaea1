"""Gross errors and how well the joints' confidence tells them: realval under seeded SO(3)
turns with scan damage, as `scanrig eval` makes its cases.

    python benchmarks/confidence.py [--data ../shared/data/realval] [--repeats 10] [--seed 0]
                                    [--cache data/confidence]

Per case it keeps each joint's error and confidence (resumable: one file per case in
--cache, named by the code's git commit, so a re-run after a change starts afresh).
Prints the scans with a joint over 20 cm off (which joint, how far, its confidence),
PCK@5cm of the hands and elbows, and the calibration of the confidence as the
probability that a joint is within 5 cm: a reliability table (confidence bins: joints,
mean confidence, share within 5 cm), the expected calibration error, the share of
joints over 10 cm off that have confidence under 0.5, and the share of joints with
confidence 0.8 or more that are within 5 cm.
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
from scanrig.eval import load_cases, rig_each, score  # noqa: E402
from scanrig.pipeline import RigOptions  # noqa: E402
from scanrig.skeleton import JOINT_INDEX, JOINT_NAMES  # noqa: E402

BINS = np.array([0.0, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 1.0001])


def commit() -> str:
    out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "src"], capture_output=True, text=True)
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def collect(args, version) -> list[dict]:
    folder = Path(args.cache) / version
    folder.mkdir(parents=True, exist_ok=True)
    cases = list(load_cases(args.data, rotate_mode="so3", damage="scan", repeats=args.repeats, seed=args.seed))
    options = RigOptions(skin=False)
    todo = [c for c in cases if not (folder / (c.name.replace("/", "__") + ".json")).exists()]
    for case, found in rig_each(todo, options, progress=True, total=len(todo)):
        path = folder / (case.name.replace("/", "__") + ".json")
        if isinstance(found, str):
            record = {"name": case.name, "error": found}
        else:
            record = {**score(case, found), "confidence": [float(c) for c in found.confidence]}
        path.write_text(json.dumps(record))
    return [json.loads((folder / (c.name.replace("/", "__") + ".json")).read_text()) for c in cases]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", default=str(ROOT / "data" / "confidence"))
    args = parser.parse_args()
    start, version = time.perf_counter(), commit()
    records = collect(args, version)
    rigged = [r for r in records if "error" not in r]
    errors = np.array([r["joint_errors_m"] for r in rigged])
    confidence = np.array([r["confidence"] for r in rigged])
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}; "
          f"commit {version}")
    print(f"data: {args.data}, {len(records)} cases (SO(3), scan damage, {args.repeats} turns each, seed {args.seed}); "
          f"{len(records) - len(rigged)} refused")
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
    near, conf = (errors <= 0.05).reshape(-1), confidence.reshape(-1)
    print("\n| confidence | joints | mean confidence | within 5 cm |\n|---|---:|---:|---:|")
    ece = 0.0
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        inside = (conf >= lo) & (conf < hi)
        if inside.any():
            ece += inside.mean() * abs(conf[inside].mean() - near[inside].mean())
            print(f"| {lo:.2f}-{min(hi, 1):.2f} | {inside.sum()} | {conf[inside].mean():.3f} | {near[inside].mean():.3f} |")
    far = errors.reshape(-1) > 0.10
    sure = conf >= 0.8
    print(f"\nexpected calibration error: {ece:.3f}")
    print(f"joints over 10 cm off with confidence < 0.5: {np.mean(conf[far] < 0.5):.3f} ({far.sum()} joints)")
    print(f"joints with confidence >= 0.8 within 5 cm: {np.mean(near[sure]):.3f} ({sure.sum()} joints)")
    print(f"\n{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
