"""Small vector, rotation and point helpers shared by loading, posing, orientation,
skinning and training."""
from __future__ import annotations

import numpy as np

Y = np.array([0.0, 1.0, 0.0])


def unit(v) -> np.ndarray:
    """v / |v| (a zero vector stays zero)."""
    v = np.asarray(v, float)
    return v / max(np.linalg.norm(v), 1e-12)


def orthogonal(v, axis, fallback) -> np.ndarray:
    """The unit part of v orthogonal to the unit `axis` (of `fallback` if v is parallel)."""
    w = v - (v @ axis) * axis
    if np.linalg.norm(w) < 1e-6:
        w = fallback - (fallback @ axis) * axis
    return unit(w)


def rotate(v, axis, angle) -> np.ndarray:
    """v turned by `angle` (radians) about `axis` (Rodrigues)."""
    axis = unit(axis)
    return (v * np.cos(angle) + np.cross(axis, v) * np.sin(angle)
            + axis * (axis @ v) * (1 - np.cos(angle)))


def rotation_between(a, b) -> np.ndarray:
    """(3, 3): the smallest rotation taking the direction of a to that of b."""
    a, b = unit(a), unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        axis = orthogonal(np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0]), a, Y)
        return 2 * np.outer(axis, axis) - np.eye(3)  # half turn
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    angle = np.arctan2(s, c)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3): a uniform random rotation, drawn from a seeded generator."""
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=int(rng.integers(2 ** 31))).as_matrix()


def volume_centroid(centers, radii) -> np.ndarray:
    """(3,) float: the centroid of spheres (n, 3), radii (n,), weighted by their volume,
    so that the trunk outweighs the limbs, as the body's mass does."""
    weights = np.asarray(radii, float) ** 3
    return weights @ np.asarray(centers, float) / weights.sum()


def same_position(points) -> np.ndarray:
    """(n,) int: each point's position among the distinct ones, numbered in the order
    of their first copies (so that it does not depend on where the points sit)."""
    # sorted by a hash of the coordinates' bits (-0.0 made 0.0), copies fall together at
    # a quarter of a lexical sort's cost; where two distinct points share a hash (or a
    # NaN is repeated), the lexical sort decides instead
    points = np.ascontiguousarray(points, dtype=np.float64) + 0.0
    bits = points.view(np.uint64).reshape(-1, 3)
    key = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) ^ bits[:, 2]
    order = np.argsort(key, kind="stable")
    ordered = np.take(points, order, axis=0)
    new = np.ones(len(order), bool)
    new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    if (new[1:] & (key[order[1:]] == key[order[:-1]])).any():
        order = np.lexsort((points[:, 2], points[:, 1], points[:, 0]))
        ordered = np.take(points, order, axis=0)
        new[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    group = np.empty(len(order), np.int64)
    group[order] = np.cumsum(new) - 1
    first = order[new]  # both sorts are stable: a group's first place holds its first copy
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[group]


def face_edges(faces) -> np.ndarray:
    """(3f, 2): every face's edge (0, 1), then every face's (1, 2), then (2, 0); the
    first 2f alone join each face's corners."""
    return np.concatenate([np.take(faces, pair, axis=1) for pair in ((0, 1), (1, 2), (2, 0))])


def grid_cells(points, spacing):
    """Grid voxel of each point, on a grid centred on the origin.

    Returns cell : (n,) int, the voxel's index among the occupied ones, and
    count : (c,) int, points per occupied voxel.
    """
    keys = np.floor(points / spacing).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, cell, count = np.unique(flat, return_inverse=True, return_counts=True)
    return cell.ravel(), count


class WindingNumbers:
    """The generalized winding number of a triangle soup (vertices (n, 3), faces (f, 3)),
    by Barill et al. 2018's Barnes-Hut approximation (libigl's), its hierarchy built
    once for every query set: `winding(queries)` -> (q,) float, near 1 inside a closed
    surface, 0 outside, whether or not the soup is watertight."""

    def __init__(self, vertices, faces, accuracy: float = 2.0):
        import igl

        self.accuracy = accuracy  # a cluster counts as one expansion beyond this many of its radii
        self._tree = igl.FastWindingNumberBVH()
        self._tree.init(np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64))

    def __call__(self, queries) -> np.ndarray:
        if len(queries) == 0:
            return np.zeros(0)
        return self._tree.winding_number(np.ascontiguousarray(queries, dtype=np.float64), self.accuracy)
