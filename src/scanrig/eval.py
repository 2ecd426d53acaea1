"""Evaluation: rig every case of a dataset and score it with the metrics of DESIGN.md.

A dataset is either a `scanrig synth` folder (its test split) or a folder in the
format of ../shared/data/realval (one folder per subject, `<pose>.ply` and
`<pose>_joints.json` with `joints21`). Rotation, rescaling and damage are applied here,
seeded, so a run is reproducible from its arguments alone.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .geometry import random_rotation
from .io import ScanError, as_source
from .metrics import angle_deg, cd_j2j, hungarian_iou, joint_errors, precision_recall
from .skeleton import JOINT_NAMES, MIRROR
from .units import UNIT_SCALE

ROTATIONS = ("none", "yaw", "so3")
DAMAGES = ("none", "scan")


@dataclasses.dataclass
class Case:
    """One scan to rig, with its truth. Positions in the case's own units."""
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    units: str
    joints: np.ndarray      # (21, 3) true joints
    up: np.ndarray          # (3,) true up, unit
    facing: np.ndarray      # (3,) true facing, unit
    height_m: float
    rotation_deg: float     # how far the case is turned from upright, facing +Z
    normals: np.ndarray | None = None  # of a point cloud's points, if it has them

    @property
    def source(self):
        """What load_scan takes: (vertices, faces) for a mesh, the points (with their
        normals as columns 3..5) for a point cloud."""
        faces = self.faces if self.faces is not None and len(self.faces) else None
        return as_source(self.vertices, faces, self.normals)


def is_synthetic(folder) -> bool:
    return (Path(folder) / "manifest.json").exists()


def load_cases(folder, *, rotate_mode: str = "so3", damage: str = "scan", repeats: int = 1,
               seed: int = 0, limit: int | None = None, subjects: str = "*", split: str = "test",
               posed: bool = False, kinds: tuple | None = None):
    """Yield the cases of a dataset folder, each scan `repeats` times, differently turned.

    Synthetic samples are already damaged and placed (units mixed); `so3` turns each
    copy by a further uniform rotation (so the result is uniform), `yaw` about its true
    up, `none` keeps the placement. Realval meshes get the data engine's scan damage
    (`damage="scan"`), a rotation, a random translation and random units; `subjects`
    (a glob of their folders' names) picks some of them, each seeded as in the whole set.
    Of a synthetic dataset, `split` is the one taken (test, val). `posed`: each copy of
    a realval mesh is first put in a pose the data engine draws, skinned at its true
    joints (synth.sample.pose_mesh; other copies than the rest pose's, seeded apart).
    `kinds` (names of synth.damage.INPUT_KINDS): each copy of a realval mesh is given
    as each of these kinds of input instead of `damage`, as the robustness matrix
    gives them (benchmarks/robustness.py).
    """
    if rotate_mode not in ROTATIONS or damage not in DAMAGES:
        raise ValueError(f"rotate must be one of {ROTATIONS}, damage one of {DAMAGES}")
    if is_synthetic(folder):
        if posed or kinds:
            raise ValueError("a synthetic dataset's scans are posed and damaged already")
        found = _synthetic_cases(Path(folder), rotate_mode, damage, repeats, seed, split)
    else:
        found = _realval_cases(Path(folder), rotate_mode, damage, repeats, seed, subjects, posed, kinds)
    count = 0
    for case in found:
        if limit is not None and count >= limit:
            return
        count += 1
        yield case


def _turn(rng, mode, up):
    if mode == "so3":
        return random_rotation(rng)
    if mode == "yaw":
        from scipy.spatial.transform import Rotation
        return Rotation.from_rotvec(np.asarray(up, float) * rng.uniform(0, 2 * np.pi)).as_matrix()
    return np.eye(3)


def _synthetic_cases(folder, mode, damage, repeats, seed, split):
    from .synth.dataset import load_sample, split_of

    for path in sorted((folder / "samples").glob("*.npz")):
        index = int(path.stem)
        if split_of(index) != split:
            continue
        s = load_sample(path)
        for r in range(repeats):
            rng = np.random.default_rng([seed, index, r])
            turn = _turn(rng, mode, s["up"])
            placement = turn @ s["rotation"]
            yield Case(f"{index:06d}/{r}", s["vertices"].astype(np.float64) @ turn.T, s["faces"],
                       str(s["units"]), s["joints"].astype(np.float64) @ turn.T, turn @ s["up"],
                       turn @ s["facing"], float(s["height_m"]), _angle_of(placement),
                       None if "normals" not in s else s["normals"].astype(np.float64) @ turn.T)


def _angle_of(rotation) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))))


def _realval_cases(folder, mode, damage, repeats, seed, pattern="*", posed=False, kinds=None):
    import trimesh

    from .synth.damage import INPUT_KINDS, check_input_kinds, damage_scan, input_kind

    check_input_kinds(kinds or ())
    if posed:
        from .synth.sample import MOTIONS, _clips, pose_mesh, skin_at_joints
    subjects = sorted(p for p in folder.iterdir() if p.is_dir())
    for k, subject in enumerate(subjects):
        if not subject.match(pattern):
            continue
        for mesh_path in sorted(subject.glob("*.ply")):
            truth = subject / f"{mesh_path.stem}_joints.json"
            if not truth.exists():
                continue
            joints21 = json.loads(truth.read_text())["joints21"]
            rest_joints = np.array([joints21[n] for n in JOINT_NAMES], float)
            mesh = trimesh.load(mesh_path, process=False)
            rest, faces = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
            height = float(np.ptp(rest[:, 1]))
            skin = skin_at_joints(rest, faces, rest_joints) if posed else None
            for r in range(repeats):
                rng = np.random.default_rng([seed, k, r] + ([1] if posed else []))
                vertices, joints, name = rest, rest_joints, mesh_path.stem
                if posed:
                    vertices, joints, pose = pose_mesh(rest, rest_joints, skin, rng, _clips(str(MOTIONS)))
                    name = mesh_path.stem + "-" + "".join(c if c.isalnum() or c in "._" else "-" for c in pose)
                for kind in kinds or [None]:
                    v, f, normals, copy = vertices, faces, None, rng
                    if kind is not None:  # each kind seeded on its own, as the robustness matrix seeds them
                        copy = np.random.default_rng([seed, k, r, 2 + list(INPUT_KINDS).index(kind)])
                        v, f, normals = input_kind(kind, vertices, faces, joints, copy)
                    elif damage == "scan":
                        v, f, _, _ = damage_scan(vertices, faces, joints, copy)
                    turn = _turn(copy, mode, [0.0, 1.0, 0.0])
                    units = ("m", "cm", "mm")[copy.integers(3)]
                    shift = copy.uniform(-1.0, 1.0, 3)
                    scale = UNIT_SCALE[units]
                    yield Case(f"{subject.name}/{name}{'' if kind is None else '-' + kind}/{r}",
                               (v @ turn.T + shift) / scale, f, units, (joints @ turn.T + shift) / scale,
                               turn[:, 1], turn[:, 2], height, _angle_of(turn),
                               None if normals is None else normals @ turn.T)


def score(case: Case, rig) -> dict:
    """The metrics of one rigged case (metres, degrees)."""
    scale = UNIT_SCALE[case.units]
    pred, true = rig.joints * scale, case.joints * scale
    precision, recall = precision_recall(pred, true)
    errors = joint_errors(pred, true)
    # a left/right swap: the mirrored assignment of the limbs fits better than the direct one
    limbs = [i for i, n in enumerate(JOINT_NAMES) if n[:2] in ("l_", "r_")]
    swapped = joint_errors(pred[list(MIRROR)], true)[limbs].mean() < errors[limbs].mean()
    return {"name": case.name, "cd_j2j": cd_j2j(pred, true, case.height_m), "precision": precision,
            "recall": recall, "iou": hungarian_iou(pred, true), "pck": float(np.mean(errors <= 0.05)),
            "joint_errors_m": errors.tolist(), "lr_swap": bool(swapped),
            "up_deg": angle_deg(rig.up, case.up), "facing_deg": angle_deg(rig.facing, case.facing),
            "rotation_deg": case.rotation_deg, "timings_s": rig.timings, "units": case.units,
            "up_from": rig.up_from}


def variants(ablations: bool) -> dict:
    """The pipelines to compare: ours, and with `ablations` the paper's switches
    (Tables II, III), the paper's own extractor and the template baseline (Table I)."""
    from .joints import JointOptions
    from .pipeline import RigOptions

    out = {"scanrig": RigOptions(skin=False)}
    if ablations:
        out.update({
            "paper extractor (centroid of points)": RigOptions(joints=JointOptions(use_votes=False), skin=False),
            "no attention score": RigOptions(joints=JointOptions(use_attention=False), skin=False),
            "no SDF weight": RigOptions(joints=JointOptions(use_sdf=False), skin=False),
            "no score, no SDF": RigOptions(joints=JointOptions(use_attention=False, use_sdf=False), skin=False),
            "no DBSCAN": RigOptions(joints=JointOptions(use_dbscan=False), skin=False),
            "no facing refinement": RigOptions(refine_facing=False, skin=False),
            "no joint refinement": RigOptions(refine_joints=False, skin=False),
            "no frame search": RigOptions(frame_search=False, skin=False),
            "no skeleton frame": RigOptions(skeleton_frame=False, skin=False),
            "no limb ends": RigOptions(limb_ends=False, skin=False),
            "no floor or pole up": RigOptions(level_up=False, skin=False),
            "no orientation": RigOptions(orient=False, skin=False),
            "template baseline": RigOptions(method="template", skin=False),
        })
    return out


def evaluate(cases, pipelines=None, *, progress: bool = False, total: int | None = None) -> dict:
    """Rig every case with every pipeline (name -> RigOptions); the scan is loaded and
    its interior cloud built once per case. Returns name -> one record per case
    (`error` set when the case could not be rigged)."""
    from tqdm import tqdm

    from .interior import interior_cloud
    from .io import load_scan
    from .pipeline import check_cloud, rig_cloud

    pipelines = pipelines or variants(False)
    records = {name: [] for name in pipelines}
    for case in tqdm(cases, total=total, disable=not progress, desc="eval"):
        start = time.perf_counter()
        try:
            scan = load_scan(case.source, units=case.units)
            load_s = time.perf_counter() - start
            cloud = interior_cloud(scan)
            check_cloud(cloud)
            shared = {"load": load_s, "interior": time.perf_counter() - start - load_s}
        except ScanError as error:
            for name in pipelines:
                records[name].append({"name": case.name, "error": str(error)})
            continue
        for name, options in pipelines.items():
            begin = time.perf_counter()
            try:
                record = score(case, rig_cloud(scan, cloud, options, shared))
            except ScanError as error:
                record = {"name": case.name, "error": str(error)}
            record["wall_s"] = shared["load"] + shared["interior"] + time.perf_counter() - begin
            records[name].append(record)
    return records


def rig_each(cases, options, *, progress: bool = False, total: int | None = None):
    """Yield (case, rig or the ScanError's message) for each case, rigged as `rig()` does;
    the case and the rig come without their meshes (many fit in memory)."""
    from tqdm import tqdm

    from .interior import interior_cloud
    from .io import load_scan
    from .pipeline import check_cloud, rig_cloud

    light = {"scan": None, "centers": None, "radii": None, "labels": None, "probabilities": None,
             "weights": None, "original_weights": None}
    for case in tqdm(cases, total=total, disable=not progress, desc="rig"):
        start = time.perf_counter()
        try:
            scan = load_scan(case.source, units=case.units, cleaning=options.cleaning)
            loaded = time.perf_counter()
            cloud = interior_cloud(scan, options.interior)
            check_cloud(cloud)
            timings = {"load": loaded - start, "interior": time.perf_counter() - loaded}
            found = dataclasses.replace(rig_cloud(scan, cloud, options, timings), **light)
        except ScanError as error:
            found = str(error)
        yield dataclasses.replace(case, vertices=None, faces=None), found


def subject_of(case: Case) -> str:
    return case.name.split("/")[0]


def subset_of(case: Case) -> str:
    """A realval subject's source (its name up to the first `_`: rocketbox, makehuman)."""
    return _subset(case.name)


def _subset(name: str) -> str:
    return name.split("/")[0].split("_")[0]


def by_subset(records) -> dict:
    """Records by their realval subset (subset_of), in name order."""
    subsets = {}
    for record in records:
        subsets.setdefault(_subset(record["name"]), []).append(record)
    return dict(sorted(subsets.items()))


def fitting_examples(rigged) -> list:
    """(predicted, true) canonical joints of the rigged cases, for conventions.fit."""
    return [(rig.frame.to_canonical(rig.joints), rig.frame.to_canonical(case.joints))
            for case, rig in rigged if not isinstance(rig, str)]


def in_convention(case: Case, rig, convention) -> dict:
    """The score of a rig once its joints are moved into a convention."""
    joints = rig.frame.to_input(convention.apply(rig.frame.to_canonical(rig.joints)))
    return score(case, dataclasses.replace(rig, joints=joints, skeleton=convention.name))


def own_conventions(rigged, *, few: int = 5, draws: int = 5, seed: int = 0) -> dict:
    """Records of realval cases rigged with the default skeleton, scored as they are and
    in their subset's own convention fitted leave-one-subject-out: on every other subject
    of the subset, and on `few` of them, drawn `draws` times (seeded; each held scan is
    scored once per draw, so the row averages over the draws)."""
    from .conventions import fit

    rigged = list(rigged)
    names = ("scanrig", "own convention (leave one subject out)", f"own convention ({few} subjects, {draws} draws)")
    records = {name: [] for name in names}
    subjects = sorted({subject_of(case) for case, _ in rigged})
    for k, subject in enumerate(subjects):
        held = [(c, r) for c, r in rigged if subject_of(c) == subject]
        subset = subset_of(held[0][0])
        others = [(c, r) for c, r in rigged if subject_of(c) != subject and subset_of(c) == subset]
        if not others:
            raise ScanError(f"{subject}: no other subject of {subset!r} to fit its convention on")
        pool = sorted({subject_of(c) for c, _ in others})
        rng = np.random.default_rng([seed, k])
        chosen = [set(rng.choice(pool, min(few, len(pool)), replace=False)) for _ in range(draws)]
        fits = [(names[0], None), (names[1], fit(fitting_examples(others), subset))]
        fits += [(names[2], fit(fitting_examples([(c, r) for c, r in others if subject_of(c) in subjects_drawn]),
                                subset)) for subjects_drawn in chosen]
        for case, rig in held:
            for name, convention in fits:
                if isinstance(rig, str):
                    records[name].append({"name": case.name, "error": rig})
                else:
                    record = score(case, rig) if convention is None else in_convention(case, rig, convention)
                    records[name].append({**record, "wall_s": sum(rig.timings.values())})
    return records


def summarise(records) -> dict:
    """Means and shares over the rigged records, per-joint errors and PCK."""
    good = [r for r in records if "error" not in r]
    if not good:
        return {"n": len(records), "failed": len(records)}
    errors = np.array([r["joint_errors_m"] for r in good])
    facing = np.array([r["facing_deg"] for r in good])
    up = np.array([r["up_deg"] for r in good])
    # the up read from the body itself: the networks', or the floor its soles stand on
    body = np.array([r.get("up_from", "networks") in ("networks", "soles") for r in good])
    return {
        "n": len(records), "failed": len(records) - len(good),
        "cd_j2j_pct": float(np.mean([r["cd_j2j"] for r in good])),
        "precision_pct": 100 * float(np.mean([r["precision"] for r in good])),
        "recall_pct": 100 * float(np.mean([r["recall"] for r in good])),
        "iou_pct": 100 * float(np.mean([r["iou"] for r in good])),
        "pck5_pct": 100 * float(np.mean(errors <= 0.05)),
        "mean_error_cm": 100 * float(np.mean(errors)),
        "lr_swaps": int(sum(r["lr_swap"] for r in good)),
        "up_median_deg": float(np.median(up)), "up_p99_deg": float(np.percentile(up, 99)),
        # on the scans that had no floor or pole to give it
        "up_body_n": int(np.sum(body)),
        "up_soles_n": sum(r.get("up_from") == "soles" for r in good),
        "up_body_median_deg": float(np.median(up[body])) if body.any() else float("nan"),
        "up_body_p99_deg": float(np.percentile(up[body], 99)) if body.any() else float("nan"),
        "facing_median_deg": float(np.median(facing)),
        "facing_within_15_pct": 100 * float(np.mean(facing <= 15)),
        "facing_within_20_pct": 100 * float(np.mean(facing <= 20)),
        "per_joint_error_cm": {n: 100 * float(e) for n, e in zip(JOINT_NAMES, errors.mean(0))},
        "per_joint_pck_pct": {n: 100 * float(p) for n, p in zip(JOINT_NAMES, (errors <= 0.05).mean(0))},
        "wall_s_median": float(np.median([r["wall_s"] for r in good])),
    }
