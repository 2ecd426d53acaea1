"""Regenerate docs/RESULTS.md and its figures from scratch: the paper's tables on our
data (I: ours vs. baselines, II/III: ablations, IV: per joint, V: runtime per stage).

    python benchmarks/paper_tables.py --data DIR [--repeats 10] [--realval-repeats 10]
                                      [--ablation-repeats 2] [--seed 0] [--out docs/RESULTS.md]

DIR is a `scanrig synth` dataset (its test split is used, each scan under --repeats
further uniform SO(3) rotations); ../shared/data/realval is used when present, each
mesh under --realval-repeats seeded SO(3) rotations with scan damage and random units.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from scanrig.eval import evaluate, load_cases, summarise, variants  # noqa: E402
from scanrig.report import (CONVENTIONS, POSED, ROBUSTNESS, figures, headline_table, per_joint_table,  # noqa: E402
                            section, stage_table, worst_gallery)

REALVAL = ROOT.parent / "shared" / "data" / "realval"


def run(data, repeats, seed, ablations):
    start = time.perf_counter()
    records = evaluate(load_cases(data, rotate_mode="so3", damage="scan", repeats=repeats, seed=seed),
                       variants(ablations) if ablations else None, progress=True)
    summaries = {name: summarise(r) for name, r in records.items()}
    return records, summaries, time.perf_counter() - start


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--realval-repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "docs" / "RESULTS.md"))
    parser.add_argument("--ablation-repeats", type=int, default=2,
                        help="repeats for the ablation tables (0: none); they rig each scan 11 ways")
    args = parser.parse_args()
    out = Path(args.out)
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    print(f"machine: {machine}; data {args.data}; seed {args.seed}")
    sets = [("synthetic", args.data, args.repeats)]
    if REALVAL.is_dir():
        sets.append(("realval", str(REALVAL), args.realval_repeats))
    text = ["# scanrig results", "",
            f"Produced by `python benchmarks/paper_tables.py --data {args.data} --repeats {args.repeats} "
            f"--realval-repeats {args.realval_repeats} --ablation-repeats {args.ablation_repeats} "
            f"--seed {args.seed}` on {machine}.",
            "Every scan is turned by a seeded uniform SO(3) rotation; synthetic scans come damaged from "
            "the data engine (holes, noise, clothing, floors, debris; units m/cm/mm), realval meshes get "
            "the same scan damage, random units and a random shift here. Metrics as DESIGN.md section 5.",
            "", "Published systems that could not be run here: the paper's own code and weights "
            "(not released), RigNet and Pinocchio-style fitting (need their trained weights or a "
            "hand-made template per character and a network download; nothing may be downloaded "
            "at run time).", ""]
    headline = {}
    for name, data, repeats in sets:
        records, summaries, seconds = run(data, repeats, args.seed, False)
        ours = summaries["scanrig"]
        headline[name] = {k: v for k, v in ours.items() if not k.startswith("per_joint")}
        print(f"{name}: {ours['n']} scans in {seconds:.0f} s")
        print(headline_table(summaries))
        images = figures(records["scanrig"], out.parent, f"results_{name}")
        images.append(worst_gallery(records["scanrig"], load_cases(data, repeats=repeats, seed=args.seed),
                                    out.parent / f"results_{name}_worst.png"))
        text += [f"## {name}: {ours['n']} scans ({repeats} rotations each), {seconds / 60:.1f} min", "",
                 headline_table(summaries), "",
                 f"scanrig's facing is within 15 / 20 deg of the truth on {ours['facing_within_15_pct']:.1f} / "
                 f"{ours['facing_within_20_pct']:.1f} % of the scans; its up error's 99th percentile is "
                 f"{ours['up_p99_deg']:.1f} deg. The up came from a floor or a scanner's pole that the loader "
                 f"dropped on {ours['n'] - ours['failed'] - ours['up_body_n']} of them; on the other "
                 f"{ours['up_body_n']}, from the body itself (the floor under its soles on "
                 f"{ours['up_soles_n']}, else the networks), its median is "
                 f"{ours['up_body_median_deg']:.2f} deg and its 99th percentile "
                 f"{ours['up_body_p99_deg']:.1f} deg.", "",
                 "### Table IV: per joint", "", per_joint_table(ours), "",
                 "### Table V: runtime per stage (seconds, this machine)", "", stage_table(records["scanrig"]),
                 "", *[f"![{i}]({i})" for i in images], ""]
        if args.ablation_repeats:
            _, ablations, seconds = run(data, args.ablation_repeats, args.seed, True)
            print(headline_table(ablations))
            n = ablations["scanrig"]["n"]
            text += [f"### Tables I-III on {name}: baselines and ablations ({n} scans, "
                     f"{args.ablation_repeats} rotations each, every row on the same clouds; "
                     f"{seconds / 60:.1f} min)", "", headline_table(ablations), ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    # the sections benchmarks/robustness.py and benchmarks/skeletons.py write
    old = out.read_text() if out.exists() else ""
    kept = "\n".join(section(old, heading) for heading in (ROBUSTNESS, POSED, CONVENTIONS) if section(old, heading))
    out.write_text("\n".join(text) + ("\n" + kept if kept else ""))
    (out.parent / "results.json").write_text(json.dumps(headline, indent=1))
    print(f"-> {out}")


if __name__ == "__main__":
    main()
