"""End joints at the far ends of their limbs.

The segmentation can spread a hand's label over the belly of a body whose arms hang
free (layered, low-poly or sleeved arms): the hand is then placed folded back against
the torso, 40 cm and more from the mesh's hand, with high confidence. The geometry
says otherwise: going through the inside of the body, the way from the shoulder to
such a hand does not pass the elbow. So for every end joint (the hands, the toes, the
head) whose shortest way inside the body from its grandparent misses its parent by
more than the parent's own bone, or that it does not reach at all (a hand resting on
the hip misses its elbow by a few centimetres at most), the joint is moved to the far end of its limb: the sphere
farthest from the parent among those reached from the grandparent through the parent,
within twice the parent's bone. The refinement network then takes it from there to the
joint, as it does for every joint.

"Inside the body" is the spheres' graph: two spheres are joined when their centres
are within GRAPH_REACH x (r_i + r_j): the packing keeps accepted spheres at least
0.85 (r_i + r_j) apart, so neighbours inside the body lie just beyond that, while a
gap between an arm and the torso is wider.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .skeleton import JOINT_INDEX, PARENTS

GRAPH_REACH = 1.5
GRAPH_NEIGHBOURS = 16
END_JOINTS = tuple(JOINT_INDEX[n] for n in ("l_hand", "r_hand", "l_toe", "r_toe", "head"))


def sphere_graph(centers, radii) -> sp.csr_matrix:
    """The spheres' graph (n, n), edges weighted by the distance between centres."""
    count = min(GRAPH_NEIGHBOURS + 1, len(centers))
    distance, index = cKDTree(centers).query(centers, k=count)
    rows = np.repeat(np.arange(len(centers)), count)
    cols, distance = index.reshape(-1), distance.reshape(-1)
    keep = (rows != cols) & (distance <= GRAPH_REACH * (radii[rows] + radii[cols]))
    graph = sp.coo_matrix((distance[keep], (rows[keep], cols[keep])), shape=(len(centers),) * 2).tocsr()
    return graph.maximum(graph.T)


def limb_ends(centers, radii, joints, graph=None) -> tuple[np.ndarray, np.ndarray]:
    """(joints (21, 3) with the end joints that lie off their limbs moved to their
    limbs' far ends, moved (21,) bool). Canonical frame, metres; graph: the spheres'
    sphere_graph when already built."""
    graph = sphere_graph(centers, radii) if graph is None else graph
    tree = cKDTree(centers)
    out, moved = np.array(joints, float), np.zeros(len(joints), bool)
    for end in END_JOINTS:
        parent = PARENTS[end]
        grandparent = PARENTS[parent]
        bone = float(np.linalg.norm(joints[parent] - joints[grandparent]))
        nodes = tree.query(joints[[grandparent, parent, end]])[1]
        from_grandparent, from_parent = dijkstra(graph, indices=nodes[:2])
        with np.errstate(invalid="ignore"):  # inf - inf: a sphere the grandparent does not reach
            through_parent = from_grandparent[nodes[1]] + from_parent - from_grandparent  # 0: the way passes it
        if through_parent[nodes[2]] <= bone:  # (nan, not reached from the grandparent, is off the limb too)
            continue
        beyond = (through_parent <= bone) & (from_parent <= 2 * bone)
        if not beyond.any():
            continue
        out[end] = centers[np.argmax(np.where(beyond, from_parent, -1.0))]
        moved[end] = True
    return out, moved
