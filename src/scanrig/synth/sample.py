"""One synthetic scan with its ground truth, from a seed and an index alone.

body (anny phenotype) -> pose (named, blended or mocap) -> damage (upright, metres)
-> placement (rotation, translation, units) -> ground truth: joints, up and facing,
skin weights, and the interior cloud with part labels and attention targets, so that
training never recomputes geometry.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ..geometry import random_rotation
from ..interior import interior_cloud
from ..io import as_source, load_scan
from ..skeleton import part_labels
from ..units import UNIT_SCALE
from .body import rest_body, rig_joints, sample_phenotype
from .damage import damage_scan, input_kind
from .pose import (Pose, blend_skin, bvh_poses, limbs_collide, mocap_pose, pose_body, pose_joints,
                   sample_procedural_pose)

# 2: spine and chest by rig_joints; 3: the loader keeps touching pieces, drops floors
# up to 8 % thick; 4: it keeps pieces as big as a hand that a hole cut loose nearby
GENERATOR_VERSION = "4"
MOTIONS = Path(__file__).resolve().parents[4] / "shared" / "data" / "motions"
DEFAULTS = {
    "yaw_only_share": 0.3,     # the rest get a uniform rotation on SO(3)
    "mocap_share": 0.4,        # poses from the motion clips, when there are any
    "units": {"m": 0.4, "cm": 0.3, "mm": 0.3},
    "attention_sigma_m": 0.05,  # attention = 1 / (1 + d / sigma), d to the nearest joint
    "n_spheres": 2200,
}


@functools.lru_cache(maxsize=4)
def _clips(folder: str):
    return bvh_poses(Path(folder)) if Path(folder).is_dir() else []


def draw_pose(rng: np.random.Generator, params: dict, clips) -> Pose:
    """A pose of the data engine's mix: a frame of one of the clips (bvh_poses) with
    probability params["mocap_share"], else a procedural one."""
    if clips and rng.random() < params["mocap_share"]:
        name, frames = clips[rng.integers(len(clips))]
        return mocap_pose(name, frames[rng.integers(len(frames))], rng)
    return sample_procedural_pose(rng)


def skin_at_joints(vertices, faces, joints):
    """A rigged mesh's skin at its true joints (metres, upright), from our skin stage, to
    pose it by (pose_mesh): each vertex's four joints (v, 4) and their weights (v, 4)."""
    from ..skin import skin_weights

    cloud = interior_cloud(load_scan((vertices, faces), units="m"))
    weights = skin_weights(vertices, faces, cloud.centers, cloud.radii, part_labels(cloud.centers, joints), joints)
    index = np.argsort(-weights, axis=1)[:, :4]
    return index, np.take_along_axis(weights, index, axis=1)


def pose_mesh(vertices, joints, skin, rng: np.random.Generator, clips, params: dict = DEFAULTS):
    """A rigged mesh (metres, upright) and its joints in a pose the data engine draws
    (draw_pose, redrawn while a limb goes through the body, as for its own bodies),
    skinned by skin (skin_at_joints), feet on y = 0; and the pose's name. Linear blend
    skinning pinches a deep bend as such skins do."""
    for _ in range(20):
        pose = draw_pose(rng, params, clips)
        moved_joints, rotation = pose_joints(joints, pose)
        if not limbs_collide(moved_joints):
            break
    moved = blend_skin(vertices, *skin, joints, moved_joints, rotation)
    ground = np.array([0.0, moved[:, 1].min(), 0.0])
    return moved - ground, moved_joints - ground, pose.name


def clean_body(rng: np.random.Generator, params: dict, motions=MOTIONS):
    """The undamaged posed body of a sample, upright, feet at y = 0 (the first draws
    of its generator): (rest body, posed vertices (v, 3), joints (21, 3), pose)."""
    body = rest_body(sample_phenotype(rng))
    clips = _clips(str(motions))
    if params.get("clips"):  # a dataset posed from some clips only (not a default: old manifests stay valid)
        clips = [clip for clip in clips if clip[0] in params["clips"]]
    for _ in range(20):  # resample the pose until no limb goes through the body
        pose = draw_pose(rng, params, clips)
        vertices, heads, _ = pose_body(body, pose)
        joints = body.joints(heads)
        if not limbs_collide(joints):
            break
    ground = vertices[:, 1].min()
    vertices[:, 1] -= ground
    joints[:, 1] -= ground
    return body, vertices, joints, pose


def make_sample(seed: int, index: int, params: dict | None = None, motions=MOTIONS) -> dict:
    """Every array of one sample; the same (seed, index, params) give the same sample."""
    params = {**DEFAULTS, **(params or {})}
    rng = np.random.default_rng([seed, index])
    body, vertices, joints, pose = clean_body(rng, params, motions)
    phenotype = body.phenotype
    weights = body.joint_weights()
    height = float(np.ptp(vertices[:, 1]))
    scan_v, scan_f, is_body, damage = damage_scan(vertices, body.faces, joints, rng)
    kind, scan_n = _draw_input_kind(rng, params.get("input_kinds")), None
    if kind != "mesh":  # the damaged scan as another kind of input: points keep the nearest vertex's is_body
        damaged = scan_v
        scan_v, scan_f, scan_n = input_kind(kind, scan_v, scan_f, joints, rng)
        is_body = is_body[cKDTree(damaged).query(scan_v, workers=1)[1]]
    joints = rig_joints(joints)  # after the damage, which places clothing by bone heads
    # ground truth weights follow the nearest skin point of the clean posed body
    _, nearest = cKDTree(vertices).query(scan_v, workers=1)
    scan_weights = weights[nearest]

    rotation, yaw_only = _placement_rotation(rng, params["yaw_only_share"])
    translation = rng.uniform(-1.5, 1.5, 3)
    names = sorted(params["units"])
    units = names[rng.choice(len(names), p=np.array([params["units"][n] for n in names]))]
    scale = UNIT_SCALE[units]
    placed_v = (scan_v @ rotation.T + translation) / scale
    placed_joints = (joints @ rotation.T + translation) / scale
    placed_n = None if scan_n is None else scan_n @ rotation.T

    scan = load_scan(as_source(placed_v, scan_f, placed_n), units=units)
    cloud = interior_cloud(scan, n_spheres=params["n_spheres"])
    joints_m = placed_joints * scale
    labels = part_labels(cloud.centers, joints_m)
    joint_distance = np.linalg.norm(cloud.centers[:, None] - joints_m[None], axis=2).min(axis=1)
    attention = 1.0 / (1.0 + joint_distance / params["attention_sigma_m"])
    skin_index, skin_weight = _top_weights(scan_weights, 4)
    meta = {"generator": GENERATOR_VERSION, "seed": seed, "index": index, "phenotype": phenotype,
            "pose": pose.name, "damage": damage, "input": kind, "yaw_only": yaw_only, "units": units}
    extra = {} if placed_n is None else {"normals": placed_n.astype(np.float32)}
    return {
        "vertices": placed_v.astype(np.float32),
        "faces": np.zeros((0, 3), np.int32) if scan_f is None else scan_f.astype(np.int32),  # none: points
        **extra,
        "is_body": is_body,
        "units": np.array(units),
        "joints": placed_joints.astype(np.float32),
        "up": (rotation @ [0.0, 1.0, 0.0]).astype(np.float32),
        "facing": (rotation @ [0.0, 0.0, 1.0]).astype(np.float32),
        "rotation": rotation.astype(np.float32),
        "translation_m": translation.astype(np.float32),
        "height_m": np.float32(height),
        "skin_index": skin_index.astype(np.uint8),
        "skin_weight": skin_weight.astype(np.float16),
        "interior_centers_m": cloud.centers.astype(np.float32),
        "interior_radii_m": cloud.radii.astype(np.float32),
        "labels": labels.astype(np.uint8),
        "attention": attention.astype(np.float32),
        "joint_distance_m": joint_distance.astype(np.float32),
        "meta": np.array(json.dumps(meta)),
    }


def _draw_input_kind(rng, shares):
    """The kind of input a sample is given as (INPUT_KINDS): 'mesh' unless `shares`
    (kind -> probability, the rest 'mesh') draws another. No draw without shares, so
    datasets made without them keep their samples."""
    if not shares:
        return "mesh"
    names = sorted(shares)
    p = np.array([shares[n] for n in names], float)
    pick = rng.choice(len(names) + 1, p=np.append(p, max(0.0, 1.0 - p.sum())))
    return names[pick] if pick < len(names) else "mesh"


def _placement_rotation(rng, yaw_only_share):
    """(3, 3) rotation of the body frame into the scan frame, and whether yaw only."""
    if rng.random() < yaw_only_share:
        yaw = rng.uniform(0, 2 * np.pi)
        return Rotation.from_rotvec([0.0, yaw, 0.0]).as_matrix(), True
    return random_rotation(rng), False


def _top_weights(weights, k):
    """The k largest weights per row, renormalised: index (n, k) and weight (n, k)."""
    index = np.argsort(-weights, axis=1)[:, :k]
    value = np.take_along_axis(weights, index, axis=1)
    return index, value / np.maximum(value.sum(axis=1, keepdims=True), 1e-12)


def dense_weights(sample) -> np.ndarray:
    """(v, 21) float32: a sample's skin weights, back from their top-4 storage."""
    index, value = sample["skin_index"].astype(np.int64), sample["skin_weight"].astype(np.float32)
    dense = np.zeros((len(index), 21), np.float32)
    np.put_along_axis(dense, index, value, axis=1)
    return dense
