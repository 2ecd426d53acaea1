"""`scanrig animate RIG.glb MOTION.bvh -o OUT.glb`: retarget a BVH clip onto a rig.

Retargeting by bones and frames: in every frame the torso's joints (hips, spine,
chest) turn as the clip's torso turns from the clip's rest pose (a frame of bone and
body line together, so its twist carries over), and the neck and head by the clip's
own turn relative to the chest; every other joint turns so that its bone points where
the clip's bone points, by the smallest turn from where its parent put it; bone
lengths stay the rig's own. The clip is turned upright (its up axis found from its
first frame: BVH is mostly Y-up, MakeHuman's Z-up) and to face +Z; the hips path is
scaled by the ratio of hip heights. Clips ship in `scanrig/motions/`.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .bvh import Motion, read_bvh, read_bvh_transforms
from .geometry import face_edges, rotation_between, unit
from .skeleton import CHILDREN, JOINT_INDEX, JOINT_NAMES, PARENTS

MOTIONS = Path(__file__).parent / "motions"


@dataclasses.dataclass
class RigFile:
    """What animate needs from a rigged GLB: its document, each joint's rest transform
    (21, 4, 4) in the file's frame (the inverse of its inverse bind matrix), the maps
    (4, 4) from that frame to upright metres and to the input's frame and units (from
    the scene's extras), and the joint nodes in skeleton order."""
    document: object
    bind: np.ndarray
    to_upright: np.ndarray
    to_input: np.ndarray
    joint_nodes: list

    @property
    def joints(self) -> np.ndarray:
        """(21, 3) the rest joints in the file's frame."""
        return self.bind[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """(21, 3, 3) the joints' rest rotations in the file's frame."""
        return self.bind[:, :3, :3]

    def upright_joints(self) -> np.ndarray:
        """(21, 3) the rest joints in upright metres."""
        return self.joints @ self.to_upright[:3, :3].T + self.to_upright[:3, 3]

    def turn(self) -> np.ndarray:
        """(3, 3) the file's frame -> upright, without its scale."""
        return self.to_upright[:3, :3] / np.cbrt(np.linalg.det(self.to_upright[:3, :3]))


def load_rig_glb(path) -> RigFile:
    import pygltflib

    from .export import BONE_NAMES
    from .export.glb import bone_name_list

    document = pygltflib.GLTF2().load(str(path))
    if not document.skins:
        raise ValueError("not a skinned glTF (no skin)")
    skin = document.skins[0]
    joint_nodes = list(skin.joints)
    names = [document.nodes[i].name for i in joint_nodes]
    if not any(names == bone_name_list(standard) for standard in BONE_NAMES):
        raise ValueError("not a scanrig rig (its skin's joints are not the 21 scanrig joints)")
    bind = np.linalg.inv(accessor_array(document, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1))
    extras = (document.scenes[document.scene or 0].extras or {}).get("scanrig", {})
    maps = [np.array(extras.get(key, np.eye(4).reshape(-1)), float).reshape(4, 4).T
            for key in ("to_upright", "to_input")]
    return RigFile(document, bind.astype(float), *maps, joint_nodes)


def _upright(positions) -> np.ndarray:
    """(3, 3): the turn that takes a clip's up axis to +Y. BVH is mostly Y-up, but
    MakeHuman's are Z-up: up is the axis along which the head stands farthest from
    the ankles in the first frame."""
    j = JOINT_INDEX
    first = positions[0]
    rise = first[j["head"]] - (first[j["l_ankle"]] + first[j["r_ankle"]]) / 2
    axis = np.zeros(3)
    k = int(np.argmax(np.abs(rise)))
    axis[k] = np.sign(rise[k])
    return rotation_between(axis, [0.0, 1.0, 0.0])


def _facing_yaw(positions) -> np.ndarray:
    """(3, 3): the turn about +Y that makes a clip's first frame face +Z."""
    j = JOINT_INDEX
    first = positions[0]
    left = first[j["l_hip"]] - first[j["r_hip"]] + first[j["l_shoulder"]] - first[j["r_shoulder"]]
    left[1] = 0.0
    return rotation_between(unit(left), [1.0, 0.0, 0.0])


# The torso's joints turn as whole frames: the bone to their main child, and the body's
# left (the hip line, the shoulder line, or both for the spine between them) as the
# second axis, so that the clip's twist about the spine carries over. Their child
# directions alone cannot say it: clips often put the shoulders at the chest itself
# (CMU's), which left the chest's turn about the spine to chance (up to 180 deg).
MAIN_CHILD = {"hips": "spine", "spine": "chest", "chest": "neck"}
HIPS, SHOULDERS = ("l_hip", "r_hip"), ("l_shoulder", "r_shoulder")
SIDE_LINES = {"hips": (HIPS,), "spine": (HIPS, SHOULDERS), "chest": (SHOULDERS,)}
# The hips are the pelvis: the hip joints are fixed to it in every skeleton, while the
# bone to the spine bends with the lower back (CMU's LowerBack turns at the hips), so
# their body line is kept exactly and the bone made square to it; the other joints
# keep their bone and square the line to it.
LINE_FIRST = ("hips",)
# The neck and head say nothing of their turn through positions (the head is an end):
# they take the clip's own turn relative to the chest, from its rotations.
FROM_CHEST = ("neck", "head")


def _torso_frame(positions, name) -> np.ndarray:
    """(3, 3) columns: the body's left, the bone to the main child (one of them made
    square to the other, see LINE_FIRST), their cross product; positions (21, 3)."""
    k = JOINT_INDEX[name]
    along = unit(positions[JOINT_INDEX[MAIN_CHILD[name]]] - positions[k])
    side = sum(unit(positions[JOINT_INDEX[l]] - positions[JOINT_INDEX[r]]) for l, r in SIDE_LINES[name])
    if name in LINE_FIRST:
        side = unit(side)
        along = unit(along - (along @ side) * side)
    else:
        side = unit(side - (side @ along) * along)
    return np.stack([side, along, np.cross(side, along)], axis=1)


def retarget(rest_upright, clip_upright, clip_turns, clip_rest):
    """Per-frame global rotations (f, 21, 3, 3) of the rig's joints, upright frame, so
    that its bones follow the clip's (both (.., 21, 3), the clip scaled already;
    clip_turns (f, 21, 3, 3) the clip's global rotations in the same frame, clip_rest
    (21, 3) its rest pose standing upright and facing +Z, as upright_clip gives them):
    the torso's joints turn as the clip's torso turns from its rest (the rig's rest
    stands upright too: a spine joint placed behind the hips, or a scan's slight stoop,
    stays as it is), the neck and head by the clip's turn relative to its chest, every
    other joint with a child by the smallest turn of its bone from where its parent put
    it (an A-posed rig's arms go where a T-posed clip's go), end joints as their parent."""
    frames = len(clip_upright)
    out = np.tile(np.eye(3), (frames, len(JOINT_NAMES), 1, 1))
    torso = {name: _torso_frame(clip_rest, name) for name in SIDE_LINES}
    chest = JOINT_INDEX["chest"]
    for f in range(frames):
        for k, name in enumerate(JOINT_NAMES):  # parents come before their children
            parent = PARENTS[k]
            inherited = out[f, parent] if parent >= 0 else np.eye(3)
            if name in torso:
                out[f, k] = _torso_frame(clip_upright[f], name) @ torso[name].T
            elif name in FROM_CHEST:
                out[f, k] = out[f, chest] @ clip_turns[f, chest].T @ clip_turns[f, k]
            elif CHILDREN[k]:
                child = CHILDREN[k][0]
                rest = unit(rest_upright[child] - rest_upright[k])
                want = unit(clip_upright[f, child] - clip_upright[f, k])
                out[f, k] = rotation_between(inherited @ rest, want) @ inherited
            else:
                out[f, k] = inherited
    return out


def _stood(positions) -> np.ndarray:
    """(3, 3): the turn that stands a clip's frame (positions (1, 21, 3)) upright, facing +Z."""
    upright = _upright(positions)
    return _facing_yaw(positions @ upright.T) @ upright


def upright_clip(motion, step: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A clip's (a BVH file's, or a bvh.Motion's) rotations (f, 21, 3, 3) and joints
    (f, 21, 3), every `step`-th frame, turned upright and to face +Z by its first frame
    (in its own units), and its rest pose (21, 3) (every channel 0), itself stood
    upright and facing +Z."""
    motion = motion if isinstance(motion, Motion) else read_bvh(motion)
    turns, clip = read_bvh_transforms(motion)
    turns, clip = turns[::step], clip[::step]
    upright = _stood(clip)
    rest = read_bvh_transforms(dataclasses.replace(motion, frames=np.zeros((1, motion.frames.shape[1]))))[1]
    return upright @ turns @ upright.T, clip @ upright.T, (rest @ _stood(rest).T)[0]


def rest_edges(rig: RigFile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The skinned mesh's edges (e, 2), their rest lengths (e,) in upright metres, and
    each vertex's main joint (v,): what a check for torn skin compares a pose with.
    The faces are every primitive's (one per material, over the same vertices)."""
    document = rig.document
    primitive = document.meshes[0].primitives[0]
    faces = np.concatenate([accessor_array(document, p.indices).reshape(-1, 3).astype(np.int64)
                            for p in document.meshes[0].primitives if p.indices is not None])
    edges = np.unique(np.sort(face_edges(faces), axis=1), axis=0)
    rest = accessor_array(document, primitive.attributes.POSITION).astype(np.float64) @ rig.to_upright[:3, :3].T
    joints = accessor_array(document, primitive.attributes.JOINTS_0).astype(np.int64)
    weights = accessor_array(document, primitive.attributes.WEIGHTS_0)
    main = joints[np.arange(len(joints)), weights.argmax(axis=1)]
    return edges, np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1), main


def frame_step(motion, max_frames: int = 600) -> int:
    """Every how many frames a clip (a bvh.Motion) is baked: long clips keep every n-th
    frame, at most `max_frames`."""
    return max(1, int(np.ceil(len(motion.frames) / max_frames)))


def animate(rig_path, motion_path, out_path, *, max_frames: int = 600):
    """Bake a BVH clip onto a rigged GLB (see frame_step); returns (frames, seconds).
    A ValueError names the file at fault: the rig's or the clip's."""
    from .io import atomic_write

    try:
        rig = load_rig_glb(rig_path)
    except ValueError as error:
        raise ValueError(f"{rig_path}: {error}") from None
    try:
        motion = read_bvh(motion_path)
        step = frame_step(motion, max_frames)
        turns, clip, clip_rest = upright_clip(motion, step)
    except ValueError as error:
        raise ValueError(f"{motion_path}: {error}") from None
    rest = rig.upright_joints()
    # the clip's hips scaled to the rig's
    feet = min(rest[JOINT_INDEX["l_toe"], 1], rest[JOINT_INDEX["r_toe"], 1])
    clip_floor = clip[:, [JOINT_INDEX["l_toe"], JOINT_INDEX["r_toe"]], 1].min()
    ratio = (rest[0, 1] - feet) / max(clip[0, 0, 1] - clip_floor, 1e-9)
    clip = (clip - [0.0, clip_floor, 0.0]) * ratio + [rest[0, 0] - clip[0, 0, 0] * ratio, feet,
                                                      rest[0, 2] - clip[0, 0, 2] * ratio]
    world = retarget(rest, clip, turns, clip_rest)
    # each joint's turn from its rest frame, in the file's frame; then local to its parent
    turn = rig.turn()
    posed = np.einsum("ij,fkjl,lm,kmn->fkin", turn.T, world, turn, rig.rotations)
    local = posed.copy()
    for k, parent in enumerate(PARENTS):
        if parent >= 0:
            local[:, k] = np.swapaxes(posed[:, parent], 1, 2) @ posed[:, k]
    quaternions = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_quat().reshape(len(clip), -1, 4)
    back = np.linalg.inv(rig.to_upright)
    hips = clip[:, 0] @ back[:3, :3].T + back[:3, 3]  # upright metres -> the file's frame
    times = np.arange(len(clip)) * motion.frame_time * step
    _append_animation(rig, f"{_stem(rig)}_{Path(motion_path).stem}", times, quaternions, hips)
    with atomic_write(out_path, "wb") as f:
        f.write(b"".join(rig.document.save_to_bytes()))
    return len(clip), float(times[-1])


def _stem(rig: RigFile) -> str:
    """The rigged scan's name, as its mesh is named."""
    return rig.document.meshes[0].name or "scan"


def _append_animation(rig, name, times, quaternions, hips):
    """Add a glTF animation: per joint rotations (t, 21, 4) xyzw, the hips' translation
    (t, 3), at `times` (t,) seconds."""
    import pygltflib as g

    from .export.glb import FLOAT, BufferWriter

    document = rig.document
    buffer = BufferWriter(document)
    time_accessor = buffer.accessor(np.asarray(times, np.float32), FLOAT, "SCALAR", minmax=True)
    outputs = [(node, "rotation", np.asarray(quaternions[:, k], np.float32), "VEC4")
               for k, node in enumerate(rig.joint_nodes)]
    outputs.append((rig.joint_nodes[0], "translation", np.asarray(hips, np.float32), "VEC3"))
    samplers, channels = [], []
    for node, path, values, kind in outputs:
        samplers.append(g.AnimationSampler(input=time_accessor, interpolation="LINEAR",
                                           output=buffer.accessor(values, FLOAT, kind)))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=node, path=path)))
    document.animations = (document.animations or []) + [g.Animation(name=name, samplers=samplers,
                                                                     channels=channels)]
    buffer.finish()


_DTYPES = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def accessor_array(document, index) -> np.ndarray:
    """The data of a glTF accessor as a numpy array (tightly packed views only)."""
    accessor = document.accessors[index]
    view = document.bufferViews[accessor.bufferView]
    blob = document.binary_blob()
    start = (view.byteOffset or 0) + (accessor.byteOffset or 0)
    dtype = _DTYPES[accessor.componentType]
    width = _WIDTH[accessor.type]
    data = np.frombuffer(blob, dtype=dtype, count=accessor.count * width, offset=start)
    return data.reshape(accessor.count, width) if width > 1 else data


def posed_joints(rig: RigFile, frame: int) -> np.ndarray:
    """(21, 4, 4) each joint's transform in one frame of the file's first animation, in
    the file's frame (the skeleton's root node has no transform)."""
    document = rig.document
    nodes = [document.nodes[n] for n in rig.joint_nodes]
    local = np.tile(np.eye(4), (len(nodes), 1, 1))
    local[:, :3, :3] = Rotation.from_quat([n.rotation or [0.0, 0.0, 0.0, 1.0] for n in nodes]).as_matrix()
    local[:, :3, 3] = [n.translation or [0.0, 0.0, 0.0] for n in nodes]
    for channel in document.animations[0].channels:
        k = rig.joint_nodes.index(channel.target.node)
        value = accessor_array(document, document.animations[0].samplers[channel.sampler].output)[frame]
        if channel.target.path == "rotation":
            local[k, :3, :3] = Rotation.from_quat(value).as_matrix()
        else:
            local[k, :3, 3] = value
    world = local.copy()
    for k, parent in enumerate(PARENTS):
        if parent >= 0:
            world[k] = world[parent] @ local[k]
    return world


def posed_vertices(rig: RigFile, frame: int) -> np.ndarray:
    """(v, 3) the skinned mesh in one frame of its first animation, upright metres
    (linear blend skinning by the glTF spec, as a viewer does)."""
    document = rig.document
    primitive = document.meshes[0].primitives[0]
    vertices = accessor_array(document, primitive.attributes.POSITION).astype(np.float64)
    joints = accessor_array(document, primitive.attributes.JOINTS_0).astype(np.int64)
    weights = accessor_array(document, primitive.attributes.WEIGHTS_0).astype(np.float64)
    skinning = posed_joints(rig, frame) @ np.linalg.inv(rig.bind)  # joint matrix x inverse bind matrix
    moved = np.einsum("kij,vj->vki", skinning[:, :3, :3], vertices) + skinning[None, :, :3, 3]
    skinned = np.einsum("vk,vki->vi", weights, moved[np.arange(len(vertices))[:, None], joints])
    return skinned @ rig.to_upright[:3, :3].T + rig.to_upright[:3, 3]


def write_preview_strip(glb_path, png_path, frames: int = 6) -> None:
    """A PNG strip of `frames` evenly spaced poses of the animated mesh, seen from the front."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import atomic_write

    rig = load_rig_glb(glb_path)
    count = rig.document.accessors[rig.document.animations[0].samplers[0].input].count
    picks = np.linspace(0, count - 1, frames).astype(int)
    fig, axes = plt.subplots(1, frames, figsize=(2.2 * frames, 4))
    for ax, frame in zip(np.atleast_1d(axes), picks):
        points = posed_vertices(rig, frame)
        points = points[:: max(1, len(points) // 15000)]
        ax.scatter(points[:, 0], points[:, 1], s=0.3, c=points[:, 2], cmap="viridis", linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(f"frame {frame}")
        ax.axis("off")
    fig.tight_layout()
    with atomic_write(png_path, "wb") as f:
        fig.savefig(f, format="png", dpi=80)
    plt.close(fig)
