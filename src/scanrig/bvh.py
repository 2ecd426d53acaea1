"""BVH motion files: parse the hierarchy and motion, run forward kinematics, and map
the common skeletons (MakeHuman, CMU MotionBuilder / 3ds Max / Daz) onto our 21 joints.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .skeleton import JOINT_NAMES

# our joint -> BVH joint name per skeleton (left side; right is mirrored by _right)
_LEFT_MAPS = {
    "makehuman": {"hips": "root", "spine": "spine03", "chest": "spine01", "neck": "neck01",
                  "head": "head", "l_clavicle": "clavicle.L", "l_shoulder": "upperarm01.L",
                  "l_elbow": "lowerarm01.L", "l_hand": "wrist.L", "l_hip": "upperleg01.L",
                  "l_knee": "lowerleg01.L", "l_ankle": "foot.L", "l_toe": "toe3-1.L"},
    "cmu_mb": {"hips": "Hips", "spine": "Spine", "chest": "Spine1", "neck": "Neck1", "head": "Head",
               "l_clavicle": "LeftShoulder", "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm",
               "l_hand": "LeftHand", "l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot",
               "l_toe": "LeftToeBase"},
    "cmu_max": {"hips": "Hips", "spine": "Chest", "chest": "Chest2", "neck": "Neck", "head": "Head",
                "l_clavicle": "LeftCollar", "l_shoulder": "LeftShoulder", "l_elbow": "LeftElbow",
                "l_hand": "LeftWrist", "l_hip": "LeftHip", "l_knee": "LeftKnee", "l_ankle": "LeftAnkle",
                "l_toe": "LeftToe"},
    "cmu_daz": {"hips": "hip", "spine": "abdomen", "chest": "chest", "neck": "neck", "head": "head",
                "l_clavicle": "lCollar", "l_shoulder": "lShldr", "l_elbow": "lForeArm",
                "l_hand": "lHand", "l_hip": "lThigh", "l_knee": "lShin", "l_ankle": "lFoot",
                "l_toe": "lFoot/end"},
    "mixamo": {"hips": "mixamorig:Hips", "spine": "mixamorig:Spine", "chest": "mixamorig:Spine2",
               "neck": "mixamorig:Neck", "head": "mixamorig:Head", "l_clavicle": "mixamorig:LeftShoulder",
               "l_shoulder": "mixamorig:LeftArm", "l_elbow": "mixamorig:LeftForeArm",
               "l_hand": "mixamorig:LeftHand", "l_hip": "mixamorig:LeftUpLeg", "l_knee": "mixamorig:LeftLeg",
               "l_ankle": "mixamorig:LeftFoot", "l_toe": "mixamorig:LeftToeBase"},
    "unreal": {"hips": "pelvis", "spine": "spine_01", "chest": "spine_03", "neck": "neck_01", "head": "head",
               "l_clavicle": "clavicle_l", "l_shoulder": "upperarm_l", "l_elbow": "lowerarm_l",
               "l_hand": "hand_l", "l_hip": "thigh_l", "l_knee": "calf_l", "l_ankle": "foot_l",
               "l_toe": "ball_l"},
}


def _right(name: str) -> str:
    for a, b in ((".L", ".R"), ("Left", "Right")):
        if a in name:
            return name.replace(a, b)
    if name.endswith("_l"):
        return name[:-2] + "_r"
    if name.startswith("l") and name[1:2].isupper():
        return "r" + name[1:]
    return name


JOINT_MAPS = {
    skeleton: {**left, **{"r_" + k[2:]: _right(v) for k, v in left.items() if k.startswith("l_")}}
    for skeleton, left in _LEFT_MAPS.items()
}


@dataclasses.dataclass
class Motion:
    """A parsed BVH file. End sites are joints named '<parent>/end' with no channels."""
    names: list
    parents: list
    offsets: np.ndarray        # (j, 3)
    channels: list             # per joint, list of channel names
    frames: np.ndarray         # (f, c) all channel values
    frame_time: float

    def world_positions(self) -> np.ndarray:
        """(f, j, 3) float: every joint's position in every frame."""
        return self.world_transforms()[1]

    def world_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """((f, j, 3, 3), (f, j, 3)) float: every joint's global rotation (identity in
        the rest pose) and position in every frame."""
        n_frames = len(self.frames)
        rotation = np.zeros((n_frames, len(self.names), 3, 3))
        position = np.zeros((n_frames, len(self.names), 3))
        column = 0
        for j, (parent, chans) in enumerate(zip(self.parents, self.channels)):
            values = self.frames[:, column:column + len(chans)]
            column += len(chans)
            local_t = np.tile(self.offsets[j], (n_frames, 1))
            local_r = np.tile(np.eye(3), (n_frames, 1, 1))
            for k, chan in enumerate(chans):
                axis = "XYZ".index(chan[0].upper())
                if chan.lower().endswith("position"):
                    local_t[:, axis] += values[:, k]
                else:  # rotations compose in the order the channels are listed
                    local_r = local_r @ _axis_rotation(axis, np.radians(values[:, k]))
            if parent < 0:
                rotation[:, j], position[:, j] = local_r, local_t
            else:
                rotation[:, j] = rotation[:, parent] @ local_r
                position[:, j] = position[:, parent] + np.einsum("fij,fj->fi", rotation[:, parent], local_t)
        return rotation, position


def _axis_rotation(axis, angles):
    c, s = np.cos(angles), np.sin(angles)
    out = np.tile(np.eye(3), (len(angles), 1, 1))
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    out[:, i, i], out[:, i, k], out[:, k, i], out[:, k, k] = c, -s, s, c
    return out


def read_bvh(path) -> Motion:
    """Parse a BVH file; raises ValueError with a short reason when it is not one."""
    tokens = Path(path).read_text(errors="replace").split()
    if not tokens or tokens[0] != "HIERARCHY":
        raise ValueError("not a BVH file (no HIERARCHY)")
    names, parents, offsets, channels = [], [], [], []
    stack = []
    i = 1
    try:
        while tokens[i] != "MOTION":
            token = tokens[i]
            if token in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parents.append(stack[-1] if stack else -1)
                channels.append([])
                offsets.append(np.zeros(3))
                i += 2
            elif token == "End":
                names.append(f"{names[stack[-1]]}/end")
                parents.append(stack[-1])
                channels.append([])
                offsets.append(np.zeros(3))
                i += 2
            elif token == "{":
                stack.append(len(names) - 1)
                i += 1
            elif token == "}":
                stack.pop()
                i += 1
            elif token == "OFFSET":
                offsets[-1] = np.array([float(t) for t in tokens[i + 1:i + 4]])
                i += 4
            elif token == "CHANNELS":
                count = int(tokens[i + 1])
                channels[-1] = tokens[i + 2:i + 2 + count]
                i += 2 + count
            else:
                raise ValueError(f"unexpected {token!r} in the hierarchy")
        n_frames = int(tokens[i + 2])
        frame_time = float(tokens[i + 5])
        values = np.array(tokens[i + 6:], dtype=np.float64)
    except (IndexError, ValueError) as error:
        raise ValueError(f"not a readable BVH file ({error})") from None
    width = sum(len(c) for c in channels)
    if width == 0 or len(values) < n_frames * width:
        raise ValueError("the BVH motion is shorter than its header says")
    return Motion(names, parents, np.array(offsets), channels,
                  values[: n_frames * width].reshape(n_frames, width), frame_time)


def skeleton_of(motion: Motion) -> str:
    """Which known skeleton a motion uses (the one that names all our joints)."""
    for skeleton, mapping in JOINT_MAPS.items():
        if all(name in motion.names for name in mapping.values()):
            return skeleton
    raise ValueError("unknown skeleton: its joint names match none of " + ", ".join(JOINT_MAPS))


def read_bvh_joints(path) -> np.ndarray:
    """(f, 21, 3) float: our 21 joints in every frame of a BVH file, in its own frame."""
    return read_bvh_transforms(path)[1]


def read_bvh_transforms(source) -> tuple[np.ndarray, np.ndarray]:
    """((f, 21, 3, 3), (f, 21, 3)) float: our 21 joints' global rotations (identity in
    the file's rest pose) and positions in every frame, in the file's own frame; source
    is a BVH file or a Motion read from one."""
    motion = source if isinstance(source, Motion) else read_bvh(source)
    mapping = JOINT_MAPS[skeleton_of(motion)]
    rotations, positions = motion.world_transforms()
    picks = [motion.names.index(mapping[n]) for n in JOINT_NAMES]
    return rotations[:, picks], positions[:, picks]
