"""`<stem>.rig.bvh`: the skeleton in rest pose as a BVH file.

Upright axes (+Y up, facing +Z, the character's left +X), in centimetres (what BVH
tools assume) or metres, the hips at their height above the feet; one frame of zero
rotations; the joints named and posed as ExportOptions say. Leaf joints (head, hands,
toes) end in an End Site a short way past them.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..io import atomic_write
from ..skeleton import CHILDREN, JOINT_NAMES, PARENTS, bone_segments
from . import BVH_UNITS, ExportOptions


def bvh_text(joints_upright, leaf_ends, names=JOINT_NAMES) -> str:
    """BVH of a skeleton: joints (21, 3) in upright axes, leaf_ends {joint: (3,) end},
    the joints' names in skeleton order."""
    lines = ["HIERARCHY"]
    channel_count = 0

    def emit(k, depth):
        nonlocal channel_count
        pad = "  " * depth
        parent = PARENTS[k]
        offset = joints_upright[k] - (joints_upright[parent] if parent >= 0 else np.zeros(3))
        if parent < 0:
            lines.append(f"ROOT {names[k]}")
            channels = "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
            channel_count += 6
        else:
            lines.append(f"{pad}JOINT {names[k]}")
            channels = "CHANNELS 3 Zrotation Xrotation Yrotation"
            channel_count += 3
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}")
        lines.append(f"{pad}  {channels}")
        for c in CHILDREN[k]:
            emit(c, depth + 1)
        if not CHILDREN[k]:
            end = leaf_ends[k] - joints_upright[k]
            lines.extend([f"{pad}  End Site", f"{pad}  {{",
                          f"{pad}    OFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(0, 0)
    root = joints_upright[0]
    lines += ["MOTION", "Frames: 1", "Frame Time: 0.033333",
              " ".join(f"{x:.6f}" for x in [*root, *([0.0] * (channel_count - 3))])]
    return "\n".join(lines) + "\n"


def write_bvh(rig, path, options: ExportOptions = ExportOptions()) -> None:
    """The rig's skeleton as BVH in options.bvh_units ('cm' or 'm'), in options'
    rest pose, atomically (see the module docstring for the frame)."""
    from .glb import bone_name_list, export_pose

    upright = dataclasses.replace(options, keep_frame=False)
    pose = export_pose(rig, np.zeros((0, 3)), None, np.zeros((0, len(JOINT_NAMES))), upright)
    joints = pose.joints * BVH_UNITS[options.bvh_units]
    ends, first, last = bone_segments(joints)
    leaf_ends = {int(f): e[1] for e, f, l in zip(ends, first, last) if l < 0}
    with atomic_write(path, "w") as f:
        f.write(bvh_text(joints, leaf_ends, bone_name_list(options.bone_names)))
