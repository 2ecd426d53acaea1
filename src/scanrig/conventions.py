"""Skeleton conventions: where another skeleton standard (3ds Max Biped, MakeHuman, ...)
puts the 21 joints, as a small map from the skeleton scanrig finds.

A convention is one offset per joint, written in that joint's own frame (along its
bone, and across it towards the body's front or left) and in units of the skeleton's
length, so it follows the bone when a limb is posed and scales with the body. It is
fitted from rigged examples, each a predicted skeleton and the standard's true joints
in the rig's canonical frame, as the mean offset over the examples and their mirror
images (a convention is left-right symmetric), the most extreme few left out. The
training skeleton is the default and maps to itself.

A convention is a JSON file (`scanrig fit-skeleton` writes one); the shipped ones live
in `skeletons/` beside this module and are asked for by name (`--skeleton biped`).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .io import ScanError
from .skeleton import JOINT_INDEX, JOINT_NAMES, N_JOINTS, mirror_joints

DEFAULT = "scanrig"
FORMAT = "scanrig.skeleton/1"
SHIPPED = Path(__file__).parent / "skeletons"

# each joint's bone: from the first joint to the second (the joint's child, or for an
# end joint the bone that leads to it)
_BONES = {
    "hips": ("hips", "spine"), "spine": ("spine", "chest"), "chest": ("chest", "neck"),
    "neck": ("neck", "head"), "head": ("neck", "head"),
}
for _side in "lr":
    _BONES.update({
        f"{_side}_clavicle": (f"{_side}_clavicle", f"{_side}_shoulder"),
        f"{_side}_shoulder": (f"{_side}_shoulder", f"{_side}_elbow"),
        f"{_side}_elbow": (f"{_side}_elbow", f"{_side}_hand"),
        f"{_side}_hand": (f"{_side}_elbow", f"{_side}_hand"),
        f"{_side}_hip": (f"{_side}_hip", f"{_side}_knee"),
        f"{_side}_knee": (f"{_side}_knee", f"{_side}_ankle"),
        f"{_side}_ankle": (f"{_side}_ankle", f"{_side}_toe"),
        f"{_side}_toe": (f"{_side}_ankle", f"{_side}_toe"),
    })
_BONE_FROM = np.array([JOINT_INDEX[_BONES[n][0]] for n in JOINT_NAMES])
_BONE_TO = np.array([JOINT_INDEX[_BONES[n][1]] for n in JOINT_NAMES])
# the body axis (canonical: 0 left, 1 up, 2 front) that fixes the turn of a joint's frame
# about its bone: the front for the arms (they hang along the left and down), the left
# elsewhere (the spine and legs run up and down, the feet forwards)
_ACROSS = np.array([2 if any(part in n for part in ("clavicle", "shoulder", "elbow", "hand")) else 0
                    for n in JOINT_NAMES])
_CHAINS = (("hips", "spine", "chest", "neck", "head"), ("hips", "l_hip", "l_knee", "l_ankle"),
           ("hips", "r_hip", "r_knee", "r_ankle"))


def skeleton_length(joints) -> float:
    """The head-to-ankle length along the bones (the spine chain and the mean leg), metres:
    a body's size that does not change with its pose.

    joints : (21, 3) float
    """
    def length(chain):
        points = joints[[JOINT_INDEX[n] for n in chain]]
        return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())

    return length(_CHAINS[0]) + 0.5 * (length(_CHAINS[1]) + length(_CHAINS[2]))


def joint_frames(joints) -> np.ndarray:
    """Each joint's frame: rows along its bone, across it (towards the body axis of
    _ACROSS, or up where the bone runs along that axis) and their cross product.

    joints : (21, 3) float, canonical (left, up, front)
    Returns (21, 3, 3) float, orthonormal rows.
    """
    along = joints[_BONE_TO] - joints[_BONE_FROM]
    along /= np.maximum(np.linalg.norm(along, axis=1, keepdims=True), 1e-9)
    across = np.eye(3)[_ACROSS]
    parallel = np.abs(np.einsum("ij,ij->i", along, across)) > 0.9
    across[parallel] = (0.0, 1.0, 0.0)
    across -= np.einsum("ij,ij->i", across, along)[:, None] * along
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    return np.stack([along, across, np.cross(along, across)], axis=1)


@dataclasses.dataclass(frozen=True)
class Convention:
    """A skeleton standard as offsets from scanrig's joints.

    name : the standard's name (written into rig.json as "skeleton")
    offsets : (21, 3) float, each joint's offset in its own frame (joint_frames), in
        skeleton lengths
    examples : how many rigged examples it was fitted on (0 for the default)
    """
    name: str
    offsets: np.ndarray
    examples: int = 0

    @property
    def is_default(self) -> bool:
        return not np.any(self.offsets)

    def apply(self, joints) -> np.ndarray:
        """(21, 3) canonical metres -> the same skeleton in this convention."""
        joints = np.asarray(joints, float)
        if self.is_default:
            return joints
        moves = np.einsum("jk,jkd->jd", self.offsets, joint_frames(joints))
        return joints + skeleton_length(joints) * moves

    def to_json(self) -> dict:
        return {"format": FORMAT, "name": self.name, "examples": self.examples,
                "offsets": {n: [round(float(x), 5) + 0.0 for x in o]  # + 0.0: no "-0.0" for a mirrored zero
                            for n, o in zip(JOINT_NAMES, self.offsets)}}

    def save(self, path) -> Path:
        from .io import atomic_write

        path = Path(path)
        data = self.to_json()
        joints = ",\n".join(f"  {json.dumps(n)}: {json.dumps(o)}" for n, o in data.pop("offsets").items())
        with atomic_write(path, "w") as f:  # one joint a line
            f.write(json.dumps(data, indent=1)[:-2] + ',\n "offsets": {\n' + joints + "\n }\n}\n")
        return path

    @classmethod
    def from_json(cls, data: dict, source: str = "") -> "Convention":
        where = f"{source}: " if source else ""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ScanError(f"{where}not a skeleton convention (no \"format\": \"{FORMAT}\")")
        offsets = data.get("offsets")
        if not isinstance(offsets, dict) or set(offsets) != set(JOINT_NAMES):
            raise ScanError(f"{where}a convention needs an offset for each of the {N_JOINTS} joints")
        values = np.array([offsets[n] for n in JOINT_NAMES], float)
        if values.shape != (N_JOINTS, 3) or not np.isfinite(values).all():
            raise ScanError(f"{where}each offset must be 3 finite numbers")
        return cls(str(data.get("name") or Path(source).stem), values, int(data.get("examples", 0)))


def default() -> Convention:
    return Convention(DEFAULT, np.zeros((N_JOINTS, 3)))


def shipped() -> list[str]:
    """The names `--skeleton` takes besides a JSON file's path."""
    return [DEFAULT] + sorted(p.stem for p in SHIPPED.glob("*.json"))


def resolve(skeleton) -> Convention:
    """A Convention from a Convention, a shipped name or a JSON file's path; ScanError
    with what is allowed otherwise."""
    if isinstance(skeleton, Convention):
        return skeleton
    if skeleton is None or skeleton == DEFAULT:
        return default()
    name = str(skeleton)
    path = SHIPPED / f"{name}.json" if (SHIPPED / f"{name}.json").is_file() else Path(name)
    if not path.is_file():
        raise ScanError(f"unknown skeleton {name!r}; use one of {', '.join(shipped())} or a convention's .json file")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise ScanError(f"{name}: cannot read the convention ({error})") from None
    return Convention.from_json(data, name)


def fit(examples, name: str, trim: float = 0.05) -> Convention:
    """The convention that moves predicted skeletons onto true ones.

    examples : iterable of (predicted, true), each (21, 3) float, canonical metres (the
        true joints in the frame the rig found)
    trim : the share of the offsets left out at each end, per joint and axis
    The mean offset per joint over the examples and their mirror images, trimmed: a
    mean carries over from a few subjects to others better than a median (the middle
    subject's offset) does, and the trim keeps one rig gone wrong (a left/right swap)
    from pulling it (docs/MODEL_CARD.md, "Skeleton conventions", has the sweep).
    """
    from scipy.stats import trim_mean  # slow to import, and only fitting needs it

    offsets = []
    for predicted, true in examples:
        for p, t in ((predicted, true), (mirror_joints(predicted), mirror_joints(true))):
            frames = joint_frames(p)
            offsets.append(np.einsum("jkd,jd->jk", frames, t - p) / skeleton_length(p))
    if not offsets:
        raise ScanError("no rigged examples to fit a convention on")
    return Convention(name, trim_mean(np.array(offsets), trim, axis=0), len(offsets) // 2)
