"""Writing a rig to the files users take elsewhere (GLB, BVH, preview)."""
from __future__ import annotations

import dataclasses

BONE_NAMES = ("scanrig", "mixamo", "unreal")
BVH_UNITS = {"cm": 100.0, "m": 1.0}  # per metre
REST_POSES = ("scan", "t", "a")


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """How the GLB and BVH are written (DESIGN.md 3b). keep_frame: the GLB in the
    input's own frame and units instead of metres, +Y up, facing +Z; rest_pose: the
    scan's own pose, or the mesh re-posed to a T- or A-pose."""
    bvh_units: str = "cm"
    bone_names: str = "scanrig"
    keep_frame: bool = False
    rest_pose: str = "scan"

    def __post_init__(self):
        for name, value, allowed in (("bvh_units", self.bvh_units, tuple(BVH_UNITS)),
                                     ("bone_names", self.bone_names, BONE_NAMES),
                                     ("rest_pose", self.rest_pose, REST_POSES)):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, not {value!r}")
