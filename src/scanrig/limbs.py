"""End joints at the far ends of their limbs.

The segmentation can spread a hand's label over the belly of a body whose arms hang
free (layered, low-poly or sleeved arms): the hand is then placed folded back against
the torso, 40 cm and more from the mesh's hand, with high confidence. The geometry
says otherwise, twice: going through the inside of the body, the way from the shoulder
to such a hand does not pass the elbow, and the forearm it makes runs through the air.
So an end joint is off its limb when its shortest way inside the body from its
grandparent misses its parent by more than the parent's own bone, and more than
OFF_LIMB_OUTSIDE of its own bone lies outside the body. The end joints tested are the
hands (END_JOINTS): on 100 synthetic test scans x 2 turns the toes were moved 7 times,
never for the better and once 40 cm away from a right toe (a foot's bone runs along
the sole, which a floor's removal or a thin shoe leaves without spheres), and the head
never rightly, once wrongly (a head the cloud had cut off from its neck). A hand its
shoulder does not reach at all (a cloud in pieces at a layered sleeve) misses its
elbow too, and faces the second test. A hand on the chest fails the first test only
(the way from the shoulder runs over the chest) and keeps its place. A joint off its
limb goes to the far end of the limb, the sphere farthest from the parent among those
reached from the grandparent through the parent, within twice the parent's bone, and
the refinement network takes it from there to the joint, as it does for every joint.
Before any of this, where a hand's label falls in clusters apart, joints.extract_joints
places the hand at the heaviest cluster whose bone from the elbow is not more than
OFF_LIMB_OUTSIDE outside the body (JointOptions.bone_inside): on realval's meshes in
the data engine's poses (benchmarks/robustness.py --posed) that mends 3 of 7 scans with
a joint over 20 cm; applied to every joint it mended 4 but moved shoulders and knees
wrongly on others.

"Inside the body" is the spheres' graph: two spheres are joined when their centres
are within GRAPH_REACH x (r_i + r_j): the packing keeps accepted spheres at least
0.85 (r_i + r_j) apart, so neighbours inside the body lie just beyond that, while a
gap between an arm and the torso is wider; a point is inside when it lies within
GRAPH_REACH x r of a sphere. Swept on realval (60 cases, SO(3) and scan damage;
benchmarks/confidence.py), with the first test alone: 1.25 leaves damaged clouds in
pieces and moves a head and two hands wrongly (3 scans with a joint over 20 cm); 1.5
and 2.0 leave one (4 without this step). On those cases the hands it moved had 67-83 %
of their bone outside, the others at most 25 %; hands folded onto a sleeved avatar's
belly, 50 cm from the mesh's hand, had 50 % (OFF_LIMB_OUTSIDE's sweep: docs/MODEL_CARD.md).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from .skeleton import JOINT_INDEX, PARENTS

GRAPH_REACH = 1.5
GRAPH_NEIGHBOURS = 16
BONE_SAMPLES = 12       # points along a bone for the inside test
OFF_LIMB_OUTSIDE = 0.4  # share of an end joint's bone outside the body, beyond which it is off its limb
END_JOINTS = tuple(JOINT_INDEX[n] for n in ("l_hand", "r_hand"))


def sphere_graph(centers, radii) -> sp.csr_matrix:
    """The spheres' graph (n, n), edges weighted by the distance between centres."""
    count = min(GRAPH_NEIGHBOURS + 1, len(centers))
    distance, index = cKDTree(centers).query(centers, k=count)
    rows = np.repeat(np.arange(len(centers)), count)
    cols, distance = index.reshape(-1), distance.reshape(-1)
    keep = (rows != cols) & (distance <= GRAPH_REACH * (radii[rows] + radii[cols]))
    graph = sp.coo_matrix((distance[keep], (rows[keep], cols[keep])), shape=(len(centers),) * 2).tocsr()
    return graph.maximum(graph.T)


def outside_share(tree, radii, start, end) -> float:
    """The share of a segment's points (BONE_SAMPLES, short of its ends) outside the
    spheres, each grown by GRAPH_REACH as in the graph; tree: a cKDTree of the centres."""
    points = start + np.linspace(0.1, 0.9, BONE_SAMPLES)[:, None] * (np.asarray(end) - start)
    distance, index = tree.query(points, k=min(8, len(radii)))
    return float(np.mean(~(distance <= GRAPH_REACH * radii[index]).any(axis=1)))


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
        if through_parent[nodes[2]] <= bone:  # on the way (nan: the grandparent does not reach it at all)
            continue
        if outside_share(tree, radii, joints[parent], joints[end]) <= OFF_LIMB_OUTSIDE:
            continue  # a hand on the chest, by the way of its forearm: its bone is inside
        beyond = (through_parent <= bone) & (from_parent <= 2 * bone)
        if not beyond.any():
            continue
        out[end] = centers[np.argmax(np.where(beyond, from_parent, -1.0))]
        moved[end] = True
    return out, moved
