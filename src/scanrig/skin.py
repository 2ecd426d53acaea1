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
   belly in a deep sit), and a part of under min_part_spheres spheres (the stump of a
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
   for its skeleton's size and for its own thickness (reach_cap, reach_size_cap: a
   hand resting on the hips whose label spreads over them), + 1.5 cm
   (reach_margin_m), for the joint and each joint above it; its weight fades out over
   the last 4 cm; where every such joint's fade is under edge_fade, what the fade
   takes goes to the nearest-boned joint above the deformer that fully reaches the
   vertex (a clasped hand's skin given the other hand's label would otherwise follow
   that arm wholly). A joint placed far off (an ankle on the
   other foot) would otherwise drag skin that lies nowhere near its bones, and a
   waist sphere labelled as the thigh would let the thigh drag the waist. But skin
   nearest the end bone of a hand, a toe or the head (or the upper half of the neck's
   bone: the jaw; or the foot's bone, or past the end of the shin's: a shoe's sole and
   heel), on a sphere of that end or of the joint above it, where the end's reach
   fades, follows the end alone, up to protrusion_limits past its reach and the reach
   of each joint above it (protrusion_m for a hand, worn_protrusion_m for the head and
   the feet): a thumb, a nose or a chin is too thin or sticks out too far to hold
   spheres, hair, a hat or a shoe stands out farther than any bare body, and the
   joint two above (the shoulder, the chest, the thigh), whose reach is the upper
   arm's, the trunk's or the thigh's, took it, so that it tore away when the elbow,
   the neck or the knee bent.
   (Step 6 lets fingers, which hold no spheres, follow their arm past that reach.)
3. Within those, a small learned model (`scanrig train skin`, weights/skin.onnx) gives
   the weights from where the vertex lies along and away from each bone and from the
   labels of its nearest spheres: it learns how wide each joint's blend is on real
   bodies (anny's artist-made weights), which no fixed falloff gets right.
4. On meshes, the weights are smoothed over the surface at smoothing_m (1 cm), the same
   length on a coarse game mesh as on a scan of millions of faces (`smoothed`): the
   model's weights jump where a vertex's nearest spheres or its own sphere change,
   and a jump between neighbouring vertices stretches the edge between them when the
   two joints turn apart (a walk's swinging arms tore the side of the chest). Then
   step 2's fade is applied again (the smoothing would carry a part's weight back out
   to the edge of its reach), and the 4 largest weights are kept and renormalised.
5. A loose piece of a mesh, one that holds none of the skin nearest any bone (a shoe
   sole, a strap or a scrap of hair that the loader keeps beside the body), takes the
   weights of the body's skin nearest it, within its own reach: its own nearest sphere
   may be another limb's (a right shoe against the left shin of crossed legs).
6. On meshes, an island of a hand's or foot's skin that follows no limb takes the
   weights of the nearest skin over the mesh that follows that limb: fingers resting
   on the thigh hold no spheres of their own (too thin), so their own sphere is the
   thigh's and they would stay on the hips when the arm moves. Not where the other
   hand or foot is near (clasped hands), whose labels cannot be told apart.
7. On meshes, a small piece (under rigid_piece_size mean bone lengths across: an eye,
   a button, a buckle, a pouch on the belt) takes its vertices' mean weights and moves
   as one: blended across it, it would stretch between two joints (a pouch between the
   hips and the thigh tore as the thigh swung).
"""
from __future__ import annotations

import dataclasses
import functools
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from .geometry import face_edges, grid_cells, same_position
from .runtime import threads
from .skeleton import DEPTH_ORDER, JOINT_INDEX, N_JOINTS, PARENTS, SUBTREE, bone_distances, bone_segments

WEIGHTS = Path(__file__).parent / "weights" / "skin.onnx"
CAPS = Path(__file__).parent / "weights" / "skin_caps.json"
TRUNK = [JOINT_INDEX[name] for name in ("hips", "spine", "chest")]
SPINE = JOINT_INDEX["spine"]  # step 0: its limit is its cap alone, not its median
HEAD = JOINT_INDEX["head"]
HANDS = [JOINT_INDEX["l_hand"], JOINT_INDEX["r_hand"]]  # step 2: their protrusions are held closer
ANKLES = [JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]  # step 2: a foot's end reaches up to its ankle
# step 6: the extremities (their joint, the limb's first joint; left before right)
EXTREMITIES = (("l_hand", "l_shoulder"), ("r_hand", "r_shoulder"), ("l_toe", "l_hip"), ("r_toe", "r_hip"))
VERTEX_BLOCK = 32_768  # vertices worked out at a time where each vertex's weights are its own (_by_blocks)


@functools.lru_cache(maxsize=1)
def shipped_caps() -> dict:
    """The per-part caps (weights/skin_caps.json, written by tools/part_sizes.py): each
    a (21,) read-only array in JOINT_NAMES order, the root's reach infinite."""
    data = json.loads(CAPS.read_text())
    caps = {}
    for name in ("part_size_cap", "reach_cap", "reach_size_cap"):
        cap = np.array([np.inf if c is None else c for c in data[name]], float)
        cap.flags.writeable = False
        caps[name] = cap
    return caps


@dataclasses.dataclass
class SkinOptions:
    """The skinning's settings, by the step of the module's docstring that uses them.
    docs/MODEL_CARD.md ("Skin settings") gives the benchmark figures each was chosen by."""
    unlimited: tuple = ("hips", "chest")  # step 0: the parts that keep every label
    max_influences: int = 4          # step 4: joints kept per vertex
    nearest_spheres: int = 8         # step 2: the spheres a vertex's own is chosen among (and the model's labels)
    smoothing_m: float = 0.01        # step 4: the smoothing's length over the surface (metres)
    part_size_factor: float = 1.2    # step 0: a part's limit, this times its spheres' median size ...
    part_size_margin_m: float = 0.01  # ... plus this (metres)
    min_part_spheres: int = 4        # step 0: a part of fewer spheres gives them all up
    relabel_neighbours: int = 5      # step 0: the kept neighbours an out sphere takes its label from
    far_factor: float = 1.6          # step 0: this far out of its part, only a label the sphere fits
    near_factor: float = 1.05        # step 0: this little out, the segmentation's probabilities weigh the votes
    reach_margin_m: float = 0.015    # step 2: a vertex follows a joint this far past its part's reach
    reach_fade_m: float = 0.04       # step 2: over this much before that, the weight fades out
    reach_fit_factor: float = 1.0    # step 2: a part's reach counts its spheres within this of its limit
    protrusion_m: float = 0.025      # step 2: how far past a hand's reach a protrusion follows it (a thumb) ...
    worn_protrusion_m: float = 0.10  # ... and past the head's or a foot's (hair, a hat, a shoe)
    edge_fade: float = 0.5           # step 2: where every joint's fade is under this, the fade's loss goes up
    bone_samples: int = 8            # step 5: points along each bone that mark the body's pieces
    island_reach: float = 1.5        # step 6: an island lies within this many virtual bones of its joint
    rigid_piece_size: float = 0.7    # step 7: a piece under this many mean bone lengths across moves as one
    # the per-part caps (in mean bone lengths, and for reach_size_cap in the part's
    # median sphere size): the 99th percentile over the training bodies
    part_size_cap: np.ndarray = dataclasses.field(default_factory=lambda: shipped_caps()["part_size_cap"])
    reach_cap: np.ndarray = dataclasses.field(default_factory=lambda: shipped_caps()["reach_cap"])
    reach_size_cap: np.ndarray = dataclasses.field(default_factory=lambda: shipped_caps()["reach_size_cap"])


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


def part_sizes(gap, radii, labels, joints, options: SkinOptions | None = None):
    """Each sphere's size in every part, (n, 21): its distance to the part's bones plus
    its radius; and each part's limit, (21,): part_size_factor x the median size of
    the spheres labelled with it (at most part_size_cap mean bone lengths; the spine's:
    that cap), + part_size_margin_m (infinite for the hips and chest, which take any
    sphere, and for labels no sphere has; 0 for a part of under min_part_spheres).
    gap (n, s): the spheres' distances to the bones of bone_segments."""
    options = options or SkinOptions()
    sizes = np.stack([np.where(bones, gap, np.inf).min(axis=1) for bones in
                      _part_bones(np.arange(N_JOINTS), joints)], axis=1) + radii[:, None]
    size = sizes[np.arange(len(labels)), labels]
    limit = np.full(N_JOINTS, np.inf)
    most = options.part_size_cap * _mean_bone_length(joints)
    count = np.bincount(labels, minlength=N_JOINTS)
    for part in np.setdiff1d(labels, [JOINT_INDEX[name] for name in options.unlimited]):
        median = most[part] if part == SPINE else min(np.median(size[labels == part]), most[part])
        limit[part] = options.part_size_factor * median + options.part_size_margin_m if count[part] >= options.min_part_spheres else 0.0
    return sizes, limit


def plausible_labels(centers, radii, labels, joints, probabilities=None, options: SkinOptions | None = None) -> np.ndarray:
    """(n,) int: the spheres' labels with those out of their part relabelled (step 0):
    each takes the label most of its nearest kept spheres have among the labels it
    would be in, else the label of its nearest kept trunk sphere. (A web of clothing
    between a forearm and the belly lies among forearm spheres, out of the forearm.)
    probabilities (n, 21): the segmentation's, if known; a sphere within near_factor
    of its limit weighs its neighbours' votes by them."""
    options = options or SkinOptions()
    sizes, limit = part_sizes(bone_distances(centers, joints)[0], radii, labels, joints, options)
    size = sizes[np.arange(len(labels)), labels]
    out = size > limit[labels]
    if not out.any() or out.all():
        return labels
    kept = np.flatnonzero(~out)
    k = min(options.relabel_neighbours, len(kept))
    _, index = cKDTree(centers[kept]).query(centers[out], k=k)
    votes = labels[kept][index.reshape(-1, k)]
    fits = sizes[out] <= limit
    far = (size > options.far_factor * limit[labels])[out]
    near = (size <= options.near_factor * limit[labels])[out] & (probabilities is not None)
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


def part_reach(centers, radii, labels, deformer, joints, options: SkinOptions | None = None) -> np.ndarray:
    """(21,) metres: how far each joint's part reaches from its bones (_part_distances):
    the largest distance plus radius of the spheres that follow the joint or one below
    it and fit their own part (size within reach_fit_factor x its limit, part_sizes; a
    part none of whose spheres fit takes them all), at most reach_cap mean bone
    lengths and reach_size_cap times the median size of the part's spheres
    (part_medians). The root's is infinite (it moves everything). A sphere out of its
    part that kept its label (its neighbours have it) would stretch the reach over skin
    that does not follow the part: a waist sphere labelled as the thigh. (Tried and
    dropped: only the spheres that sit on the part's bones; that reach falls 2 to 9 cm
    short of anny's blends.)"""
    options = options or SkinOptions()
    _, first, last = bone_segments(joints)
    gap = bone_distances(centers, joints)[0]
    size = _part_distances(gap, first, last) + radii[:, None]
    own, limit = part_sizes(gap, radii, labels, joints, options)
    own = own[np.arange(len(labels)), labels]
    fits = own <= options.reach_fit_factor * limit[labels]
    reach = np.full(N_JOINTS, np.inf)
    for j in range(N_JOINTS):
        if PARENTS[j] >= 0:
            mine = SUBTREE[j][deformer]
            if (mine & fits).any():
                mine &= fits
            reach[j] = size[mine, j].max() if mine.any() else 0.0
    median = part_medians(own, labels, options)
    most = np.where(np.isnan(median), np.inf, options.reach_size_cap * median)
    return np.minimum(reach, np.minimum(options.reach_cap * _mean_bone_length(joints), most))


def part_medians(size, labels, options: SkinOptions | None = None) -> np.ndarray:
    """(21,): the median size of each part's spheres (size (n,): each sphere's in its
    own part, part_sizes), NaN for a part of under min_part_spheres."""
    options = options or SkinOptions()
    count = np.bincount(labels, minlength=N_JOINTS)
    return np.array([np.median(size[labels == k]) if count[k] >= options.min_part_spheres else np.nan
                     for k in range(N_JOINTS)])


def reach_slack(part_gap, reach, options: SkinOptions | None = None) -> np.ndarray:
    """(v, 21) metres: how far inside each joint's part's reach + reach_margin_m each
    vertex lies (negative: outside it); for the joint and each of its ancestors, the
    least. part_gap (v, 21): the vertices' distances to each part's bones
    (_part_distances), metres."""
    options = options or SkinOptions()
    slack = reach + options.reach_margin_m - part_gap
    for j in DEPTH_ORDER:  # parents first
        if PARENTS[j] >= 0:
            slack[:, j] = np.minimum(slack[:, j], slack[:, PARENTS[j]])
    return slack


def reach_weights(slack, options: SkinOptions | None = None) -> np.ndarray:
    """(v, 21) in [0, 1]: how much each joint's turn may move each vertex (step 2's
    reach): 1 up to reach_fade_m inside its reach_slack, falling linearly to 0 at 0."""
    options = options or SkinOptions()
    return np.clip(slack / options.reach_fade_m, 0.0, 1.0)


def nearest_ends(gap, t, joints) -> np.ndarray:
    """(v,) int: for each vertex whose nearest bone is the end bone of a hand, a toe or
    the head, or the upper half of the neck's bone (the jaw hangs below the head
    joint), that end's joint; for one nearest the foot's bone or past the end of the
    shin's (a shoe's sole and heel, under and behind the ankle), the ankle; else -1.
    gap, t (v, s): from bone_distances."""
    _, first, last = bone_segments(joints)
    nearest = gap.argmin(axis=1)
    along = t[np.arange(len(gap)), nearest]
    start, end = first[nearest], last[nearest]
    jaw = (end == HEAD) & (along >= 0.5)
    heel = np.isin(end, ANKLES) & (along >= 1)
    return np.select([jaw, heel, np.isin(start, ANKLES) | (end < 0)], [HEAD, end, start], -1)


def protrusion_limits(end, options: SkinOptions | None = None) -> np.ndarray:
    """(v,) metres: how far past the reach of its end (nearest_ends) each vertex may
    lie and still follow the end (step 2), 0 where it is nearest none: a hand's
    protrusions (a thumb) are its own, but a hand resting on the thigh would take the
    thigh's skin farther out; the head and the feet wear what stands out farther (a
    hair bun, a hat, a shoe's sole)."""
    options = options or SkinOptions()
    limit = np.where(np.isin(end, HANDS), options.protrusion_m, options.worn_protrusion_m)
    return np.where(end >= 0, limit, 0.0)


def own_spheres(distance, index, radii) -> np.ndarray:
    """(v,) int: each vertex's own sphere among its nearest ones (distance, index: (v, k)
    from the k-d tree), the one of least power distance |v - c|^2 - r^2 (step 2; see
    docs/MODEL_CARD.md, "Skin settings")."""
    return index[np.arange(len(index)), np.argmin(distance ** 2 - radii[index] ** 2, axis=1)]


def vertex_features(vertices, centers, radii, labels, joints, probabilities=None, options: SkinOptions | None = None):
    """The skin model's input per vertex, (v, f) float32; how much each vertex may
    follow each joint, (v, 21) float32 in [0, 1], 0 for a joint it may not follow
    (steps 0 to 2); and the reach's fade alone, (v, 21), without the rule of the
    vertex's own sphere; and for each vertex the joint that takes what the fade leaves
    at the edge of the reach (edge_fade), (v,) int, -1 away from that edge.
    probabilities: the segmentation's, for step 0 (or None)."""
    spheres = _SphereParts(centers, radii, labels, joints, probabilities, options or SkinOptions())
    return _by_blocks(spheres.vertex_features, vertices)


def _by_blocks(function, *arrays):
    """function(*arrays) worked out VERTEX_BLOCK rows at a time, its answers joined: for
    the steps where each vertex's answer is its own, whose (block, 21) arrays then stay
    in the processor's cache (on 854k vertices steps 0 to 3 took 4.6 s at once, 3.3 s
    by blocks)."""
    starts = range(0, max(len(arrays[0]), 1), VERTEX_BLOCK)  # one block, if empty
    work = [tuple(a[start:start + VERTEX_BLOCK] for a in arrays) for start in starts]
    workers = min(len(work), threads())
    if workers > 1:  # numpy leaves the GIL in each block's big steps: the blocks share the cores
        with ThreadPoolExecutor(workers) as pool:
            blocks = list(pool.map(lambda block: function(*block), work))
    else:
        blocks = [function(*block) for block in work]
    if not isinstance(blocks[0], tuple):
        return np.concatenate(blocks)
    return tuple(np.concatenate(parts) for parts in zip(*blocks))


class _SphereParts:
    """What the vertices' features need of the spheres (steps 0 to 2): their plausible
    labels, their deformers, each part's reach and the spheres' k-d tree."""

    def __init__(self, centers, radii, labels, joints, probabilities, options: SkinOptions):
        self.radii, self.joints, self.options = radii, joints, options
        self.labels = plausible_labels(centers, radii, labels, joints, probabilities, options)
        self.deformer = sphere_deformers(centers, self.labels, joints)
        self.reach = part_reach(centers, radii, self.labels, self.deformer, joints, options)
        self.tree = cKDTree(centers)
        self.k = min(options.nearest_spheres, len(centers))

    def vertex_features(self, vertices):
        """vertex_features's four answers for these vertices."""
        options, joints, radii, labels, k = self.options, self.joints, self.radii, self.labels, self.k
        distance, index = self.tree.query(vertices, k=k, workers=-1)
        distance, index = distance.reshape(len(vertices), k), index.reshape(len(vertices), k)
        gap, t = bone_distances(vertices, joints)
        _, first, last = bone_segments(joints)
        part_gap = _part_distances(gap, first, last)
        slack = reach_slack(part_gap, self.reach, options)
        fade = reach_weights(slack, options)
        own = self.deformer[own_spheres(distance, index, radii)]
        allowed = NEIGHBOURHOOD[own] & (fade > 0)
        end, rows = nearest_ends(gap, t, joints), np.arange(len(vertices))
        protrusion = ((end >= 0) & ((own == end) | (own == np.asarray(PARENTS)[end]))
                      & (fade[rows, end] < 1) & (slack[rows, end] >= -protrusion_limits(end, options)))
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
        features = np.concatenate([np.minimum(gap, 4.0), np.clip(t, -1.0, 2.0), label_share], axis=1,
                                  dtype=np.float32)
        follow = np.where(allowed, fade, 0.0)
        follow[protrusion, end[protrusion]] = 1.0
        # at the edge of every reach (a few vertices a scan): the nearest bone that starts at
        # the deformer or above it and fully reaches the vertex (there is one: the root's
        # reach is infinite)
        edge = np.flatnonzero(follow.max(axis=1) < options.edge_fade)
        above = SUBTREE.T[own[edge]][:, first] & (fade[edge][:, first] >= 1)
        edge_joint = np.full(len(vertices), -1)
        edge_joint[edge] = first[np.where(above, gap[edge], np.inf).argmin(axis=1)]
        return features, follow.astype(np.float32), fade, edge_joint

    def first_weights(self, vertices, model=None):
        """Steps 0 to 3 for these vertices: the weights (v, 21), how much each vertex may
        follow each joint and the joint at the edge of its reach (vertex_features)."""
        features, reach, _, edge_joint = self.vertex_features(vertices)
        allowed = reach > 0
        logits = np.zeros(allowed.shape, dtype=np.float32)
        several = allowed.sum(axis=1) > 1  # about half the skin may follow one joint only: no model needed
        if several.any():
            logits[several] = (model or shipped_model())(features[several])
        return _faded(masked_softmax(logits, allowed), reach, edge_joint, self.options.edge_fade), reach, edge_joint


@functools.lru_cache(maxsize=1)
def shipped_model():
    """The shipped skin model (weights/skin.onnx, a runtime.Network), loaded on first use."""
    from .runtime import Network

    return Network(WEIGHTS)


def masked_softmax(logits, allowed) -> np.ndarray:
    logits = np.where(allowed, logits, -np.inf)
    logits -= logits.max(axis=1, keepdims=True)
    weights = np.exp(logits)
    return weights / weights.sum(axis=1, keepdims=True)


def skin_weights(vertices, faces, centers, radii, labels, joints, model=None,
                 probabilities=None, options: SkinOptions | None = None) -> np.ndarray:
    """(v, 21) float32 weights: non-negative, rows summing to 1, at most 4 non-zero.

    vertices (v, 3), centers (n, 3), radii (n,), joints (21, 3): one frame and unit
    (metres); faces (f, 3) or None (point cloud); labels (n,) the spheres' body parts,
    and probabilities (n, 21) the segmentation's for them, if known (step 0).
    """
    options = options or SkinOptions()
    spheres = _SphereParts(centers, radii, labels, joints, probabilities, options)
    weights, reach, edge_joint = _by_blocks(lambda v: spheres.first_weights(v, model), vertices)
    if faces is None or not len(faces):
        return _by_blocks(lambda w: _top(w, options.max_influences), weights)
    edges = face_edges(faces)
    weights = smoothed(vertices, faces, weights, options.smoothing_m, edges)
    # the fade again, not only its mask (the smoothing carries a part back out)
    weights = _by_blocks(lambda w, r, e: _top(_faded(w, r, e, options.edge_fade), options.max_influences),
                         weights, reach, edge_joint)
    pieces = _welded_pieces(vertices, faces, edges)
    loose = loose_vertices(vertices, faces, joints, options, pieces)
    if loose.any():  # within the loose vertices' own reach (a piece far out keeps its own)
        body, stray = np.flatnonzero(~loose), np.flatnonzero(loose)
        _, nearest = cKDTree(vertices[body]).query(vertices[stray], workers=-1)
        taken = weights[body[nearest]] * _by_blocks(spheres.vertex_features, vertices[stray])[2]  # their fade
        total = taken.sum(axis=1)
        weights[stray[total > 0]] = taken[total > 0] / total[total > 0, None]
    weights = limb_islands(vertices, faces, weights, joints, options, edges)
    return rigid_pieces(vertices, weights, joints, pieces, options)


def limb_islands(vertices, faces, weights, joints, options: SkinOptions | None = None, edges=None) -> np.ndarray:
    """Step 6: the weights with each island of an extremity's skin given the weights of
    the nearest skin over the mesh that follows the extremity's limb. An island: a piece
    of the skin that follows no limb (under half its weight on any arm or leg), all of
    it within island_reach virtual bones of a hand or toe joint, bordered by the skin
    of one limb only and with no skin of the other side's limb that near. edges:
    face_edges(faces), if known.

    Only the mesh around the extremities is worked on (on a scan of millions of faces
    most of it is trunk, which follows no limb either): an island, the skin that touches
    it and every way over the surface or through the air that it may take its weights
    across lie within twice the reach of a hand or toe joint."""
    options = options or SkinOptions()
    edges = face_edges(faces) if edges is None else edges
    limbs = SUBTREE[[JOINT_INDEX[root] for _, root in EXTREMITIES]]
    shares = weights @ limbs.T.astype(weights.dtype)
    limb = np.where(shares.max(axis=1) >= 0.5, shares.argmax(axis=1), -1)
    ends, first, last = bone_segments(joints)
    radius = [options.island_reach * np.linalg.norm(np.diff(ends[(first == JOINT_INDEX[tip]) & (last < 0)][0], axis=0))
              for tip, _ in EXTREMITIES]
    near, around = np.zeros(len(vertices), dtype=bool), np.zeros(len(vertices), dtype=bool)
    for (tip, _), r in zip(EXTREMITIES, radius):
        gap = ((vertices - joints[JOINT_INDEX[tip]]) ** 2).sum(axis=1)
        near |= gap <= r * r
        around |= gap <= (r + max(radius)) ** 2
    free = limb < 0
    if not (near & free).any():
        return weights
    edges = edges[around[edges[:, 0]] | around[edges[:, 1]]]
    # the pieces of free skin near the extremities: one with free skin beyond them reaches out
    inner = free & near
    count, piece = _pieces(len(vertices), edges[inner[edges[:, 0]] & inner[edges[:, 1]]])
    reaches_out = np.zeros(count, dtype=bool)
    for a, b in ((0, 1), (1, 0)):
        reaches_out[piece[edges[inner[edges[:, a]] & free[edges[:, b]] & ~near[edges[:, b]], a]]] = True
    island = inner & ~reaches_out[piece]
    rim = np.concatenate([edges[island[edges[:, 0]] & ~free[edges[:, 1]]],  # (island vertex, limb vertex)
                          edges[island[edges[:, 1]] & ~free[edges[:, 0]]][:, ::-1]])
    borders = np.zeros((count, len(EXTREMITIES)), dtype=bool)
    borders[piece[rim[:, 0]], limb[rim[:, 1]]] = True
    owner = np.where(borders.sum(axis=1) == 1, borders.argmax(axis=1), -1)
    weights, graph = weights.copy(), None
    for x, r in enumerate(radius):
        mine = island & (owner[piece] == x)
        other = np.flatnonzero((limb == (x ^ 1)) & around)  # the other side's hand or foot
        if mine.any() and len(other):
            gap, _ = cKDTree(vertices[other]).query(vertices[mine], distance_upper_bound=r, workers=-1)
            contact = np.zeros(count, dtype=bool)
            contact[piece[np.flatnonzero(mine)[gap < r]]] = True
            mine &= ~contact[piece]
        sources = np.flatnonzero((limb == x) & near)
        if not mine.any() or not len(sources):
            continue
        if graph is None:
            step = np.take(vertices, edges[:, 0], axis=0) - np.take(vertices, edges[:, 1], axis=0)
            length = np.sqrt(np.einsum("ij,ij->i", step, step)) + 1e-12
            graph = sp.coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2).tocsr()
        distance, _, origin = dijkstra(graph, directed=False, indices=sources, min_only=True, limit=r,
                                       return_predecessors=True)
        fixed = np.flatnonzero(mine & np.isfinite(distance))
        weights[fixed] = weights[origin[fixed]]
    return weights


def _faded(weights, fade, edge_joint, edge_fade: float) -> np.ndarray:
    """Weights times each joint's fade (step 2), renormalised; but where no joint's fade
    reaches edge_fade, what the fade took goes to the vertex's edge_joint."""
    weights = weights * fade
    total = weights.sum(axis=1, keepdims=True)
    edge = fade.max(axis=1) < edge_fade
    weights[~edge] /= total[~edge]
    weights[edge, edge_joint[edge]] += 1.0 - total[edge, 0]
    return weights


def loose_vertices(vertices, faces, joints, options: SkinOptions | None = None, pieces=None) -> np.ndarray:
    """(v,) bool: the vertices of the mesh's loose pieces (step 5), those of its pieces
    (connected over edges, vertices at one position joined: a mesh as given is cut at
    its UV seams) that hold no vertex nearest one of bone_samples points along a bone.
    pieces: _welded_pieces(vertices, faces), if known."""
    options = options or SkinOptions()
    count, piece = _welded_pieces(vertices, faces) if pieces is None else pieces
    if count == 1:
        return np.zeros(len(vertices), dtype=bool)
    ends, _, _ = bone_segments(joints)
    t = np.linspace(0.0, 1.0, options.bone_samples)[None, :, None]
    points = ends[:, :1] + t * (ends[:, 1:] - ends[:, :1])
    _, nearest = cKDTree(vertices).query(points.reshape(-1, 3), workers=-1)
    holds = np.zeros(count, dtype=bool)
    holds[piece[nearest]] = True
    return ~holds[piece]


def rigid_pieces(vertices, weights, joints, pieces, options: SkinOptions | None = None) -> np.ndarray:
    """Step 7: the weights with each small piece of the mesh (pieces: _welded_pieces;
    under rigid_piece_size mean bone lengths across its bounding box) given its
    vertices' mean weights, so that it moves as one."""
    options = options or SkinOptions()
    count, piece = pieces
    if count == 1:
        return weights
    low, high = np.full((count, 3), np.inf), np.full((count, 3), -np.inf)
    np.minimum.at(low, piece, vertices)
    np.maximum.at(high, piece, vertices)
    small = (np.linalg.norm(high - low, axis=1) < options.rigid_piece_size * _mean_bone_length(joints))[piece]
    if not small.any():
        return weights
    mean = np.zeros((count, weights.shape[1]))
    np.add.at(mean, piece[small], weights[small])
    weights = weights.copy()
    weights[small] = _top(mean[piece[small]], options.max_influences)
    return weights


def _welded_pieces(vertices, faces, edges=None):
    """The mesh's pieces, connected over edges with the vertices at one position joined
    (a mesh as given is cut at its UV seams): their number and each vertex's piece.
    edges: face_edges(faces), if known."""
    count, piece = _pieces(len(vertices), (face_edges(faces) if edges is None else edges)[:2 * len(faces)])
    if count > 1:
        same = same_position(vertices)
        count, piece = _pieces(same.max() + 1, face_edges(same[faces])[:2 * len(faces)])
        piece = piece[same]
    return count, piece


def _pieces(n, edges):
    """The number of connected pieces of a graph of n vertices and these edges, and each
    vertex's piece."""
    graph = sp.csr_matrix((np.ones(len(edges), np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)


def smoothed(vertices, faces, weights, length, edges=None) -> np.ndarray:
    """Step 4's smoothing: weights (v, k) of a mesh's vertices smoothed over its surface
    at `length` (metres) whatever its resolution: the screened Poisson equation
    (I + length^2 L) W' = W, L the Laplacian of the surface's graph with edges weighted
    1/edge length^2. It is solved on clusters one length across (the vertices of one
    cell of a grid that the mesh's edges join within it: on a coarse mesh each vertex is
    its own), so the system stays small for a mesh of millions of faces, and brought
    back to each vertex by a Gaussian over its own cluster and the clusters next to it.
    Averaging over the mesh's edges instead smooths a fine mesh too little and a
    coarse one too much. edges: face_edges(faces), if known."""
    n = len(vertices)
    edges = face_edges(faces) if edges is None else edges
    cell, _ = grid_cells(vertices - vertices.min(axis=0), length)
    within = cell[edges[:, 0]] == cell[edges[:, 1]]
    joins = within.copy()  # a face's third edge joins nothing new where its first two are within
    joins[2 * len(faces):] &= ~(within[:len(faces)] & within[len(faces):2 * len(faces)])
    count, cluster = _pieces(n, edges[joins])
    member = sp.csr_matrix((np.ones(n), (np.arange(n), cluster)), shape=(n, count))
    size = np.bincount(cluster, minlength=count)[:, None]
    centroid = (member.T @ vertices) / size
    across = cluster[edges[~within]].astype(np.int64)  # the pairs' keys reach count^2
    key = np.unique(np.minimum(across[:, 0], across[:, 1]) * count + np.maximum(across[:, 0], across[:, 1]))
    first, second = key // count, key % count
    gap = np.linalg.norm(centroid[first] - centroid[second], axis=1)
    link = (length / np.maximum(gap, 0.5 * length)) ** 2  # clusters closer than half a cell: as if half
    graph = sp.coo_matrix((np.r_[link, link], (np.r_[first, second], np.r_[second, first])), shape=(count, count))
    graph = graph.tocsc()
    system = sp.diags(1.0 + np.asarray(graph.sum(axis=1)).ravel()) - graph
    # symmetric: an ordering of A + A^T and diagonal pivots factor it in about 3/4 of the time
    lu = splu(system.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    smooth = lu.solve((member.T @ weights.astype(np.float64)) / size)
    near = (member @ (graph != 0) + member).tocsr()  # each vertex's cluster and the clusters next to it
    centroid = centroid.astype(np.float32)

    def back(index, points):  # these vertices' Gaussian over their clusters (each row its own)
        rows = near[index[0]:index[-1] + 1] if len(index) else near[:0]
        offset = np.repeat(points, np.diff(rows.indptr), axis=0) - np.take(centroid, rows.indices, axis=0)
        kernel = np.exp(np.einsum("ij,ij->i", offset, offset) * np.float32(-0.5 / length ** 2))
        kernel = sp.csr_matrix((kernel, rows.indices, rows.indptr), shape=rows.shape)
        return (kernel @ smooth) / np.asarray(kernel.sum(axis=1))

    return _by_blocks(back, np.arange(n), vertices.astype(np.float32))


def _top(weights, count) -> np.ndarray:
    """Keep the `count` largest weights per row, renormalised to sum to 1."""
    weights = weights.copy()
    if weights.shape[1] > count:  # the rest, in any order (a partition, not a sort)
        np.put_along_axis(weights, np.argpartition(-weights, count - 1, axis=1)[:, count:], 0.0, axis=1)
    total = weights.sum(axis=1, keepdims=True)
    return (weights / np.where(total > 0, total, 1.0)).astype(np.float32)
