"""Skinning weights: per vertex, over the 21 joints (joint k moves the bone that starts
at it: the upper arm follows l_shoulder, the thigh l_hip).

0. A sphere labelled as a limb, the neck or the head that is far bigger or farther
   from that part's bones than the part's other spheres (or than the part is on the
   training bodies) takes the label of its nearest plausible neighbours: the
   segmentation gives a belly under a forearm held across it to the forearm, or a
   shoulder to the head, and a whole patch of skin would follow the wrong bone. One
   far out of it takes only a label it fits; one only just out of it weighs its
   neighbours' labels by the segmentation's own probabilities for it (a thigh
   pressed into the belly in a deep crouch, among spine spheres). The spine's labels
   are held to the spine's size on the training bodies (a thigh pressed into the
   belly in a deep sit), and a part of under MIN_PART_SPHERES spheres (the stump of a
   forearm cut away) gives them all up.
1. Each interior sphere gets a deformer: of the bones next to its body part (the
   segmentation's label k: the bones into and out of joint k), the nearest; the
   sphere follows that bone's start joint. The labels keep an arm resting on the
   torso from taking the torso's spheres.
2. A vertex may only follow its own sphere's deformer (of its nearest spheres, the one
   of least power distance, |v - c|^2 - r^2: skin over a big hip sphere belongs to it
   even where a small hand sphere's centre lies nearer), the joints one skeleton hop
   from it and the deformer's grandparent: the inside of a thigh never follows the
   other leg, but the side of the chest, whose spheres the segmentation gives to the
   arm hanging beside it, may still follow the chest. And only joints whose part
   reaches it: no farther from the part's bones than the part's own spheres that fit
   it (step 0's limit) reach, and than the part reaches on 99 % of the training bodies,
   for its skeleton's size and for its own thickness (REACH_CAP, REACH_SIZE_CAP: a
   hand resting on the hips whose label spreads over them), + 1.5 cm
   (REACH_MARGIN_M), for the joint and each joint above it; its weight fades out over
   the last 4 cm; where every such joint's fade is under EDGE_FADE, what the fade
   takes goes to the nearest-boned joint above the deformer that fully reaches the
   vertex (a clasped hand's skin given the other hand's label would otherwise follow
   that arm wholly). A joint placed far off (an ankle on the
   other foot) would otherwise drag skin that lies nowhere near its bones, and a
   waist sphere labelled as the thigh would let the thigh drag the waist. But skin
   nearest the end bone of a hand, foot or the head (or the upper half of the neck's
   bone: the jaw), on a sphere of that end or of the joint above it, where the end's
   reach fades, follows the end alone, up to PROTRUSION_M past its reach: a thumb, a
   nose or a chin is too thin or sticks out too far to hold spheres, and the joint two
   above (the shoulder, the chest), whose reach is the upper arm's or the trunk's,
   took it, so that it tore away when the elbow or the neck bent.
   (Step 6 lets fingers, which hold no spheres, follow their arm past that reach.)
3. Within those, a small learned model (`scanrig train skin`, weights/skin.npz) gives
   the weights from where the vertex lies along and away from each bone and from the
   labels of its nearest spheres: it learns how wide each joint's blend is on real
   bodies (anny's artist-made weights), which no fixed falloff gets right.
4. On meshes, two rounds of averaging over the mesh's edges smooth label seams, and
   step 2's fade is applied again (the averaging would carry a part's weight back out
   to the edge of its reach); then the 4 largest weights are kept and renormalised.
5. A loose piece of a mesh, one that holds none of the skin nearest any bone (a shoe
   sole, a strap or a scrap of hair that the loader keeps beside the body), takes the
   weights of the body's skin nearest it, within its own reach: its own nearest sphere
   may be another limb's (a right shoe against the left shin of crossed legs).
6. On meshes, an island of a hand's or foot's skin that follows no limb takes the
   weights of the nearest skin over the mesh that follows that limb: fingers resting
   on the thigh hold no spheres of their own (too thin), so their own sphere is the
   thigh's and they would stay on the hips when the arm moves. Not where the other
   hand or foot is near (clasped hands), whose labels cannot be told apart.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from .geometry import same_position
from .runtime import mlp
from .skeleton import JOINT_INDEX, N_JOINTS, PARENTS, bone_distances, bone_segments

MAX_INFLUENCES = 4
NEAREST_SPHERES = 8
SMOOTHING_ROUNDS = 2
WEIGHTS = Path(__file__).parent / "weights" / "skin.npz"
# step 0: a sphere is out of its part when its distance to the part's bones plus its
# radius exceeds the part's median of that by this factor and margin (metres); the
# hips' and chest's labels are kept (UNLIMITED). Chosen on 60 benchmark scans (stop
# 10): posing violations 4,986 -> 705, L1 0.198 -> 0.189.
PART_SIZE_FACTOR = 1.2
PART_SIZE_MARGIN_M = 0.01
# ... of that median, at most this many mean bone lengths per part (JOINT_NAMES order):
# the 99th percentile over the seed-1 dataset's 2,700 train scans of the median with
# the true labels (`python tools/part_sizes.py --data DIR`). Where the segmentation
# gives the hips under a resting hand to the hand, most of the hand's label is hips
# and its median would let them all stay (stop 17, the skin benchmark's 300 cached
# rigs posed about three axes: violations 239 -> 36, L1 0.2327 -> 0.2338)
PART_SIZE_CAP = np.array([0.851, 0.841, 0.824, 0.379, 0.552, 0.602, 0.455, 0.373, 0.407, 0.627, 0.512,
                          0.347, 0.289, 0.587, 0.455, 0.367, 0.407, 0.622, 0.515, 0.346, 0.292])
TRUNK = [JOINT_INDEX[name] for name in ("hips", "spine", "chest")]
UNLIMITED = [JOINT_INDEX[name] for name in ("hips", "chest")]
# the spine's limit comes from its cap alone, not its median: a big belly's spheres lie
# far out past the median, but a thigh pressed into the belly in a deep sit, whose
# spheres the segmentation gives to the spine, lies farther still (stop 19, the skin
# benchmark's 300 cached rigs, with REACH_CAP: posing violations 11 -> 8, L1 0.2070 ->
# 0.2072; no limit, as the hips and chest: the thighs follow the spine; its median, as
# the limbs: belly skin by a resting hand takes the hand's label and follows it)
SPINE = JOINT_INDEX["spine"]
HEAD = JOINT_INDEX["head"]
# a part of fewer spheres than this (but the hips and chest) is a few stray labels, not
# the part: they all take their neighbours' labels. Where the damage cut a forearm
# away, three spheres at the stump kept its label and the stump followed the elbow
# (stop 19, the skin benchmark's 300 cached rigs: posing violations 8 -> 5, L1 0.2073
# -> 0.2072; the acrobatic set's 70: unchanged). The median scan gives each part 28
# spheres or more; the other parts of 1 to 3 on those 370 rigs were ones that the
# segmentation all but missed (a toe, a forearm, a head), whose few spheres give no
# better a reach than none.
MIN_PART_SPHERES = 4
RELABEL_NEIGHBOURS = 5
# a sphere this far out of its part (its size over the part's limit) is relabelled
# only with a label it fits, else the trunk's (stop 12: posing violations 4,172 ->
# 3,380, L1 0.164 -> 0.175 on the skin benchmark's 300 scans; 2.0: 3,722 and 0.167)
FAR_FACTOR = 1.6
# a sphere this little out of its part weighs its neighbours' labels by the
# segmentation's own probabilities for it: so near its part the segmentation is seldom
# wrong, and a thigh pressed into the belly in a deep crouch lies just past the thigh's
# limit among spine spheres (stop 20, the skin benchmark's 300 cached rigs: posing
# violations 4 -> 2, L1 0.2075 -> 0.2074; the acrobatic set's 70: unchanged, L1 0.2973
# -> 0.2971; 1.1 the same, 1.2: acrobatic 340 -> 377; for every out sphere: acrobatic
# 406, the belly under a resting hand given back to the hand)
NEAR_FACTOR = 1.05
# step 2: a vertex may follow a joint only within this much of its part's reach
# (metres; stop 12, same scans: violations 6,433 -> 4,172, L1 0.159 -> 0.164; 1 cm:
# 3,830 and 0.173; 0: 3,196 and 0.213. Stop 18, 2 cm -> 1.5 cm once protrusions had
# lowered the L1: the skin benchmark's 300 cached rigs posed about three axes,
# violations 36 -> 22, L1 0.1891 -> 0.2063 with PROTRUSION_M 2 -> 2.5 cm; 1 cm: 18 and
# 0.2360, recall 85.6 %)
REACH_MARGIN_M = 0.015
# and its weight fades out over this much before that (metres; stop 13, same scans:
# violations 349 -> 161, L1 0.207 -> 0.215; 2 cm: 231 and 0.210; 6 cm: 132 and 0.225)
REACH_FADE_M = 0.04
# a part's reach counts only its spheres within this factor of its limit (stop 13, the
# benchmark's 300 scans: violations 3,070 -> 349, L1 0.174 -> 0.207; 0.95: 165 and
# 0.224; 0.9: 82 and 0.247; no limit, as at stop 12: 3,070 and 0.174)
REACH_FIT_FACTOR = 1.0
# ... and at most this many mean bone lengths (JOINT_NAMES order; the root's is
# infinite): the 99th percentile over the seed-1 dataset's 2,700 train scans of the
# reach with the true labels and joints (`python tools/part_sizes.py --data DIR`). A
# hand resting on the hips whose label spreads over them would reach them all (stop
# 19, the skin benchmark's 300 cached rigs: posing violations 15 -> 11, L1 0.2066 ->
# 0.2070; the acrobatic set's 70 test and val rigs: 346 -> 269, L1 0.2959 -> 0.2964)
REACH_CAP = np.array([np.inf, 1.096, 1.013, 0.717, 0.717, 0.744, 0.570, 0.477, 0.449, 0.787, 0.628,
                      0.447, 0.363, 0.727, 0.569, 0.447, 0.419, 0.776, 0.637, 0.447, 0.363])
# ... and at most this many times the median size of the part's own spheres (their
# distance to its bones plus radius; JOINT_NAMES order): the 99th percentile over the
# same scans of the reach over that median (same command). A part's reach follows its
# thickness more closely than the skeleton's size (coefficient of variation over every
# fifth train scan 0.02 to 0.21 by part, against 0.09 to 0.24), so this holds a thin
# forearm whose label spread over the hips under it, which REACH_CAP lets through
# (stop 20, the skin benchmark's 300 cached rigs: posing violations 5 -> 4, over three
# axes 17 -> 12, L1 0.2072 -> 0.2075)
REACH_SIZE_CAP = np.array([np.inf, 1.974, 1.388, 2.371, 1.358, 1.429, 1.621, 2.075, 1.620, 1.343, 1.378,
                           1.585, 1.491, 1.458, 1.424, 1.822, 1.615, 1.340, 1.380, 1.560, 1.493])
# step 5: points along each bone whose nearest vertex marks its piece as the body's
BONE_SAMPLES = 8
# step 6: the extremities (their joint, the limb's first joint; left before right) and
# how far an island may lie from the joint, in lengths of its virtual bone (stop 17,
# the skin benchmark's cached rigs: L1 0.2338 -> 0.2302, violations unchanged)
EXTREMITIES = (("l_hand", "l_shoulder"), ("r_hand", "r_shoulder"), ("l_toe", "l_hip"), ("r_toe", "r_hip"))
ISLAND_REACH = 1.5
# step 2: how far past its end joint's reach (+ the margin) a protrusion may lie
# (metres; stop 18, the skin benchmark's 300 cached rigs posed about three axes: L1
# 0.2302 -> 0.1920, violations 36 either way; 3 cm: 79 violations, 4 cm: 150; 1 cm:
# L1 0.2019; benchmarks/tearing.py: 29,310 -> 9,476 torn edges; the jaw then L1
# 0.1891, 8,571 torn edges. With the 1.5 cm margin 2.5 cm, for the same 4 cm in all:
# 9,009 torn edges, 2 cm: 10,213)
PROTRUSION_M = 0.025
# step 2: a vertex that every joint it may follow reaches this faintly or less (the
# most of their fades) is at the edge of all their reaches: its weights keep their
# fade, and the rest goes to the nearest-boned joint above its sphere's deformer that
# fully reaches it, rather than renormalised onto the joints that barely reach it (stop
# 20, the skin benchmark's 300 rigs: posing violations 2 -> 0, L1 0.2074 -> 0.2056; the
# acrobatic set's 70: 340 -> 55, L1 0.2972 -> 0.2943; 0.2: 0 and 0.2065, 340; 0.3: 0
# and 0.2062, 53; every vertex (1.0): L1 0.3585)
EDGE_FADE = 0.5


def _neighbourhood() -> np.ndarray:
    """(21, 21) bool: a vertex on a sphere that follows joint i may follow joint j
    (i itself, its parent, its children and its grandparent; never a sibling limb).
    The grandparent: with one hop only, a chest vertex nearest a sphere labelled as
    the arm could follow nothing but the arm (a trial, both sets trained on 500 scans,
    on 20 test scans: posing violations -33 %, L1 -0.017)."""
    near = np.eye(N_JOINTS, dtype=bool)
    for child, parent in enumerate(PARENTS):
        if parent >= 0:
            near[child, parent] = near[parent, child] = True
            if PARENTS[parent] >= 0:
                near[child, PARENTS[parent]] = True
    return near


NEIGHBOURHOOD = _neighbourhood()


def _subtrees() -> np.ndarray:
    """(21, 21) bool: row j marks joint j and every joint below it."""
    below = np.eye(N_JOINTS, dtype=bool)
    for k in range(N_JOINTS):
        j = PARENTS[k]
        while j >= 0:
            below[j, k] = True
            j = PARENTS[j]
    return below


SUBTREE = _subtrees()
# parents before children, so that a joint's reach test can include its parent's
DEPTH_ORDER = sorted(range(N_JOINTS), key=lambda k: int(SUBTREE[:, k].sum()))


def _part_distances(gap, first, last) -> np.ndarray:
    """(n, 21): each point's distance to the bones that move when joint j turns and
    the bone into j (the root: every bone), from its distances gap (n, s) to the bones
    of bone_segments (start joints first, end joints last). Worked out one joint's row
    at a time over the points (21, n), then turned: a column of an (n, 21) array is
    strided, and this runs on every vertex of the scan."""
    gap = np.ascontiguousarray(gap.T)
    below = np.full((N_JOINTS, gap.shape[1]), np.inf)  # the bones that start at j or under it
    for j in reversed(DEPTH_ORDER):  # children before parents
        for bone in np.flatnonzero(first == j):
            np.minimum(below[j], gap[bone], out=below[j])
        if PARENTS[j] >= 0:
            np.minimum(below[PARENTS[j]], below[j], out=below[PARENTS[j]])
    for bone in np.flatnonzero(last >= 0):
        np.minimum(below[last[bone]], gap[bone], out=below[last[bone]])
    return below.T


def _mean_bone_length(joints) -> float:
    return max(float(np.mean([np.linalg.norm(joints[child] - joints[parent])
                              for child, parent in enumerate(PARENTS) if parent >= 0])), 1e-9)


def _along_bones(points, joints):
    """Each point's distance (n, s) to each bone segment, in units of the mean bone
    length, and its position t (n, s) along the bone (0 at its start joint)."""
    gap, t = bone_distances(points, joints)
    return gap / _mean_bone_length(joints), t


def _part_bones(labels, joints) -> np.ndarray:
    """(n, s) bool: the bones of each label's part, those into and out of its joint."""
    _, first, last = bone_segments(joints)
    return (first[None] == labels[:, None]) | (last[None] == labels[:, None])


def part_sizes(gap, radii, labels, joints):
    """Each sphere's size in every part, (n, 21): its distance to the part's bones plus
    its radius; and each part's limit, (21,): PART_SIZE_FACTOR x the median size of
    the spheres labelled with it (at most PART_SIZE_CAP mean bone lengths; the spine's:
    that cap), + PART_SIZE_MARGIN_M (infinite for the hips and chest, which take any
    sphere, and for labels no sphere has; 0 for a part of under MIN_PART_SPHERES).
    gap (n, s): the spheres' distances to the bones of bone_segments."""
    sizes = np.stack([np.where(bones, gap, np.inf).min(axis=1) for bones in
                      _part_bones(np.arange(N_JOINTS), joints)], axis=1) + radii[:, None]
    size = sizes[np.arange(len(labels)), labels]
    limit = np.full(N_JOINTS, np.inf)
    most = PART_SIZE_CAP * _mean_bone_length(joints)
    count = np.bincount(labels, minlength=N_JOINTS)
    for part in np.setdiff1d(labels, UNLIMITED):
        median = most[part] if part == SPINE else min(np.median(size[labels == part]), most[part])
        limit[part] = PART_SIZE_FACTOR * median + PART_SIZE_MARGIN_M if count[part] >= MIN_PART_SPHERES else 0.0
    return sizes, limit


def plausible_labels(centers, radii, labels, joints, probabilities=None) -> np.ndarray:
    """(n,) int: the spheres' labels with those out of their part relabelled (step 0):
    each takes the label most of its nearest kept spheres have among the labels it
    would be in, else the label of its nearest kept trunk sphere. (A web of clothing
    between a forearm and the belly lies among forearm spheres, out of the forearm.)
    probabilities (n, 21): the segmentation's, if known; a sphere within NEAR_FACTOR
    of its limit weighs its neighbours' votes by them."""
    sizes, limit = part_sizes(bone_distances(centers, joints)[0], radii, labels, joints)
    size = sizes[np.arange(len(labels)), labels]
    out = size > limit[labels]
    if not out.any() or out.all():
        return labels
    kept = np.flatnonzero(~out)
    k = min(RELABEL_NEIGHBOURS, len(kept))
    _, index = cKDTree(centers[kept]).query(centers[out], k=k)
    votes = labels[kept][index.reshape(-1, k)]
    fits = sizes[out] <= limit
    far = (size > FAR_FACTOR * limit[labels])[out]
    near = (size <= NEAR_FACTOR * limit[labels])[out] & (probabilities is not None)
    trunk = kept[np.isin(labels[kept], TRUNK)]
    fixed = labels.copy()
    for row, (sphere, candidates) in enumerate(zip(np.flatnonzero(out), votes)):
        if far[row]:
            candidates = candidates[fits[row, candidates]]
        if len(candidates):
            count = np.bincount(candidates, minlength=N_JOINTS)
            fixed[sphere] = (count * probabilities[sphere] if near[row] else count).argmax()
        elif len(trunk):
            fixed[sphere] = labels[trunk[np.argmin(((centers[trunk] - centers[sphere]) ** 2).sum(1))]]
    return fixed


def sphere_deformers(centers, labels, joints) -> np.ndarray:
    """(n,) int: the joint whose bone each sphere follows (see the module's step 1)."""
    _, first, _ = bone_segments(joints)
    gap, t = _along_bones(centers, joints)
    # a sphere past a joint is as near the bone into it as the bone out of it (both
    # nearest at the joint); the bone it overshoots less wins, not the listing order
    gap = gap + 1e-3 * np.abs(t - np.clip(t, 0, 1))
    return first[np.where(_part_bones(labels, joints), gap, np.inf).argmin(axis=1)]


def part_reach(centers, radii, labels, deformer, joints) -> np.ndarray:
    """(21,) metres: how far each joint's part reaches from its bones (_part_distances):
    the largest distance plus radius of the spheres that follow the joint or one below
    it and fit their own part (size within REACH_FIT_FACTOR x its limit, part_sizes; a
    part none of whose spheres fit takes them all), at most REACH_CAP mean bone
    lengths and REACH_SIZE_CAP times the median size of the part's spheres
    (part_medians). The root's is infinite (it moves everything). A sphere out of its
    part that kept its label (its neighbours have it) would stretch the reach over skin
    that does not follow the part: a waist sphere labelled as the thigh. (Tried and
    dropped: only the spheres that sit on the part's bones; that reach falls 2 to 9 cm
    short of anny's blends.)"""
    _, first, last = bone_segments(joints)
    gap = bone_distances(centers, joints)[0]
    size = _part_distances(gap, first, last) + radii[:, None]
    own, limit = part_sizes(gap, radii, labels, joints)
    own = own[np.arange(len(labels)), labels]
    fits = own <= REACH_FIT_FACTOR * limit[labels]
    reach = np.full(N_JOINTS, np.inf)
    for j in range(N_JOINTS):
        if PARENTS[j] >= 0:
            mine = SUBTREE[j][deformer]
            if (mine & fits).any():
                mine &= fits
            reach[j] = size[mine, j].max() if mine.any() else 0.0
    median = part_medians(own, labels)
    most = np.where(np.isnan(median), np.inf, REACH_SIZE_CAP * median)
    return np.minimum(reach, np.minimum(REACH_CAP * _mean_bone_length(joints), most))


def part_medians(size, labels) -> np.ndarray:
    """(21,): the median size of each part's spheres (size (n,): each sphere's in its
    own part, part_sizes), NaN for a part of under MIN_PART_SPHERES."""
    count = np.bincount(labels, minlength=N_JOINTS)
    return np.array([np.median(size[labels == k]) if count[k] >= MIN_PART_SPHERES else np.nan
                     for k in range(N_JOINTS)])


def reach_weights(part_gap, reach) -> np.ndarray:
    """(v, 21) in [0, 1]: how much each joint's turn may move each vertex (step 2's
    reach): 1 up to REACH_FADE_M inside the joint's part's reach + REACH_MARGIN_M,
    falling linearly to 0 there; for the joint and each of its ancestors, the least.
    part_gap (v, 21): the vertices' distances to each part's bones (_part_distances),
    metres."""
    slack = reach + REACH_MARGIN_M - part_gap
    for j in DEPTH_ORDER:  # parents first
        if PARENTS[j] >= 0:
            slack[:, j] = np.minimum(slack[:, j], slack[:, PARENTS[j]])
    return np.clip(slack / REACH_FADE_M, 0.0, 1.0)


def nearest_ends(gap, t, joints) -> np.ndarray:
    """(v,) int: for each vertex whose nearest bone is the end bone of a hand, a foot or
    the head, or the upper half of the neck's bone (the jaw hangs below the head
    joint), that end's joint; else -1. gap, t (v, s): from bone_distances."""
    _, first, last = bone_segments(joints)
    nearest = gap.argmin(axis=1)
    jaw = (last[nearest] == HEAD) & (t[np.arange(len(gap)), nearest] >= 0.5)
    return np.where(jaw, HEAD, np.where(last[nearest] < 0, first[nearest], -1))


def own_spheres(distance, index, radii) -> np.ndarray:
    """(v,) int: each vertex's own sphere among its nearest ones (distance, index: (v, k)
    from the k-d tree), the one of least power distance |v - c|^2 - r^2 (step 2). Chosen
    at stop 16 on the skin benchmark's 300 cached rigs: posing violations 161 -> 153,
    L1 0.2153 -> 0.2144 (by |v - c| - r: 155 and 0.2141); the benchmark itself then
    gave 166 -> 160 and 0.212 -> 0.211."""
    return index[np.arange(len(index)), np.argmin(distance ** 2 - radii[index] ** 2, axis=1)]


def vertex_features(vertices, centers, radii, labels, joints, probabilities=None):
    """The skin model's input per vertex, (v, f) float32; how much each vertex may
    follow each joint, (v, 21) float32 in [0, 1], 0 for a joint it may not follow
    (steps 0 to 2); and the reach's fade alone, (v, 21), without the rule of the
    vertex's own sphere; and for each vertex the joint that takes what the fade leaves
    at the edge of the reach (EDGE_FADE), (v,) int, -1 away from that edge.
    probabilities: the segmentation's, for step 0 (or None)."""
    labels = plausible_labels(centers, radii, labels, joints, probabilities)
    deformer = sphere_deformers(centers, labels, joints)
    k = min(NEAREST_SPHERES, len(centers))
    distance, index = cKDTree(centers).query(vertices, k=k, workers=-1)
    distance, index = distance.reshape(len(vertices), k), index.reshape(len(vertices), k)
    gap, t = bone_distances(vertices, joints)
    _, first, last = bone_segments(joints)
    part_gap = _part_distances(gap, first, last)
    reach = part_reach(centers, radii, labels, deformer, joints)
    fade = reach_weights(part_gap, reach)
    own = deformer[own_spheres(distance, index, radii)]
    allowed = NEIGHBOURHOOD[own] & (fade > 0)
    end, rows = nearest_ends(gap, t, joints), np.arange(len(vertices))
    protrusion = ((end >= 0) & ((own == end) | (own == np.asarray(PARENTS)[end]))
                  & (fade[rows, end] < 1) & (part_gap[rows, end] <= reach[end] + REACH_MARGIN_M + PROTRUSION_M))
    allowed[protrusion] = False
    allowed[protrusion, end[protrusion]] = True
    lost = ~allowed.any(axis=1)
    if lost.any():  # no joint near its sphere's in reach: the in-reach joint of its nearest bone
        nearest = first[np.where(fade[lost][:, first] > 0, gap[lost], np.inf).argmin(axis=1)]
        allowed[np.flatnonzero(lost), nearest] = True
    mix = 1.0 / np.maximum(distance, 1e-4) ** 2
    mix /= mix.sum(axis=1, keepdims=True)
    cell = np.arange(len(vertices))[:, None] * N_JOINTS + labels[index]
    label_share = np.bincount(cell.ravel(), mix.ravel(), len(vertices) * N_JOINTS).reshape(-1, N_JOINTS)
    gap = gap / _mean_bone_length(joints)
    features = np.concatenate([np.minimum(gap, 4.0), np.clip(t, -1.0, 2.0), label_share], axis=1)
    follow = np.where(allowed, fade, 0.0)
    follow[protrusion, end[protrusion]] = 1.0
    # at the edge of every reach (a few vertices a scan): the nearest bone that starts at
    # the deformer or above it and fully reaches the vertex (there is one: the root's
    # reach is infinite)
    edge = np.flatnonzero(follow.max(axis=1) < EDGE_FADE)
    above = SUBTREE.T[own[edge]][:, first] & (fade[edge][:, first] >= 1)
    edge_joint = np.full(len(vertices), -1)
    edge_joint[edge] = first[np.where(above, gap[edge], np.inf).argmin(axis=1)]
    return features.astype(np.float32), follow.astype(np.float32), fade, edge_joint


@functools.lru_cache(maxsize=1)
def shipped_model() -> dict:
    """The shipped skin model's arrays (weights/skin.npz), loaded on first use."""
    with np.load(WEIGHTS) as data:
        return {k: data[k] for k in data.files}


def masked_softmax(logits, allowed) -> np.ndarray:
    logits = np.where(allowed, logits, -np.inf)
    logits -= logits.max(axis=1, keepdims=True)
    weights = np.exp(logits)
    return weights / weights.sum(axis=1, keepdims=True)


def skin_weights(vertices, faces, centers, radii, labels, joints, model: dict | None = None,
                 probabilities=None) -> np.ndarray:
    """(v, 21) float32 weights: non-negative, rows summing to 1, at most 4 non-zero.

    vertices (v, 3), centers (n, 3), radii (n,), joints (21, 3): one frame and unit
    (metres); faces (f, 3) or None (point cloud); labels (n,) the spheres' body parts,
    and probabilities (n, 21) the segmentation's for them, if known (step 0).
    """
    features, reach, fade, edge_joint = vertex_features(vertices, centers, radii, labels, joints, probabilities)
    allowed = reach > 0
    logits = np.zeros(allowed.shape, dtype=np.float32)
    several = allowed.sum(axis=1) > 1  # about half the skin may follow one joint only: no model needed
    logits[several] = mlp(model or shipped_model(), features[several])
    weights = _faded(masked_softmax(logits, allowed), reach, edge_joint)
    if faces is None or not len(faces):
        return _top(weights, MAX_INFLUENCES)
    average = _edge_average(len(vertices), faces)
    for _ in range(SMOOTHING_ROUNDS):
        weights = average @ weights
    # the fade again, not only its mask (stop 17, the skin benchmark's 300 cached rigs:
    # posing violations 153 -> 91, L1 0.214 -> 0.236; step 5 then 91 -> 62, L1 0.236)
    weights = _top(_faded(weights, reach, edge_joint), MAX_INFLUENCES)
    loose = loose_vertices(vertices, faces, joints)
    if loose.any():  # within the loose vertices' own reach (a piece far out keeps its own)
        body, stray = np.flatnonzero(~loose), np.flatnonzero(loose)
        _, nearest = cKDTree(vertices[body]).query(vertices[stray], workers=-1)
        taken = weights[body[nearest]] * fade[stray]
        total = taken.sum(axis=1)
        weights[stray[total > 0]] = taken[total > 0] / total[total > 0, None]
    return limb_islands(vertices, faces, weights, joints)


def limb_islands(vertices, faces, weights, joints) -> np.ndarray:
    """Step 6: the weights with each island of an extremity's skin given the weights of
    the nearest skin over the mesh that follows the extremity's limb. An island: a piece
    of the skin that follows no limb (under half its weight on any arm or leg), all of
    it within ISLAND_REACH virtual bones of a hand or toe joint, bordered by the skin
    of one limb only and with no skin of the other side's limb that near."""
    edges = _mesh_edges(faces)
    limbs = SUBTREE[[JOINT_INDEX[root] for _, root in EXTREMITIES]]
    shares = weights @ limbs.T.astype(weights.dtype)
    limb = np.where(shares.max(axis=1) >= 0.5, shares.argmax(axis=1), -1)
    ends, first, last = bone_segments(joints)
    radius = [ISLAND_REACH * np.linalg.norm(np.diff(ends[(first == JOINT_INDEX[tip]) & (last < 0)][0], axis=0))
              for tip, _ in EXTREMITIES]
    near = np.zeros(len(vertices), dtype=bool)
    for (tip, _), r in zip(EXTREMITIES, radius):
        near |= ((vertices - joints[JOINT_INDEX[tip]]) ** 2).sum(axis=1) <= r * r
    free = limb < 0
    if not (near & free).any():
        return weights
    count, piece = _pieces(len(vertices), edges[free[edges[:, 0]] & free[edges[:, 1]]])
    reaches_out = np.zeros(count, dtype=bool)
    reaches_out[piece[free & ~near]] = True
    island = free & ~reaches_out[piece]
    rim = np.concatenate([edges[island[edges[:, 0]] & ~free[edges[:, 1]]],  # (island vertex, limb vertex)
                          edges[island[edges[:, 1]] & ~free[edges[:, 0]]][:, ::-1]])
    borders = np.zeros((count, len(EXTREMITIES)), dtype=bool)
    borders[piece[rim[:, 0]], limb[rim[:, 1]]] = True
    owner = np.where(borders.sum(axis=1) == 1, borders.argmax(axis=1), -1)
    weights, graph = weights.copy(), None
    for x, r in enumerate(radius):
        mine = island & (owner[piece] == x)
        other = np.flatnonzero(limb == (x ^ 1))  # the other side's hand or foot
        if mine.any() and len(other):
            gap, _ = cKDTree(vertices[other]).query(vertices[mine], workers=-1)
            contact = np.zeros(count, dtype=bool)
            contact[piece[np.flatnonzero(mine)[gap < r]]] = True
            mine &= ~contact[piece]
        sources = np.flatnonzero((limb == x) & near)
        if not mine.any() or not len(sources):
            continue
        if graph is None:
            length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1) + 1e-12
            graph = sp.coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2).tocsr()
        distance, _, origin = dijkstra(graph, directed=False, indices=sources, min_only=True, limit=r,
                                       return_predecessors=True)
        fixed = np.flatnonzero(mine & np.isfinite(distance))
        weights[fixed] = weights[origin[fixed]]
    return weights


def _faded(weights, fade, edge_joint) -> np.ndarray:
    """Weights times each joint's fade (step 2), renormalised; but where no joint's fade
    reaches EDGE_FADE, what the fade took goes to the vertex's edge_joint."""
    weights = weights * fade
    total = weights.sum(axis=1, keepdims=True)
    edge = fade.max(axis=1) < EDGE_FADE
    weights[~edge] /= total[~edge]
    weights[edge, edge_joint[edge]] += 1.0 - total[edge, 0]
    return weights


def loose_vertices(vertices, faces, joints) -> np.ndarray:
    """(v,) bool: the vertices of the mesh's loose pieces (step 5), those of its pieces
    (connected over edges, vertices at one position joined: a mesh as given is cut at
    its UV seams) that hold no vertex nearest one of BONE_SAMPLES points along a bone."""
    count, piece = _pieces(len(vertices), _mesh_edges(faces))
    if count > 1:
        same = same_position(vertices)
        count, piece = _pieces(same.max() + 1, _mesh_edges(same[faces]))
        piece = piece[same]
    if count == 1:
        return np.zeros(len(vertices), dtype=bool)
    ends, _, _ = bone_segments(joints)
    t = np.linspace(0.0, 1.0, BONE_SAMPLES)[None, :, None]
    points = ends[:, :1] + t * (ends[:, 1:] - ends[:, :1])
    _, nearest = cKDTree(vertices).query(points.reshape(-1, 3), workers=-1)
    holds = np.zeros(count, dtype=bool)
    holds[piece[nearest]] = True
    return ~holds[piece]


def _mesh_edges(faces) -> np.ndarray:
    """(3f, 2): each face's three edges."""
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def _pieces(n, edges):
    """The number of connected pieces of a graph of n vertices and these edges, and each
    vertex's piece."""
    return connected_components(sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)),
                                directed=False)


def _edge_average(n, faces) -> sp.csr_matrix:
    """(n, n): each vertex's row averages itself and its edge neighbours."""
    rows = np.concatenate([faces[:, [0, 1, 2]].ravel(), faces[:, [1, 2, 0]].ravel(), np.arange(n)])
    cols = np.concatenate([faces[:, [1, 2, 0]].ravel(), faces[:, [0, 1, 2]].ravel(), np.arange(n)])
    adjacency = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    adjacency.data[:] = 1.0  # duplicate edges count once
    return sp.diags(1.0 / np.asarray(adjacency.sum(axis=1)).ravel()) @ adjacency


def _top(weights, count) -> np.ndarray:
    """Keep the `count` largest weights per row, renormalised to sum to 1."""
    weights = weights.copy()
    if weights.shape[1] > count:  # the rest, in any order (a partition, not a sort)
        np.put_along_axis(weights, np.argpartition(-weights, count - 1, axis=1)[:, count:], 0.0, axis=1)
    total = weights.sum(axis=1, keepdims=True)
    return (weights / np.where(total > 0, total, 1.0)).astype(np.float32)
