"""Bodies from the `anny` model (MakeHuman-based, CC0 data in its wheel, runs offline).

We take from anny only the rest shape of a sampled phenotype, its bone heads and its
skinning weights (rig `game_engine`, topology `anny-noeyes-notongue`); posing is ours
(pose.py), so that poses are defined in one frame for every phenotype and clip.

Our body frame: +X the character's left, +Y up, +Z facing, metres.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import numpy as np

from ..skeleton import JOINT_INDEX, JOINT_NAMES, N_JOINTS

# each of our 21 joints is the head of one game_engine bone (DESIGN.md section 1),
# except spine and chest, which rig_joints() moves along the spine
JOINT_BONES = {
    "hips": "pelvis", "spine": "spine_01", "chest": "spine_03", "neck": "neck_01",
    "head": "head",
    "l_clavicle": "clavicle_l", "l_shoulder": "upperarm_l", "l_elbow": "lowerarm_l",
    "l_hand": "hand_l", "l_hip": "thigh_l", "l_knee": "calf_l", "l_ankle": "foot_l",
    "l_toe": "ball_l",
    "r_clavicle": "clavicle_r", "r_shoulder": "upperarm_r", "r_elbow": "lowerarm_r",
    "r_hand": "hand_r", "r_hip": "thigh_r", "r_knee": "calf_r", "r_ankle": "foot_r",
    "r_toe": "ball_r",
}

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")


def default_cache_dir() -> Path:
    return Path(os.environ.get("ANNY_CACHE_DIR", Path.home() / ".cache" / "anny"))


@functools.lru_cache(maxsize=1)
def _model():
    """The anny model, built once per process (its first build per machine takes ~1 min
    and writes ~1 GB under ANNY_CACHE_DIR; later ones take ~2 s)."""
    os.environ.setdefault("ANNY_CACHE_DIR", str(default_cache_dir()))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import anny
        import torch

        torch.set_num_threads(1)  # one sample per process; the processes are the parallelism
        # we skin ourselves (pose.py); "lbs" also keeps anny from starting NVIDIA warp
        model = anny.Anny(rig="game_engine", topology="anny-noeyes-notongue", skinning_method="lbs")
    return model


@dataclasses.dataclass
class RestBody:
    """A body in its rest pose, in our body frame.

    vertices : (v, 3) float64, metres
    faces : (f, 3) int64
    bone_heads : (b, 3) float64, every anny bone's head
    bone_parents : (b,) int, -1 for the root
    bone_names : tuple of b str
    weight_index : (v, k) int, weight_value : (v, k) float: anny's sparse skin weights
    phenotype : dict name -> value in [0, 1]
    """
    vertices: np.ndarray
    faces: np.ndarray
    bone_heads: np.ndarray
    bone_parents: np.ndarray
    bone_names: tuple
    weight_index: np.ndarray
    weight_value: np.ndarray
    phenotype: dict

    def joints(self, bone_positions=None) -> np.ndarray:  # bone heads; see rig_joints
        """(21, 3) float: our joints, from the rest heads or from posed bone heads."""
        heads = self.bone_heads if bone_positions is None else bone_positions
        return heads[[self.bone_names.index(JOINT_BONES[n]) for n in JOINT_NAMES]]

    def joint_weights(self) -> np.ndarray:
        """(v, 21) float: the skin weights merged onto our 21 bones (rows sum to 1)."""
        to_joint = bone_to_joint(self.bone_names, self.bone_parents)
        dense = np.zeros((len(self.vertices), N_JOINTS))
        rows = np.repeat(np.arange(len(self.vertices)), self.weight_index.shape[1])
        np.add.at(dense, (rows, to_joint[self.weight_index.ravel()]), self.weight_value.ravel())
        return dense / np.maximum(dense.sum(axis=1, keepdims=True), 1e-12)


def rig_joints(heads: np.ndarray) -> np.ndarray:
    """(21, 3): our joints from the 21 bone heads of JOINT_BONES, rest or posed.

    anny's game_engine spine has three bones, and its top one (spine_03) starts only
    41 % of the way from the pelvis to the neck. The top spine bone of the rigs our
    users bring (3ds Max Biped Spine2, Mixamo Spine2, Unreal's spine_03, MakeHuman's
    spine01) starts at 65 to 75 %, under the shoulder blades, and DESIGN.md's chest is
    that bone. So our chest is half way along spine_03 -> neck_01 (70 %) and our spine
    a fifth of the way along spine_01 -> spine_03 (19 %, against their 18 to 26 %).
    Both segments are rigid in our posing, so the points are exact on a posed body.
    """
    j = JOINT_INDEX
    out = heads.copy()
    out[j["chest"]] = 0.5 * (heads[j["chest"]] + heads[j["neck"]])
    out[j["spine"]] = 0.8 * heads[j["spine"]] + 0.2 * heads[j["chest"]]
    return out


def bone_to_joint(bone_names, bone_parents) -> np.ndarray:
    """(b,) int: the joint of ours that each anny bone's weights go to.

    A mapped bone goes to its joint; any other (Root, spine_02, fingers) to the joint of
    its nearest mapped ancestor (Root has none: it goes to the hips).
    """
    joint_of_bone = {bone: JOINT_NAMES.index(joint) for joint, bone in JOINT_BONES.items()}
    out = np.zeros(len(bone_names), np.int64)
    for b, name in enumerate(bone_names):
        a = b
        while a >= 0 and bone_names[a] not in joint_of_bone:
            a = bone_parents[a]
        out[b] = joint_of_bone[bone_names[a]] if a >= 0 else JOINT_NAMES.index("hips")
    return out


def sample_phenotype(rng: np.random.Generator) -> dict:
    """A phenotype from the whole space: gender, age (teen to elderly), weight, muscle,
    height, proportions; values in [0, 1] as anny takes them."""
    return {
        "gender": float(rng.uniform(0, 1)),
        # anny age 0.38 is a ~1.45 m teenager, 0.5 a young adult, 1 elderly
        "age": float(rng.uniform(0.38, 1.0)),
        "muscle": float(rng.beta(2, 2)),
        "weight": float(rng.beta(2, 2)),
        "height": float(rng.beta(2, 2)),
        "proportions": float(rng.beta(2, 2)),
    }


def rest_body(phenotype: dict) -> RestBody:
    """The rest-pose body of a phenotype, in our frame (Y up, facing +Z, feet at y = 0)."""
    import torch

    model = _model()
    with torch.no_grad():
        coefficients = model.get_phenotype_blendshape_coefficients(**phenotype)
        rest = model.get_rest_model(coefficients)
    vertices = _to_body_frame(rest["rest_vertices"][0].double().numpy())
    heads = _to_body_frame(rest["rest_bone_heads"][0].double().numpy())
    floor = vertices[:, 1].min()
    vertices[:, 1] -= floor
    heads[:, 1] -= floor
    return RestBody(
        vertices=vertices,
        faces=_faces(),
        bone_heads=heads,
        bone_parents=np.asarray(model.bone_parents, np.int64),
        bone_names=tuple(model.bone_labels),
        weight_index=model.vertex_bone_indices.numpy().astype(np.int64),
        weight_value=model.vertex_bone_weights.double().numpy(),
        phenotype=dict(phenotype),
    )


@functools.lru_cache(maxsize=1)
def _faces():
    return _model().get_triangular_faces().numpy().astype(np.int64)


def _to_body_frame(points):
    """anny is Z up and faces -Y; ours is Y up and faces +Z (left stays +X)."""
    return points[..., [0, 2, 1]] * np.array([1.0, 1.0, -1.0])
