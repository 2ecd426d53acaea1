"""The 21-joint skeleton: the single source of truth for joint names and parents."""

import numpy as np

JOINT_NAMES = (
    "hips", "spine", "chest", "neck", "head",
    "l_clavicle", "l_shoulder", "l_elbow", "l_hand",
    "l_hip", "l_knee", "l_ankle", "l_toe",
    "r_clavicle", "r_shoulder", "r_elbow", "r_hand",
    "r_hip", "r_knee", "r_ankle", "r_toe",
)

_PARENT_NAMES = {
    "hips": None, "spine": "hips", "chest": "spine", "neck": "chest", "head": "neck",
    "l_clavicle": "chest", "l_shoulder": "l_clavicle", "l_elbow": "l_shoulder",
    "l_hand": "l_elbow", "l_hip": "hips", "l_knee": "l_hip", "l_ankle": "l_knee",
    "l_toe": "l_ankle",
    "r_clavicle": "chest", "r_shoulder": "r_clavicle", "r_elbow": "r_shoulder",
    "r_hand": "r_elbow", "r_hip": "hips", "r_knee": "r_hip", "r_ankle": "r_knee",
    "r_toe": "r_ankle",
}

N_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}
# parent index per joint, -1 for the root
PARENTS = tuple(-1 if _PARENT_NAMES[n] is None else JOINT_INDEX[_PARENT_NAMES[n]]
                for n in JOINT_NAMES)


def _mirror(name: str) -> str:
    if name.startswith("l_"):
        return "r_" + name[2:]
    if name.startswith("r_"):
        return "l_" + name[2:]
    return name


# each joint's children, in skeleton order (the first is the one its bone points to)
CHILDREN = tuple(tuple(c for c, p in enumerate(PARENTS) if p == k) for k in range(N_JOINTS))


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
# parents before children (a joint's depth: how many subtrees hold it)
DEPTH_ORDER = sorted(range(N_JOINTS), key=lambda k: int(SUBTREE[:, k].sum()))


# index of each joint's left/right counterpart (itself on the midline)
MIRROR = tuple(JOINT_INDEX[_mirror(n)] for n in JOINT_NAMES)


def mirror_joints(joints) -> np.ndarray:
    """(21, 3) canonical joints -> their mirror image (x -> -x), left and right names swapped."""
    return np.asarray(joints)[list(MIRROR)] * np.array([-1.0, 1.0, 1.0])


# leaf joints get a virtual bone past them: to the top of the head, the fingertips, the
# toe tips, as this multiple of the bone that leads to them
_LEAF_BONES = (("head", "neck", 1.6), ("l_hand", "l_elbow", 0.7), ("r_hand", "r_elbow", 0.7),
               ("l_toe", "l_ankle", 0.4), ("r_toe", "r_ankle", 0.4))


def bone_segments(joints):
    """The skeleton's bones as segments.

    joints : (21, 3) float
    Returns ends (s, 2, 3) float, start (s,) int and end (s,) int joint indices; a
    virtual leaf bone has end -1.
    """
    starts, ends, first, last = [], [], [], []
    for child, parent in enumerate(PARENTS):
        if parent >= 0:
            starts.append(joints[parent])
            ends.append(joints[child])
            first.append(parent)
            last.append(child)
    for leaf, base, length in _LEAF_BONES:
        i, j = JOINT_INDEX[leaf], JOINT_INDEX[base]
        starts.append(joints[i])
        ends.append(joints[i] + length * (joints[i] - joints[j]))
        first.append(i)
        last.append(-1)
    return np.stack([np.array(starts), np.array(ends)], axis=1), np.array(first), np.array(last)


def bone_directions(joints) -> np.ndarray:
    """(21, 3) unit: each joint's bone, to its first child (the spine for the hips, the
    neck for the chest), or for an end joint along its leaf bone (as bone_segments)."""
    joints = np.asarray(joints, float)
    out = np.empty_like(joints)
    for k in range(len(joints)):
        start, end = (k, CHILDREN[k][0]) if CHILDREN[k] else (PARENTS[k], k)
        direction = joints[end] - joints[start]
        out[k] = direction / max(np.linalg.norm(direction), 1e-12)
    return out


def bone_distances(points, joints):
    """Each point's distance (n, s) to each bone segment of bone_segments (same units
    as the input) and its position t (n, s) along the line of the bone, not clipped
    (0 at the bone's start, 1 at its end)."""
    ends, _, _ = bone_segments(joints)
    a, ab = ends[:, 0], ends[:, 1] - ends[:, 0]
    length2 = np.maximum((ab * ab).sum(1), 1e-12)
    # |p - a - c ab|^2 expanded into (n, 3) @ (3, s) products: no (n, s, 3) arrays
    along = points @ ab.T - (a * ab).sum(1)                     # (p - a) . ab
    t = along / length2
    c = np.clip(t, 0, 1)
    square = (points * points).sum(1)[:, None] - 2 * points @ a.T + (a * a).sum(1)
    return np.sqrt(np.maximum(square - 2 * c * along + c * c * length2, 0.0)), t


def nearest_bone(points, joints):
    """For each point, its nearest bone.

    (It keeps its own (n, s, 3) arithmetic rather than bone_distances': the data
    engine's damage step takes each vertex's bone from it, so a rounding change at a
    joint, where two bones are equally near, would change regenerated datasets.)

    points : (n, 3) float, joints : (21, 3) float
    Returns start (n,) int and end (n,) int joint of that bone (end -1 for a leaf's
    virtual bone) and t (n,) float in [0, 1], the position along it.
    """
    ends, first, last = bone_segments(joints)
    a, ab = ends[:, 0], ends[:, 1] - ends[:, 0]
    t = np.einsum("nsd,sd->ns", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12)
    t = np.clip(t, 0, 1)
    gap = np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)
    best = gap.argmin(axis=1)
    return first[best], last[best], t[np.arange(len(points)), best]


def limb_asymmetry(joints) -> float:
    """Mean |log(left bone / right bone)| over the limbs' bones: about 0.05 for a right
    skeleton, 0.4 and more for one found in a cloud that was upside down."""
    left = [k for k, name in enumerate(JOINT_NAMES) if name.startswith("l_")]
    length = np.linalg.norm(joints - joints[[max(p, 0) for p in PARENTS]], axis=1)
    mirrored = length[list(MIRROR)]
    return float(np.mean(np.abs(np.log(np.maximum(length[left], 1e-9) / np.maximum(mirrored[left], 1e-9)))))


def part_labels(points, joints):
    """(n,) int: the body part (0..20) of each point, the region around joint k.

    A point belongs to its nearest bone, and then to the end of that bone it is nearer
    (a leaf's virtual bone belongs to the leaf). So the region of joint k surrounds k
    along the skeleton, and a hand resting on a thigh does not take the thigh's points.
    """
    start, end, t = nearest_bone(points, joints)
    return np.where((t >= 0.5) & (end >= 0), end, start)
