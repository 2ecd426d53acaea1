"""Skinning weights: per vertex, over the 21 joints (joint k moves the bone that starts
at it: the upper arm follows l_shoulder, the thigh l_hip).

1. Each interior sphere gets a deformer: of the bones next to its body part (the
   segmentation's label k: the bones into and out of joint k), the nearest; the
   sphere follows that bone's start joint. The labels keep an arm resting on the
   torso from taking the torso's spheres.
2. Each vertex takes the inverse-square-distance mix of its 8 nearest spheres, but
   only spheres whose deformer is the nearest sphere's or one skeleton hop from it:
   the inside of a thigh never follows the other leg.
3. On meshes, two rounds of averaging over the mesh's edges blend the weights
   across each joint; then the 4 largest are kept and renormalised.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .skeleton import N_JOINTS, PARENTS, bone_segments

MAX_INFLUENCES = 4
NEAREST_SPHERES = 8
SMOOTHING_ROUNDS = 2


def _neighbourhood() -> np.ndarray:
    """(21, 21) bool: joint j may share a vertex with joint i (itself, parent, child)."""
    near = np.eye(N_JOINTS, dtype=bool)
    for child, parent in enumerate(PARENTS):
        if parent >= 0:
            near[child, parent] = near[parent, child] = True
    return near


NEIGHBOURHOOD = _neighbourhood()


def sphere_deformers(centers, labels, joints) -> np.ndarray:
    """(n,) int: the joint whose bone each sphere follows (see the module's step 1)."""
    ends, first, last = bone_segments(joints)
    a, ab = ends[:, 0], ends[:, 1] - ends[:, 0]
    t = np.einsum("nsd,sd->ns", centers[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12)
    gap = np.linalg.norm(centers[:, None] - (a[None] + np.clip(t, 0, 1)[..., None] * ab[None]), axis=2)
    # only the bones into or out of the sphere's labelled joint
    adjacent = (first[None] == labels[:, None]) | (last[None] == labels[:, None])
    gap = np.where(adjacent, gap, np.inf)
    return first[gap.argmin(axis=1)]


def skin_weights(vertices, faces, centers, labels, joints) -> np.ndarray:
    """(v, 21) float32 weights: non-negative, rows summing to 1, at most 4 non-zero.

    vertices (v, 3), centers (n, 3), joints (21, 3): one frame and unit (metres);
    faces (f, 3) or None (point cloud); labels (n,) the spheres' body parts.
    """
    deformer = sphere_deformers(centers, labels, joints)
    k = min(NEAREST_SPHERES, len(centers))
    distance, index = cKDTree(centers).query(vertices, k=k, workers=-1)
    distance, index = distance.reshape(len(vertices), k), index.reshape(len(vertices), k)
    near = deformer[index]                                      # (v, k)
    allowed = NEIGHBOURHOOD[near[:, 0]]                         # (v, 21), from the nearest
    mix = 1.0 / np.maximum(distance, 1e-4) ** 2
    mix *= np.take_along_axis(allowed, near, axis=1)
    weights = np.zeros((len(vertices), N_JOINTS))
    np.add.at(weights, (np.repeat(np.arange(len(vertices)), k), near.ravel()), mix.ravel())
    if faces is not None and len(faces):
        average = _edge_average(len(vertices), faces)
        for _ in range(SMOOTHING_ROUNDS):
            weights = average @ weights
        weights *= allowed
    return _top(weights, MAX_INFLUENCES)


def _edge_average(n, faces) -> sp.csr_matrix:
    """(n, n): each vertex's row averages itself and its edge neighbours."""
    rows = np.concatenate([faces[:, [0, 1, 2]].ravel(), faces[:, [1, 2, 0]].ravel(), np.arange(n)])
    cols = np.concatenate([faces[:, [1, 2, 0]].ravel(), faces[:, [0, 1, 2]].ravel(), np.arange(n)])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    adjacency.data[:] = 1.0  # duplicate edges count once
    return sp.diags(1.0 / np.asarray(adjacency.sum(axis=1)).ravel()) @ adjacency


def _top(weights, count) -> np.ndarray:
    """Keep the `count` largest weights per row, renormalised to sum to 1."""
    order = np.argsort(-weights, axis=1)
    weights = weights.copy()
    np.put_along_axis(weights, order[:, count:], 0.0, axis=1)
    total = weights.sum(axis=1, keepdims=True)
    return (weights / np.where(total > 0, total, 1.0)).astype(np.float32)
