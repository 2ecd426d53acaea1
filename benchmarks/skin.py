"""Skinning weights against the ground truth of a synthetic dataset, and the posing test.

    python benchmarks/skin.py --data DIR [--rotations 2] [--seed 0] [--rigs FOLDER]

--rigs keeps each rig's skin inputs in FOLDER (one .npz per scan, seed and turn) and skins
those where FOLDER holds them rather than rigging again: a change to the skin alone is
then measured in about a minute and a half rather than eight (the skin stage's time is
then the skin call's own; 1.2 GB for the 300 test and val scans at one turn each).
The rigs are of the pipeline that wrote them (sphere labels, the segmentation's
probabilities, joints): empty FOLDER after a change upstream of the skin; one written
before the rigs kept probabilities is refused.

Scans: the test and val splits, each under --rotations uniform SO(3) rotations. The
true weights (anny's, carried to the damaged scan by nearest skin point) are compared
on the scan's vertices: mean per-vertex L1 between weight vectors, and precision and
recall of the influencing joints (weight >= 0.05). Posing: every joint in turn rotated
45 degrees with its descendants (linear blend skinning). The part's own reach is how
far from its bones the true weights move the body: the largest distance from the
part's bones of a vertex that the true weights move by more than 1 cm. No vertex
farther than that reach + 2 cm may move by more than 1 cm (weights leaking onto
another limb or across the body), and none may be NaN. (The reach was first the
farthest vertex with at least half its true weight on the part; anny's own weights
failed that test: a blend fades out beyond it.)
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
import scanrig  # noqa: E402
from scanrig.geometry import random_rotation  # noqa: E402
from scanrig.skin import skin_weights  # noqa: E402
from scanrig.skeleton import PARENTS, bone_distances, bone_segments  # noqa: E402
from scanrig.synth.dataset import load_sample, split_of  # noqa: E402
from scanrig.synth.sample import dense_weights  # noqa: E402


def subtree(k):
    out, frontier = {k}, [k]
    while frontier:
        j = frontier.pop()
        for c, p in enumerate(PARENTS):
            if p == j and c not in out:
                out.add(c)
                frontier.append(c)
    return sorted(out)


def posing_violations(vertices, weights, truth, joints, scale) -> int:
    """Turn each joint 45 degrees with everything below it (LBS); count the vertices
    that move more than 1 cm although they lie farther from that part's bones than
    the part's own reach + 2 cm (see the module's docstring), or become NaN."""
    bad = 0
    _, first, last = bone_segments(joints)
    gap = bone_distances(vertices, joints)[0] * scale
    turn = Rotation.from_rotvec([0, 0, np.pi / 4]).as_matrix()
    for k in range(1, len(joints)):
        below = subtree(k)
        chord = np.linalg.norm((vertices - joints[k]) @ turn.T + joints[k] - vertices, axis=1) * scale
        step = weights[:, below].sum(1) * chord
        part = np.isin(first, below) | np.isin(last, below)  # its bones and the one into it
        near = gap[:, part].min(axis=1)
        moves = truth[:, below].sum(1) * chord > 0.01
        reach = near[moves].max() if moves.any() else 0.0
        bad += int(np.sum(~np.isfinite(step) | ((step > 0.01) & (near > reach + 0.02))))
    return bad


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", required=True)
    parser.add_argument("--rotations", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rigs", help="a folder to keep the rigs' skin inputs in and reuse them from")
    args = parser.parse_args()
    if args.rigs:
        Path(args.rigs).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    l1, tp, fp, fn, seconds, violations, n, failed = [], 0, 0, 0, [], 0, 0, 0
    pairs, worst = 0, []
    for path in sorted((Path(args.data) / "samples").glob("*.npz")):
        if split_of(int(path.stem)) not in ("test", "val"):
            continue
        s = truth = None  # loaded only to rig it
        for k in range(args.rotations):
            turn = random_rotation(rng)
            kept = Path(args.rigs) / f"{path.stem}_seed{args.seed}_{k}.npz" if args.rigs else None
            if kept is not None and kept.exists():
                with np.load(kept) as rig:
                    rig = dict(rig)
                if "probabilities" not in rig:
                    sys.exit(f"{kept}: a rig of an earlier benchmark (no probabilities): empty {args.rigs}")
                start = time.perf_counter()
                p = skin_weights(rig["canonical"], rig["faces"], rig["centers"], rig["radii"], rig["labels"],
                                 rig["canonical_joints"], probabilities=rig["probabilities"])
                seconds.append(time.perf_counter() - start)
            else:
                if s is None:
                    s = load_sample(path)
                    truth = dense_weights(s)
                vertices = s["vertices"].astype(np.float64) @ turn.T
                try:
                    result = scanrig.rig((vertices, s["faces"]), units=str(s["units"]))
                except scanrig.ScanError as error:
                    print(f"{path.stem}: {error}")
                    failed += 1
                    continue
                seconds.append(result.timings["skin"])
                # the cleaned scan's vertices: compare at each one's nearest input vertex
                _, nearest = cKDTree(vertices).query(result.scan.vertices)
                f = result.frame
                rig = dict(vertices=result.scan.vertices, faces=result.scan.faces, scale=result.scan.scale,
                           joints=result.joints, truth=truth[nearest], canonical=f.to_canonical(result.scan.vertices),
                           canonical_joints=f.to_canonical(result.joints), centers=result.centers,
                           radii=result.radii, labels=result.labels, probabilities=result.probabilities)
                if kept is not None:
                    np.savez(kept, **rig)
                p = result.weights
            t = rig["truth"]
            l1.append(np.abs(t - p).sum(1).mean())
            tp += int(((t >= 0.05) & (p >= 0.05)).sum())
            fp += int(((t < 0.05) & (p >= 0.05)).sum())
            fn += int(((t >= 0.05) & (p < 0.05)).sum())
            bad = posing_violations(rig["vertices"], p, t, rig["joints"], float(rig["scale"]))
            violations += bad
            pairs += 20 * len(t)
            worst.append((bad, path.stem))
            n += 1
    print(f"{n} scans: mean per-vertex L1 {np.mean(l1):.3f} (median over scans {np.median(l1):.3f}); "
          f"influence precision {100 * tp / (tp + fp):.1f} %, recall {100 * tp / (tp + fn):.1f} %; "
          f"skin stage median {np.median(seconds) * 1000:.0f} ms; posing: {violations} vertices moved "
          f"beyond their part's reach ({100 * violations / max(pairs, 1):.3f} % of vertex-joint turns; "
          f"{sum(b > 0 for b, _ in worst)} of {n} scans have any); "
          f"{failed} scans not rigged")
    print("most violations:", ", ".join(f"{stem} {b}" for b, stem in sorted(worst, reverse=True)[:8]))


if __name__ == "__main__":
    main()
