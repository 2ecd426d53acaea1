"""The 21-joint skeleton: the single source of truth for joint names and parents."""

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


# index of each joint's left/right counterpart (itself on the midline)
MIRROR = tuple(JOINT_INDEX[_mirror(n)] for n in JOINT_NAMES)
