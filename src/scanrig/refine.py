"""Joint refinement: a small point network moves each extracted joint by what the
spheres around it say.

The extractor's joints (joints.py) are centroids of votes: with the true orientation
they still miss by 2.7 cm at the median on the elbows and knees, and a fifth of those
miss by more than 5 cm (150 synthetic test scans). A second look at each joint's own
neighbourhood, with the whole first skeleton as context, fixes much of that, as the
cascades of pose estimation do.

Per joint k: the NEIGHBOURS spheres nearest to it, each with its position and vote
relative to the joint, its radius, attention and label probabilities (also summed into
"is k", "is k's parent", "is one of k's children", so the shared per-point layers know
which joint they look at); max pooling; then, with the joint's one-hot name and every
other joint's position relative to it, an MLP gives the joint's offset. The cloud's
mirror image goes through too and the two answers are averaged, as in segmentation.
Canonical frame, metres.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .skeleton import MIRROR, N_JOINTS, PARENTS, mirror_joints

WEIGHTS = Path(__file__).parent / "weights" / "refine.pt"
NEIGHBOURS = 48
UNIT_M = 0.1            # positions enter the network in decimetres
CONTEXT_M = 0.3         # the other joints' positions, in units of 30 cm
MAX_MOVE_M = 0.15       # a larger answer is clipped: the network was never shown one
# a second pass from the moved joints (150 synthetic test scans: PCK 90.2 % without the
# refinement, 95.2 % after one pass, 95.5 % after two; 60 realval cases: precision
# 78.3, 83.2, 84.1 %); a third changes nothing (validation)
PASSES = 2
POINT_FEATURES = 3 + 3 + 1 + 1 + 3 + N_JOINTS
CONTEXT_FEATURES = N_JOINTS + 3 * N_JOINTS


def _roles() -> np.ndarray:
    """(21, 3, 21) float32: for joint k, which labels are k, k's parent, k's children."""
    roles = np.zeros((N_JOINTS, 3, N_JOINTS), np.float32)
    for k in range(N_JOINTS):
        roles[k, 0, k] = 1.0
        if PARENTS[k] >= 0:
            roles[k, 1, PARENTS[k]] = 1.0
        for child, parent in enumerate(PARENTS):
            if parent == k:
                roles[k, 2, child] = 1.0
    return roles


ROLES = _roles()


def refine_inputs(canonical, radii, probabilities, attention, votes, joints):
    """The network's input: per joint, (21, NEIGHBOURS, POINT_FEATURES) point features
    and (21, CONTEXT_FEATURES) context, float32. Canonical metres; probabilities (n, 21)."""
    count = min(NEIGHBOURS, len(canonical))
    _, index = cKDTree(canonical).query(joints, k=count)
    index = index.reshape(N_JOINTS, count)
    if count < NEIGHBOURS:  # a tiny cloud: repeat points (max pooling does not mind)
        index = index[:, np.arange(NEIGHBOURS) % count]
    p = probabilities[index].astype(np.float32)                      # (21, m, 21)
    role = np.einsum("kmj,krj->kmr", p, ROLES)                       # (21, m, 3)
    points = np.concatenate([
        (canonical[index] - joints[:, None]) / UNIT_M,
        (votes[index] - joints[:, None]) / UNIT_M,
        radii[index][..., None] / UNIT_M,
        attention[index][..., None],
        role, p], axis=2).astype(np.float32)
    context = np.concatenate([np.eye(N_JOINTS),
                              ((joints[None] - joints[:, None]) / CONTEXT_M).reshape(N_JOINTS, -1)], axis=1)
    return points, context.astype(np.float32)


def mirrored(canonical, probabilities, votes, joints):
    """The mirror image (x -> -x) of a segmented cloud and its joints, left and right
    names swapped."""
    flip = np.array([-1.0, 1.0, 1.0])
    return canonical * flip, probabilities[:, list(MIRROR)], votes * flip, mirror_joints(joints)


class RefineModel:
    """The trained refinement network, a function of numpy arrays (`runtime.Network`
    for the shipped ONNX file, `nets.as_function` while training), as nets.RefineNet."""

    def __init__(self, net):
        self.net = net

    @classmethod
    def load(cls, checkpoint=WEIGHTS) -> "RefineModel":
        """The network exported from `checkpoint` (nets.export_checkpoint)."""
        from .runtime import Network, exported

        return cls(Network(exported(checkpoint)))

    def refine(self, canonical, radii, parts, joints) -> np.ndarray:
        """(21, 3): the joints after PASSES moves of the network."""
        for _ in range(PASSES):
            joints = self.move(canonical, radii, parts, joints)
        return joints

    def move(self, canonical, radii, parts, joints) -> np.ndarray:
        """(21, 3): the joints moved once by the network (its answer and its mirror's,
        averaged)."""
        direct = refine_inputs(canonical, radii, parts.probabilities, parts.attention, parts.votes, joints)
        m_canonical, m_probabilities, m_votes, m_joints = mirrored(canonical, parts.probabilities, parts.votes, joints)
        mirror = refine_inputs(m_canonical, radii, m_probabilities, parts.attention, m_votes, m_joints)
        offsets = self.net(np.concatenate([direct[0], mirror[0]]), np.concatenate([direct[1], mirror[1]]))
        offsets = offsets.astype(np.float64) * UNIT_M
        move = 0.5 * (offsets[:N_JOINTS] + mirror_joints(offsets[N_JOINTS:]))
        length = np.linalg.norm(move, axis=1, keepdims=True)
        return joints + move * np.minimum(1.0, MAX_MOVE_M / np.maximum(length, 1e-9))


@functools.lru_cache(maxsize=1)
def shipped_model() -> RefineModel:
    """The shipped refinement network, loaded on first use."""
    return RefineModel.load()


def refine_joints(canonical, radii, parts, joints, model: RefineModel | None = None) -> np.ndarray:
    """The joints (21, 3) after the shipped (or the given) refinement network."""
    return (model or shipped_model()).refine(canonical, radii, parts, joints)
