"""Joints from a labelled cloud: per label, the high-attention points, DBSCAN to keep
the main cluster, then the centroid weighted by |SDF| x attention (the paper, step 4).

Ours on top: each point also votes for its joint's position (the point plus its
predicted offset), and the centroid is taken over the votes. With perfect labels and
attention the paper's centroid of points still misses by 2.4 cm on average (5.9 cm at
the hips, 4.5 cm at the clavicles: those joints lie near the skin, off the cloud's
centre), while votes can land on the joint itself. `use_votes=False` is the paper's.

Every one of the 21 joints is always returned; a label with no points is placed from
its skeleton neighbours and gets a low confidence.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .io import ScanError
from .limbs import END_JOINTS, OFF_LIMB_OUTSIDE, outside_share
from .skeleton import CHILDREN, JOINT_NAMES, MIRROR, N_JOINTS, PARENTS


@dataclasses.dataclass
class JointOptions:
    """The extractor's settings and the paper's ablation switches (Tables II, III)."""
    # the paper keeps attention >= 0.6; our network's scores run lower (its target is
    # 1 / (1 + d / 5 cm)), and on the validation split 0.3 gives PCK 76 % against 40 %
    attention_threshold: float = 0.3
    min_points: int = 8            # fewer above the threshold: take the label's best points
    eps_m: float = 0.06            # DBSCAN radius on points, metres (the paper: 0.25 of its unit scale)
    vote_eps_m: float = 0.05       # DBSCAN radius on votes
    use_votes: bool = True         # centroid of the votes (ours) or of the points (the paper)
    use_attention: bool = True     # weight by the attention score
    use_sdf: bool = True           # weight by |SDF|
    use_dbscan: bool = True
    bone_inside: bool = True       # an end joint's cluster: one whose bone runs through the body (_main_cluster)


MISSING_CONFIDENCE = 0.05  # a joint no point was labelled with, placed from its neighbours


def extract_joints(points, radii, labels, attention, votes=None, options: JointOptions | None = None):
    """(21, 3) joint positions and (21,) confidences in [0, 1].

    points (n, 3) metres, radii (n,) = |SDF|, labels (n,) int, attention (n,) in [0, 1],
    votes (n, 3) metres or None: where each point places its joint.
    """
    options = options or JointOptions()
    use_votes = options.use_votes and votes is not None
    where = votes if use_votes else points
    eps = options.vote_eps_m if use_votes else options.eps_m
    joints = np.full((N_JOINTS, 3), np.nan)
    confidence = np.zeros(N_JOINTS)
    tree = None  # of the points, for the bones' inside test
    for k in range(N_JOINTS):  # parents before their children
        mine = np.flatnonzero(labels == k)
        if len(mine) == 0:
            continue
        score = attention[mine] if options.use_attention else np.ones(len(mine))
        keep = mine[score >= options.attention_threshold] if options.use_attention else mine
        if len(keep) < options.min_points:  # too few confident points: the best few
            keep = mine[np.argsort(-attention[mine])[:options.min_points]]
        if options.use_dbscan and len(keep) >= 3:
            cluster = dbscan(where[keep], eps)
            weight = _weights(radii[keep], attention[keep], options)
            parent = joints[PARENTS[k]] if k in END_JOINTS and options.bone_inside else None
            if tree is None and parent is not None:
                tree = cKDTree(points)
            keep = keep[cluster == _main_cluster(cluster, weight, where[keep], parent, tree, radii)]
        weight = _weights(radii[keep], attention[keep], options)
        joints[k] = weight @ where[keep] / weight.sum()
        # confident: enough points, and the network put them near the joint
        confidence[k] = float(np.clip(np.mean(attention[keep]) / 0.5, 0, 1)
                              * min(1.0, len(keep) / options.min_points))
    missing = np.isnan(joints[:, 0])
    if missing.all():
        raise ScanError("no body part was found in the scan")
    _fill_missing(joints, missing)
    confidence[missing] = MISSING_CONFIDENCE
    return joints, confidence


def _main_cluster(cluster, weight, where, parent, tree, radii) -> int:
    """The cluster a joint is placed at: the one that carries most of the weight, unless
    the bone to it from its parent's place (parent: (3,), or None / nan where there is
    none) runs mostly outside the body (limbs.outside_share over OFF_LIMB_OUTSIDE) while
    another's does not: a hand's label spread over the belly of a body whose arm hangs
    beside it, away from the hand at the end of the arm, which keeps a cluster too."""
    mass = np.bincount(cluster, weights=weight)
    order = np.argsort(-mass)
    if len(order) == 1 or parent is None or np.isnan(parent[0]):
        return int(order[0])
    for c in order:
        mine = cluster == c
        if outside_share(tree, radii, parent, weight[mine] @ where[mine] / mass[c]) <= OFF_LIMB_OUTSIDE:
            return int(c)
    return int(order[0])


def dbscan(points, eps: float) -> np.ndarray:
    """(n,) int cluster of each point: DBSCAN with min_samples = 1, where every point
    is a core point, so the clusters are the connected components of the graph of
    pairs closer than eps (scipy does it without loading scikit-learn, ~1 s of start-up)."""
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
    return connected_components(graph, directed=False)[1]


def _weights(radii, attention, options):
    w = np.ones(len(radii))
    if options.use_sdf:
        w = w * np.abs(radii)
    if options.use_attention:
        w = w * attention
    return np.maximum(w, 1e-12)


def _fill_missing(joints, missing):
    """Place missing joints from their neighbours: between parent and a found child;
    else off the parent as the mirror joint is off its own parent, reflected (a toe
    from its ankle: the mirror joint itself is on the other foot, which in a stride
    is half a metre away); else the mirror joint reflected across the body's
    midline; else at the parent."""
    found = ~missing
    midline = joints[[i for i, n in enumerate(JOINT_NAMES) if not n[:2] in ("l_", "r_") and found[i]]]
    for _ in range(N_JOINTS):  # repeat until every chain is filled
        for k in np.flatnonzero(np.isnan(joints[:, 0])):
            parent = PARENTS[k]
            kids = [c for c in CHILDREN[k] if not np.isnan(joints[c, 0])]
            mirror = MIRROR[k]
            if parent >= 0 and not np.isnan(joints[parent, 0]) and kids:
                joints[k] = (joints[parent] + joints[kids[0]]) / 2
            elif parent >= 0 and mirror != k and not np.isnan(joints[[parent, mirror, PARENTS[mirror]], 0]).any():
                joints[k] = joints[parent] + (joints[mirror] - joints[PARENTS[mirror]]) * [-1.0, 1.0, 1.0]
            elif mirror != k and not np.isnan(joints[mirror, 0]) and len(midline) >= 2:
                # reflect across the plane through the midline joints, normal = left axis
                centre = midline.mean(0)
                normal = np.array([1.0, 0.0, 0.0])  # canonical frame: +X is the left
                joints[k] = joints[mirror] - 2 * ((joints[mirror] - centre) @ normal) * normal
            elif parent >= 0 and not np.isnan(joints[parent, 0]):
                joints[k] = joints[parent]
            elif kids:
                joints[k] = joints[kids[0]]
    joints[np.isnan(joints[:, 0])] = np.nanmean(joints, axis=0)

