"""Skeleton conventions on realval: each subset scored in its own convention, fitted
leave one subject out.

    python benchmarks/skeletons.py [--data ../shared/data/realval] [--repeats 10] [--seed 0]
                                   [--report docs/RESULTS.md] [--rigs data/skeletons.pkl]

Each realval mesh, `repeats` times under a seeded SO(3) turn with scan damage (as
`scanrig eval`), is rigged once with the default skeleton. For each subject, its
subset's convention (Rocketbox: 3ds Max Biped; MakeHuman) is fitted on the subset's
other subjects, and on 5 of them (5 draws), and its scans are scored in it
(`eval.own_conventions`, the same as `scanrig eval --skeleton own`). Prints per
subset: PCK@5cm, precision@5cm, CD-J2J, left/right swaps, refusals, and the joints'
PCK@5cm; --report puts the table in that Markdown file's conventions section. --rigs
keeps the rigs (without their meshes) in a file and reuses them when it exists: empty
it after any change to the pipeline.
"""
import argparse
import pickle
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
from scanrig.eval import by_subset, load_cases, own_conventions, rig_each, summarise, variants  # noqa: E402
from scanrig.report import CONVENTIONS, with_section  # noqa: E402
from scanrig.skeleton import JOINT_NAMES  # noqa: E402


def table(records: dict) -> str:
    rows = ["| subset | skeleton | scans | PCK@5cm | precision@5cm | CD-J2J % | L/R swaps | refused |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    joints = {}
    for name, found in records.items():
        for subset, part in by_subset(found).items():
            s = summarise(part)
            # a row over several fits scores each scan once per fit: count scans, not scores
            scans = {r["name"] for r in part}
            swapped = {r["name"] for r in part if r.get("lr_swap")}
            refused = {r["name"] for r in part if "error" in r}
            rows.append(f"| {subset} | {name} | {len(scans)} | {s['pck5_pct'] / 100:.3f} | "
                        f"{s['precision_pct'] / 100:.3f} | {s['cd_j2j_pct']:.2f} | {len(swapped)} | {len(refused)} |")
            joints[(subset, name)] = s["per_joint_pck_pct"]
    names = list(records)
    subsets = sorted({subset for subset, _ in joints})
    head = " | ".join(f"{subset} {name}" for subset in subsets for name in (names[0], names[1]))
    per_joint = [f"| joint | {head} |", "|---" + "|---:" * (2 * len(subsets)) + "|"]
    for joint in JOINT_NAMES:
        cells = " | ".join(f"{joints[(subset, name)][joint] / 100:.2f}" for subset in subsets
                           for name in (names[0], names[1]))
        per_joint.append(f"| {joint} | {cells} |")
    return "\n".join(rows) + "\n\nPCK@5cm per joint:\n\n" + "\n".join(per_joint)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", help="a Markdown file (docs/RESULTS.md) whose conventions section to write")
    parser.add_argument("--rigs", help="a file that keeps the rigs for another run (the same data, repeats, seed)")
    args = parser.parse_args()
    rigs = Path(args.rigs) if args.rigs else None
    if rigs and rigs.exists():
        rigged = pickle.loads(rigs.read_bytes())
    else:
        cases = load_cases(args.data, rotate_mode="so3", damage="scan", repeats=args.repeats, seed=args.seed)
        rigged = list(rig_each(cases, variants(False)["scanrig"], progress=True))
        if rigs:
            rigs.parent.mkdir(parents=True, exist_ok=True)
            rigs.write_bytes(pickle.dumps(rigged))
    records = own_conventions(rigged, seed=args.seed)
    text = table(records)
    print(text)
    if args.report:
        report = Path(args.report)
        body = (f"`python benchmarks/skeletons.py --repeats {args.repeats} --seed {args.seed}`: realval, each "
                f"mesh {args.repeats} times under a seeded SO(3) turn with scan damage, rigged once; each "
                "subject scored in its subset's convention fitted on the subset's other subjects (leave one "
                "subject out) and on 5 of them (drawn 5 times, each held scan scored under each draw); "
                "`scanrig eval --skeleton own` prints the same.\n\n" + text)
        report.write_text(with_section(report.read_text() if report.exists() else "", CONVENTIONS, body))


if __name__ == "__main__":
    main()
