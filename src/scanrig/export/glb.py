"""`<stem>.rig.glb`: the scan as a skinned glTF 2.0 binary.

The mesh keeps the input's own frame and units; a root node carries the transform to
glTF's convention (metres, +Y up, facing +Z, feet on y = 0), so every viewer shows the
body upright while the vertex data stay what the user gave. Under the root: the mesh
node (with its skin) and the 21 joints, named as DESIGN.md, in rest pose (identity
rotations, translations from their parents), with inverse bind matrices that make the
rest pose the bind pose.
"""
from __future__ import annotations

import numpy as np

from ..io import atomic_write
from ..skeleton import JOINT_NAMES, PARENTS

# glTF constants
FLOAT, UNSIGNED_BYTE, UNSIGNED_INT = 5126, 5121, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
TRIANGLES, POINTS = 4, 0


def root_matrix(rig) -> np.ndarray:
    """(4, 4): input frame and units -> glTF metres, +Y up, facing +Z, feet on y = 0."""
    matrix = rig.frame.matrix.copy()
    lowest = rig.frame.to_canonical(rig.scan.vertices)[:, 1].min()
    matrix[1, 3] -= lowest
    return matrix


def inverse_bind_matrices(joints) -> np.ndarray:
    """(21, 4, 4): the inverse of each joint's rest transform relative to the mesh
    node's space (a translation to the joint)."""
    out = np.tile(np.eye(4), (len(joints), 1, 1))
    out[:, :3, 3] = -np.asarray(joints, float)
    return out


def gltf_document(rig, animation=None):
    """A pygltflib.GLTF2 with its binary blob set. `animation`: optional (name, times (t,),
    rotations (t, 21, 4) xyzw quaternions, hips translations (t, 3) input units)."""
    import pygltflib as g

    vertices = np.asarray(rig.scan.vertices, np.float32)
    weights = np.asarray(rig.weights, np.float32)
    order = np.argsort(-weights, axis=1)[:, :4]
    joints0 = order.astype(np.uint8)
    weights0 = np.take_along_axis(weights, order, axis=1)
    weights0 /= weights0.sum(axis=1, keepdims=True)
    blob = bytearray()
    views, accessors = [], []

    def add(array, component, kind, target=None, minmax=False):
        array = np.ascontiguousarray(array)
        while len(blob) % 4:
            blob.append(0)
        views.append(g.BufferView(buffer=0, byteOffset=len(blob), byteLength=array.nbytes, target=target))
        blob.extend(array.tobytes())
        count = len(array)
        accessor = g.Accessor(bufferView=len(views) - 1, componentType=component, count=count, type=kind)
        if minmax:
            accessor.min = array.reshape(count, -1).min(0).tolist()
            accessor.max = array.reshape(count, -1).max(0).tolist()
        accessors.append(accessor)
        return len(accessors) - 1

    attributes = g.Attributes(POSITION=add(vertices, FLOAT, "VEC3", ARRAY_BUFFER, minmax=True),
                              JOINTS_0=add(joints0, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER),
                              WEIGHTS_0=add(weights0, FLOAT, "VEC4", ARRAY_BUFFER))
    normals = rig.scan.normals
    if normals is None and rig.scan.faces is not None:
        import trimesh
        normals = trimesh.Trimesh(rig.scan.vertices, rig.scan.faces, process=False).vertex_normals
    if normals is not None:
        attributes.NORMAL = add(np.asarray(normals, np.float32), FLOAT, "VEC3", ARRAY_BUFFER)
    if rig.scan.faces is not None:
        indices = add(np.asarray(rig.scan.faces, np.uint32).reshape(-1), UNSIGNED_INT, "SCALAR",
                      ELEMENT_ARRAY_BUFFER)
        primitive = g.Primitive(attributes=attributes, indices=indices, mode=TRIANGLES)
    else:
        primitive = g.Primitive(attributes=attributes, mode=POINTS)
    ibm = add(inverse_bind_matrices(rig.joints).transpose(0, 2, 1).astype(np.float32), FLOAT, "MAT4")

    # nodes: 0 root, 1 mesh, 2.. the joints in skeleton order
    joint_node = {k: 2 + k for k in range(len(JOINT_NAMES))}
    nodes = [g.Node(name="scanrig_root", matrix=root_matrix(rig).T.reshape(-1).tolist(), children=[1, 2]),
             g.Node(name="scan", mesh=0, skin=0)]
    for k, name in enumerate(JOINT_NAMES):
        parent = PARENTS[k]
        offset = rig.joints[k] - (rig.joints[parent] if parent >= 0 else 0.0)
        children = [joint_node[c] for c, p in enumerate(PARENTS) if p == k]
        nodes.append(g.Node(name=name, translation=[float(x) for x in offset], children=children or None))
    document = g.GLTF2(
        asset=g.Asset(version="2.0", generator="scanrig"),
        scene=0, scenes=[g.Scene(nodes=[0])], nodes=nodes,
        meshes=[g.Mesh(name="scan", primitives=[primitive])],
        skins=[g.Skin(name="scanrig", joints=[joint_node[k] for k in range(len(JOINT_NAMES))],
                      inverseBindMatrices=ibm, skeleton=joint_node[0])],
        accessors=accessors, bufferViews=views)
    if animation is not None:
        _add_animation(document, animation, add, joint_node)
    while len(blob) % 4:
        blob.append(0)
    document.buffers = [g.Buffer(byteLength=len(blob))]
    document.set_binary_blob(bytes(blob))
    return document


def _add_animation(document, animation, add, joint_node):
    import pygltflib as g

    name, times, rotations, hips = animation
    time_accessor = add(np.asarray(times, np.float32), FLOAT, "SCALAR", minmax=True)
    samplers, channels = [], []
    for k in range(rotations.shape[1]):
        samplers.append(g.AnimationSampler(input=time_accessor, interpolation="LINEAR",
                                           output=add(np.asarray(rotations[:, k], np.float32), FLOAT, "VEC4")))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=joint_node[k], path="rotation")))
    samplers.append(g.AnimationSampler(input=time_accessor, interpolation="LINEAR",
                                       output=add(np.asarray(hips, np.float32), FLOAT, "VEC3")))
    channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                       target=g.AnimationChannelTarget(node=joint_node[0], path="translation")))
    document.animations = [g.Animation(name=name, samplers=samplers, channels=channels)]


def write_glb(rig, path, animation=None) -> None:
    """Write the rig as a skinned GLB, atomically."""
    document = gltf_document(rig, animation)
    with atomic_write(path, "wb") as f:
        f.write(b"".join(document.save_to_bytes()))
