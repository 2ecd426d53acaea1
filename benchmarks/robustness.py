"""The robustness matrix: every realval mesh, turned, as every kind of input users bring.

    python benchmarks/robustness.py [--data ../shared/data/realval] [--rotations 3] [--seed 0]
                                    [--kinds mesh,cracked,...] [--posed] [--out data/robustness]
                                    [--report docs/RESULTS.md]

Each mesh (metres, upright) becomes each input kind of the data engine
(`synth.damage.INPUT_KINDS`: clean, holes, noise, cracked seams, triangle soup,
decimated, subdivided, an inner layer, floor and debris, surface points without and
with normals, a virtual scanner of 8, 4 and 1 views), seeded per mesh, turn and kind;
then it is turned by a seeded uniform SO(3) rotation, put in random units and moved,
and rigged as `scanrig.rig` does (joints only: no skin). With --posed each mesh is
first put in a pose the data engine draws (`synth.sample.pose_mesh`: a frame of the
motion clips or a named, blended or noisy pose; one per mesh and turn, the same for
every kind), skinned by our skin stage at its true joints (`skin_at_joints`). Each case is appended to
OUT/cases.jsonl as it ends, so a stopped run goes on where it stopped. Prints one row
per kind: PCK@5cm, precision@5cm, CD-J2J, left/right swaps, scans with a joint over 20 cm
off, refusals (with the commonest reason), mean joint confidence and its expected
calibration error (confidence.calibration_error, over the kind's joints), the least coverage
(InteriorCloud.coverage) and the median time; OUT/matrix.md keeps it, and --report puts it in that Markdown
file's robustness section.
"""
import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
import scanrig  # noqa: E402
from scanrig.confidence import NEAR_M, calibration_error  # noqa: E402
from scanrig.eval import Case, score  # noqa: E402
from scanrig.geometry import random_rotation  # noqa: E402
from scanrig.pipeline import RigOptions, check_cloud, rig_cloud  # noqa: E402
from scanrig.report import POSED, ROBUSTNESS, with_section  # noqa: E402
from scanrig.skeleton import JOINT_NAMES  # noqa: E402
from scanrig.synth.damage import INPUT_KINDS, check_input_kinds, input_kind  # noqa: E402
from scanrig.synth.pose import bvh_poses  # noqa: E402
from scanrig.synth.sample import MOTIONS, pose_mesh, skin_at_joints  # noqa: E402
from scanrig.units import UNIT_SCALE  # noqa: E402


def subjects(folder: Path):
    """(name, vertices, faces, joints) of each realval mesh, metres, upright."""
    for subject in sorted(p for p in folder.iterdir() if p.is_dir()):
        truth = subject / "rest_joints.json"
        if not truth.exists():
            continue
        mesh = trimesh.load(subject / "rest.ply", process=False)
        joints21 = json.loads(truth.read_text())["joints21"]
        yield (subject.name, np.asarray(mesh.vertices, float), np.asarray(mesh.faces),
               np.array([joints21[n] for n in JOINT_NAMES], float))


def run_case(name, vertices, faces, joints, kind, rng):
    """One case's record: its scores, or the reason it was refused."""
    points, tris, normals = input_kind(kind, vertices, faces, joints, rng)
    turn = random_rotation(rng)
    units = ("m", "cm", "mm")[rng.integers(3)]
    shift = rng.uniform(-1.0, 1.0, 3)
    moved = (points @ turn.T + shift) / UNIT_SCALE[units]
    case = Case(name, moved, tris, units, (joints @ turn.T + shift) / UNIT_SCALE[units], turn[:, 1], turn[:, 2],
                float(np.ptp(vertices[:, 1])), 0.0, None if normals is None else normals @ turn.T)
    start, coverage = time.perf_counter(), None
    try:  # scanrig.rig's steps, to keep the cloud's coverage
        scan = scanrig.load_scan(case.source)
        cloud = scanrig.interior_cloud(scan)
        coverage = cloud.coverage
        check_cloud(cloud)
        rig = rig_cloud(scan, cloud, RigOptions(skin=False))
    except scanrig.ScanError as error:
        return {"refused": str(error), "coverage": coverage, "seconds": time.perf_counter() - start}
    seconds = time.perf_counter() - start
    scores = score(case, rig)
    return {"pck": scores["pck"], "precision": scores["precision"], "cd_j2j": scores["cd_j2j"],
            "lr_swap": scores["lr_swap"], "up_deg": scores["up_deg"], "up_from": rig.up_from,
            "facing_deg": scores["facing_deg"],
            "worst_joint_m": max(scores["joint_errors_m"]), "confidence": float(np.mean(rig.confidence)),
            "joint_errors_m": scores["joint_errors_m"], "joint_confidence": [round(float(c), 4) for c in rig.confidence],
            "coverage": coverage, "seconds": seconds, "inputs": len(points), "faces": 0 if tris is None else len(tris)}


def summarise(records, kinds):
    """Markdown table, one row per kind."""
    lines = ["| input | cases | PCK@5cm | precision@5cm | CD-J2J % | L/R swaps | a joint over 20 cm | refused "
             "| confidence | its ECE | coverage min | median s |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for kind in kinds:
        mine = [r for r in records if r["kind"] == kind]
        if not mine:
            continue
        rigged = [r for r in mine if "refused" not in r]
        refused = [r["refused"] for r in mine if "refused" in r]
        mean = (lambda key: np.mean([r[key] for r in rigged]) if rigged else float("nan"))
        # the commonest reason, without its figures in brackets
        reason = f" ({collections.Counter(r.split(' (')[0] for r in refused).most_common(1)[0][0]})" if refused else ""
        # the confidence's calibration error over the kind's joints (records since it was kept)
        kept = [r for r in rigged if "joint_confidence" in r]
        confidence = np.array([r["joint_confidence"] for r in kept])
        near = np.array([r["joint_errors_m"] for r in kept]) <= NEAR_M
        ece = f"{calibration_error(confidence, near):.3f}" if kept else ""
        lines.append(f"| {kind} | {len(mine)} | {mean('pck'):.3f} | {mean('precision'):.3f} | {mean('cd_j2j'):.2f} "
                     f"| {sum(r['lr_swap'] for r in rigged)} / {len(rigged)} "
                     f"| {sum(r.get('worst_joint_m', np.nan) > 0.2 for r in rigged)} / {len(rigged)} "
                     f"| {len(refused)} / {len(mine)}{reason} "
                     f"| {mean('confidence'):.2f} | {ece} | {min(r['coverage'] or 0 for r in mine):.3f} "
                     f"| {np.median([r['seconds'] for r in mine]):.2f} |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--rotations", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kinds", default=",".join(INPUT_KINDS))
    parser.add_argument("--posed", action="store_true", help="each mesh in a pose first (see above)")
    parser.add_argument("--out", default=str(ROOT / "data" / "robustness"))
    parser.add_argument("--report", help="a Markdown file (docs/RESULTS.md) whose robustness section to write")
    args = parser.parse_args()
    kinds = args.kinds.split(",")
    try:
        check_input_kinds(kinds)
    except ValueError as error:
        sys.exit(f"robustness: {error}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "cases.jsonl"
    records = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    records = [r for r in records if r["seed"] == args.seed and r.get("posed", False) == args.posed]
    done = {r["key"] for r in records}
    scanrig.pipeline.load_models()
    clips = bvh_poses(MOTIONS) if args.posed else []
    if args.posed and not clips:  # else every pose would be procedural, other than the data engine's mix
        parser.error(f"no motion clips in {MOTIONS}")
    with open(log, "a") as file:
        for s, (name, rest, faces, rest_joints) in enumerate(subjects(Path(args.data))):
            skin = None
            for turn in range(args.rotations):
                vertices, joints, pose = rest, rest_joints, None
                for kind in kinds:
                    key = f"{name}/{kind}/{turn}"
                    if key in done:
                        continue
                    if args.posed and pose is None:  # seeded per mesh and turn: the same pose for every kind
                        skin = skin or skin_at_joints(rest, faces, rest_joints)
                        vertices, joints, pose = pose_mesh(rest, rest_joints, skin,
                                                       np.random.default_rng([args.seed, s, turn, 1000]), clips)
                    rng = np.random.default_rng([args.seed, s, turn, list(INPUT_KINDS).index(kind)])
                    record = {"key": key, "kind": kind, "subject": name, "turn": turn, "seed": args.seed,
                              **({"posed": True, "pose": pose} if args.posed else {}),
                              **run_case(name, vertices, faces, joints, kind, rng)}
                    records.append(record)
                    file.write(json.dumps(record) + "\n")
                    file.flush()
                    status = record.get("refused") or f"pck {record['pck']:.2f}"
                    print(f"{key}: {status} ({record['seconds']:.1f} s)", flush=True)
    table = summarise(records, kinds)
    (out / "matrix.md").write_text(table + "\n")
    print(table)
    if args.report:
        report = Path(args.report)
        subjects_run = len({r["subject"] for r in records})
        posing = (" --posed", " in a pose drawn per mesh and turn (the data engine's mix),") if args.posed else ("", "")
        body = (f"`python benchmarks/robustness.py --rotations {args.rotations} --seed {args.seed}{posing[0]}`: "
                f"{subjects_run} realval meshes{posing[1]} x {args.rotations} seeded SO(3) turns x each input kind "
                "(`synth.damage.INPUT_KINDS`), random units and shift, joints only. Coverage: "
                "InteriorCloud.coverage, the least over the kind's cases (refused under "
                "pipeline.MIN_COVERAGE).\n\n" + table)
        heading = POSED if args.posed else ROBUSTNESS
        report.write_text(with_section(report.read_text() if report.exists() else "", heading, body))


if __name__ == "__main__":
    main()
