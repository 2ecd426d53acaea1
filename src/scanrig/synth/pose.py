"""Realistic poses: a library of named poses, a continuous space around them with
anatomical limits, and frames of motion-capture clips, all applied to an anny body.

A pose is a set of target directions, one per driven bone (from one of our joints to
the next), in the body frame (+X left, +Y up, +Z facing). `pose_body` turns each bone,
parents first, by the smallest rotation that points it at its target, and skins the
mesh with anny's weights (linear blend skinning). Directions, unlike joint angles,
mean the same thing on every phenotype and every mocap skeleton.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..geometry import orthogonal as _orthogonal
from ..geometry import rotate as _rotate
from ..geometry import rotation_between as _align
from ..geometry import unit as _unit
from ..skeleton import JOINT_INDEX, PARENTS
from .body import JOINT_BONES, RestBody

# the bones a pose drives: joint -> the joint its bone points at
DRIVEN = {
    "spine": "chest", "chest": "neck", "neck": "head",
    "l_clavicle": "l_shoulder", "l_shoulder": "l_elbow", "l_elbow": "l_hand",
    "r_clavicle": "r_shoulder", "r_shoulder": "r_elbow", "r_elbow": "r_hand",
    "l_hip": "l_knee", "l_knee": "l_ankle", "l_ankle": "l_toe",
    "r_hip": "r_knee", "r_knee": "r_ankle", "r_ankle": "r_toe",
}

X, Y, Z = np.eye(3)


@dataclasses.dataclass
class Pose:
    name: str
    directions: dict  # driven joint name -> (3,) unit vector, body frame


# ---------------------------------------------------------------- procedural poses

# parameters in degrees. Per arm: elevation from hanging (0) through T (90) to raised
# (180), azimuth forward of the side plane, elbow flexion. Per leg: hip flexion (thigh
# forward), abduction, knee flexion, foot angle to the shin. Trunk: forward lean,
# side bend; head pitch.
LIMITS = {
    "elev": (8, 180), "azim": (-40, 100), "elbow": (0, 145),
    "flex": (-30, 130), "abd": (-8, 45), "knee": (0, 150), "foot": (70, 130),
    "lean": (-20, 45), "side": (-20, 20), "pitch": (-30, 40),
}

_A = dict(elev=45, azim=10, elbow=10)
_LEG = dict(flex=0, abd=5, knee=3, foot=100)
NAMED_POSES = {
    "a_pose": dict(l_arm=_A, r_arm=_A, l_leg=_LEG, r_leg=_LEG),
    "t_pose": dict(l_arm=dict(elev=90, azim=0, elbow=0), r_arm=dict(elev=90, azim=0, elbow=0),
                   l_leg=_LEG, r_leg=_LEG),
    "bent_knees": dict(l_arm=dict(elev=30, azim=25, elbow=35), r_arm=dict(elev=30, azim=25, elbow=35),
                       l_leg=dict(flex=40, abd=8, knee=75, foot=110), r_leg=dict(flex=40, abd=8, knee=75, foot=110),
                       trunk=dict(lean=25)),
    "arms_raised": dict(l_arm=dict(elev=165, azim=10, elbow=10), r_arm=dict(elev=165, azim=10, elbow=10),
                        l_leg=_LEG, r_leg=_LEG),
    "left_arm_forward": dict(l_arm=dict(elev=90, azim=90, elbow=5), r_arm=_A, l_leg=_LEG, r_leg=_LEG),
    "right_arm_forward": dict(l_arm=_A, r_arm=dict(elev=90, azim=90, elbow=5), l_leg=_LEG, r_leg=_LEG),
    "walking": dict(l_arm=dict(elev=20, azim=-35, elbow=15), r_arm=dict(elev=25, azim=60, elbow=35),
                    l_leg=dict(flex=25, abd=3, knee=10, foot=95), r_leg=dict(flex=-15, abd=3, knee=35, foot=115)),
    "sitting": dict(l_arm=dict(elev=30, azim=50, elbow=60), r_arm=dict(elev=30, azim=50, elbow=60),
                    l_leg=dict(flex=90, abd=8, knee=90, foot=100), r_leg=dict(flex=90, abd=8, knee=90, foot=100),
                    trunk=dict(lean=5)),
    "crouching": dict(l_arm=dict(elev=45, azim=70, elbow=40), r_arm=dict(elev=45, azim=70, elbow=40),
                      l_leg=dict(flex=110, abd=15, knee=135, foot=85), r_leg=dict(flex=110, abd=15, knee=135, foot=85),
                      trunk=dict(lean=35)),
    "reaching": dict(l_arm=dict(elev=130, azim=60, elbow=5), r_arm=_A, l_leg=_LEG,
                     r_leg=dict(flex=10, abd=5, knee=10, foot=100), trunk=dict(lean=15, side=-8)),
}


def sample_procedural_pose(rng: np.random.Generator) -> Pose:
    """A named pose, possibly blended with a second one, plus noise, within the limits.

    Left and right are swapped half of the time (mirror), so asymmetric poses come
    in both sides.
    """
    names = sorted(NAMED_POSES)
    first = names[rng.integers(len(names))]
    params = _flatten(NAMED_POSES[first])
    name = first
    if rng.random() < 0.4:  # the continuous space between named poses
        second = names[rng.integers(len(names))]
        t = rng.uniform(0.2, 0.8)
        other = _flatten(NAMED_POSES[second])
        params = {k: (1 - t) * params.get(k, 0.0) + t * other.get(k, 0.0) for k in params | other}
        name = f"{first}+{second}"
    noisy = {}
    for key, value in params.items():
        kind = key.split(".")[-1]
        spread = {"elev": 12, "azim": 15, "elbow": 15, "flex": 10, "abd": 5, "knee": 12,
                  "foot": 8, "lean": 6, "side": 4, "pitch": 8}[kind]
        lo, hi = LIMITS[kind]
        noisy[key] = float(np.clip(value + rng.normal(0, spread), lo, hi))
    if rng.random() < 0.5:
        noisy = {_swap_side(k): v for k, v in noisy.items()}
    return Pose(name=name, directions=_directions(noisy))


def _flatten(spec):
    out = {"trunk.lean": 0.0, "trunk.side": 0.0, "head.pitch": 0.0}
    for part, values in spec.items():
        for key, value in values.items():
            out[f"{part}.{key}"] = float(value)
    return out


def _swap_side(key):
    return key.replace("l_", "#").replace("r_", "l_").replace("#", "r_")


def _directions(p):
    """Target bone directions from pose parameters (degrees)."""
    rad = {k: np.radians(v) for k, v in p.items()}
    out = {}
    lean, side = rad.get("trunk.lean", 0.0), rad.get("trunk.side", 0.0)
    trunk = _rotate(_rotate(Y, X, lean), Z, side)
    out["spine"] = trunk
    out["chest"] = trunk
    out["neck"] = _rotate(trunk, X, rad.get("head.pitch", 0.0))
    for s, prefix in ((1.0, "l_"), (-1.0, "r_")):
        elev, azim = rad[f"{prefix}arm.elev"], rad[f"{prefix}arm.azim"]
        lateral = s * np.cos(azim) * X + np.sin(azim) * Z
        upper = np.sin(elev) * lateral - np.cos(elev) * Y
        # the forearm flexes towards the front of the upper arm (behind the head when raised)
        front = Z * (1 - 2 * np.clip(upper @ Y, 0, 1)) + Y * (upper @ Z)
        front = _orthogonal(front, upper, fallback=Y)
        elbow = rad[f"{prefix}arm.elbow"]
        out[f"{prefix}shoulder"] = upper
        out[f"{prefix}elbow"] = np.cos(elbow) * upper + np.sin(elbow) * front
        # the clavicles lift with arms raised above the shoulder
        out[f"{prefix}clavicle"] = _rotate(s * X, Z, s * 0.3 * max(0.0, elev - np.pi / 2))
        flex, abd = rad[f"{prefix}leg.flex"], rad[f"{prefix}leg.abd"]
        thigh = _unit(np.array([s * np.sin(abd), -np.cos(flex) * np.cos(abd), np.sin(flex) * np.cos(abd)]))
        shin = _rotate(thigh, X, rad[f"{prefix}leg.knee"])  # knees bend backwards only
        out[f"{prefix}hip"] = thigh
        out[f"{prefix}knee"] = shin
        out[f"{prefix}ankle"] = _rotate(shin, X, -rad[f"{prefix}leg.foot"])
    return out


# ---------------------------------------------------------------- motion capture

def bvh_poses(folder: Path) -> list:
    """Every frame source in a folder of BVH files: a list of (clip name, (f, 21, 3) joints)."""
    from ..bvh import read_bvh_joints

    clips = []
    for path in sorted(Path(folder).glob("*.bvh")):
        try:
            clips.append((path.stem, read_bvh_joints(path)))
        except ValueError:
            continue  # a skeleton we cannot map: skip the clip
    return clips


def mocap_pose(name: str, joints: np.ndarray, rng: np.random.Generator) -> Pose:
    """The pose of one mocap frame (21, 3): its bone directions in its own pelvis frame,
    each turned by a few degrees of noise."""
    left = joints[JOINT_INDEX["l_hip"]] - joints[JOINT_INDEX["r_hip"]]
    up = _orthogonal(joints[JOINT_INDEX["neck"]] - joints[JOINT_INDEX["hips"]], _unit(left), fallback=Y)
    left = _unit(left)
    frame = np.stack([left, up, np.cross(left, up)])  # rows: the body frame's axes
    out = {}
    for joint, child in DRIVEN.items():
        direction = frame @ (joints[JOINT_INDEX[child]] - joints[JOINT_INDEX[joint]])
        axis = _unit(rng.normal(size=3))
        out[joint] = _rotate(_unit(direction), axis, np.radians(rng.normal(0, 4)))
    return Pose(name=f"mocap:{name}", directions=out)


# ---------------------------------------------------------------- posing and skinning

def pose_body(body: RestBody, pose: Pose):
    """Pose a rest body.

    Returns vertices (v, 3) float, bone_heads (b, 3) float (every anny bone, posed) and
    rotations (b, 3, 3) float (each bone's world rotation).
    """
    names = body.bone_names
    driven = {names.index(JOINT_BONES[j]): names.index(JOINT_BONES[c]) for j, c in DRIVEN.items()}
    target = {names.index(JOINT_BONES[j]): d for j, d in pose.directions.items()}
    posed, rotation = _turn_bones(body.bone_heads, body.bone_parents, driven, target)
    vertices = blend_skin(body.vertices, body.weight_index, body.weight_value, body.bone_heads, posed, rotation)
    return vertices, posed, rotation


def pose_joints(joints: np.ndarray, pose: Pose):
    """The 21-joint skeleton (21, 3) in a pose: its posed joints (21, 3) and each
    joint's world rotation (21, 3, 3), as pose_body turns an anny body's bones (for a
    mesh skinned to these joints: blend_skin)."""
    driven = {JOINT_INDEX[j]: JOINT_INDEX[c] for j, c in DRIVEN.items()}
    target = {JOINT_INDEX[j]: d for j, d in pose.directions.items()}
    return _turn_bones(joints, PARENTS, driven, target)


def _turn_bones(heads, parents, driven, target):
    """Each bone, parents first, turned from where its parent put it by the smallest
    rotation that points it (heads[b] -> heads[driven[b]]) at target[b]: the posed
    heads and the bones' world rotations."""
    rotation = np.tile(np.eye(3), (len(heads), 1, 1))
    posed = np.array(heads, dtype=float)
    for b, p in enumerate(parents):  # parents before children
        if p < 0:
            continue
        rotation[b] = rotation[p]
        posed[b] = posed[p] + rotation[p] @ (heads[b] - heads[p])
        if b in target:
            current = rotation[p] @ (heads[driven[b]] - heads[b])
            rotation[b] = _align(current, target[b]) @ rotation[p]
    return posed, rotation


def blend_skin(vertices, index, weight, heads, posed, rotation) -> np.ndarray:
    """Linear blend skinning, v' = sum_b w_b (R_b (v - h_b) + h'_b): vertices (v, 3),
    their bones index (v, k) with weights (v, k), the bones' rest heads, posed heads and
    world rotations."""
    local = vertices[:, None, :] - heads[index]  # (v, k, 3)
    moved = np.einsum("vkij,vkj->vki", rotation[index], local) + posed[index]
    return np.einsum("vk,vki->vi", weight, moved) / weight.sum(axis=1, keepdims=True)


def limbs_collide(joints: np.ndarray) -> bool:
    """Whether a posed skeleton puts a limb through the body (a cheap skeleton test).

    Elbows, hands, knees and ankles must stay clear of the trunk's core, and the shins
    must not cross each other.
    """
    j = JOINT_INDEX
    hip_width = np.linalg.norm(joints[j["l_hip"]] - joints[j["r_hip"]])
    core = 0.45 * hip_width
    trunk = (joints[j["hips"]], joints[j["neck"]])
    for name in ("l_elbow", "l_hand", "r_elbow", "r_hand"):
        if _segment_distance(joints[j[name]], *trunk) < core:
            return True
    for name in ("l_knee", "l_ankle", "r_knee", "r_ankle"):
        if _segment_distance(joints[j[name]], joints[j["spine"]], joints[j["neck"]]) < core:
            return True
    shins = _segments_distance(joints[j["l_knee"]], joints[j["l_ankle"]],
                               joints[j["r_knee"]], joints[j["r_ankle"]])
    return shins < 0.35 * hip_width


# ---------------------------------------------------------------- skeleton distances

def _segment_distance(p, a, b):
    t = np.clip((p - a) @ (b - a) / max((b - a) @ (b - a), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t * (b - a)))


def _segments_distance(a0, a1, b0, b1, steps=8):
    ts = np.linspace(0, 1, steps)
    pa = a0 + ts[:, None] * (a1 - a0)
    return min(_segment_distance(p, b0, b1) for p in pa)
