"""`<stem>.rig.glb`: the scan as a skinned glTF 2.0 binary.

The mesh keeps the input's own frame and units; a root node carries the transform to
glTF's convention (metres, +Y up, facing +Z, feet on y = 0), so every viewer shows the
body upright while the vertex data stay what the user gave. Under the root: the 21
joints, named as DESIGN.md, in rest pose (identity rotations, translations from their
parents), with inverse bind matrices that make the rest pose the bind pose.
"""
from __future__ import annotations

from pathlib import Path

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
    """(21, 4, 4): each joint's rest transform below the root, inverted (a translation
    by minus the joint), so that joint x bind = root: the rest pose is the bind pose."""
    out = np.tile(np.eye(4), (len(joints), 1, 1))
    out[:, :3, 3] = -np.asarray(joints, float)
    return out


def gltf_document(rig):
    """A pygltflib.GLTF2 with its binary blob set. The mesh is the one given, with its
    UVs, texture or colours, when the input had them; else the cleaned scan."""
    import pygltflib as g

    stem = Path(rig.source).stem if rig.source != "<array>" else "scan"  # the names tools show
    original = rig.scan.original if rig.original_weights is not None else None
    if original is not None:
        vertices, faces, normals = original.vertices, original.faces, original.vertex_normals
        weights = rig.original_weights
    else:
        vertices, faces, normals = rig.scan.vertices, rig.scan.faces, rig.scan.normals
        weights = rig.weights
        if normals is None and faces is not None:
            import trimesh
            normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals
    vertices = np.asarray(vertices, np.float32)
    weights = np.asarray(weights, np.float32)
    order = np.argsort(-weights, axis=1)[:, :4]
    joints0 = order.astype(np.uint8)
    weights0 = np.take_along_axis(weights, order, axis=1)
    weights0 /= weights0.sum(axis=1, keepdims=True)
    joints0[weights0 == 0] = 0  # unused influences point at joint 0, as the spec asks
    document = g.GLTF2(asset=g.Asset(version="2.0", generator="scanrig"))
    buffer = BufferWriter(document)
    add = buffer.accessor

    attributes = g.Attributes(POSITION=add(vertices, FLOAT, "VEC3", ARRAY_BUFFER, minmax=True),
                              JOINTS_0=add(joints0, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER),
                              WEIGHTS_0=add(weights0, FLOAT, "VEC4", ARRAY_BUFFER))
    if normals is not None:
        attributes.NORMAL = add(np.asarray(normals, np.float32), FLOAT, "VEC3", ARRAY_BUFFER)
    materials, textures, images, samplers = [], [], [], []
    if original is not None:
        visual = original.visual
        if visual.kind == "texture":
            uv = np.asarray(visual.uv, np.float32).copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down the image
            attributes.TEXCOORD_0 = add(uv, FLOAT, "VEC2", ARRAY_BUFFER)
            image = _texture_png(visual)
            material = g.Material(name=stem, pbrMetallicRoughness=g.PbrMetallicRoughness(
                metallicFactor=0.0, roughnessFactor=1.0))
            if image is not None:
                images.append(g.Image(bufferView=buffer.view(image), mimeType="image/png"))
                samplers.append(g.Sampler())
                textures.append(g.Texture(source=0, sampler=0))
                material.pbrMetallicRoughness.baseColorTexture = g.TextureInfo(index=0)
            materials.append(material)
        else:
            colours = np.asarray(visual.vertex_colors, np.uint8)
            attributes.COLOR_0 = add(colours, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER, normalized=True)
    if faces is not None:
        indices = add(np.asarray(faces, np.uint32).reshape(-1), UNSIGNED_INT, "SCALAR", ELEMENT_ARRAY_BUFFER)
        primitive = g.Primitive(attributes=attributes, indices=indices, mode=TRIANGLES,
                                material=0 if materials else None)
    else:
        primitive = g.Primitive(attributes=attributes, mode=POINTS)
    ibm = add(inverse_bind_matrices(rig.joints).transpose(0, 2, 1).astype(np.float32), FLOAT, "MAT4")

    # nodes: 0 the skinned mesh (a scene root: glTF ignores a skinned mesh's parents),
    # 1 the root that turns the skeleton upright, 2.. the joints in skeleton order; the
    # skin then places the mesh by the root's transform too
    joint_node = {k: 2 + k for k in range(len(JOINT_NAMES))}
    nodes = [g.Node(name=stem, mesh=0, skin=0),
             g.Node(name="scanrig_root", matrix=root_matrix(rig).T.reshape(-1).tolist(), children=[2])]
    for k, name in enumerate(JOINT_NAMES):
        parent = PARENTS[k]
        offset = rig.joints[k] - (rig.joints[parent] if parent >= 0 else 0.0)
        children = [joint_node[c] for c, p in enumerate(PARENTS) if p == k]
        nodes.append(g.Node(name=name, translation=[float(x) for x in offset], children=children or None))
    document.scene, document.scenes, document.nodes = 0, [g.Scene(nodes=[0, 1])], nodes
    document.meshes = [g.Mesh(name=stem, primitives=[primitive])]
    document.skins = [g.Skin(name=f"{stem}_skeleton", joints=[joint_node[k] for k in range(len(JOINT_NAMES))],
                             inverseBindMatrices=ibm, skeleton=joint_node[0])]
    document.materials, document.textures, document.images, document.samplers = materials, textures, images, samplers
    buffer.finish()
    return document


class BufferWriter:
    """Appends data to a glTF document's binary blob as buffer views and accessors
    (4-byte aligned); `finish` stores the blob. Starts from the blob the document has."""

    def __init__(self, document):
        self.document = document
        self.blob = bytearray(document.binary_blob() or b"")

    def view(self, data: bytes, target=None) -> int:
        """A buffer view over `data`; returns its index."""
        import pygltflib as g

        while len(self.blob) % 4:
            self.blob.append(0)
        self.document.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(self.blob),
                                                      byteLength=len(data), target=target))
        self.blob.extend(data)
        return len(self.document.bufferViews) - 1

    def accessor(self, array, component, kind, target=None, minmax=False, normalized=False) -> int:
        """An accessor over an array (its own view); returns the accessor's index."""
        import pygltflib as g

        array = np.ascontiguousarray(array)
        count = len(array)
        accessor = g.Accessor(bufferView=self.view(array.tobytes(), target), componentType=component,
                              count=count, type=kind, normalized=True if normalized else None)
        if minmax:
            accessor.min = array.reshape(count, -1).min(0).tolist()
            accessor.max = array.reshape(count, -1).max(0).tolist()
        self.document.accessors.append(accessor)
        return len(self.document.accessors) - 1

    def finish(self) -> None:
        import pygltflib as g

        while len(self.blob) % 4:
            self.blob.append(0)
        self.document.buffers = [g.Buffer(byteLength=len(self.blob))]
        self.document.set_binary_blob(bytes(self.blob))


def _texture_png(visual) -> bytes | None:
    """The texture image of trimesh TextureVisuals as PNG bytes, or None."""
    import io

    material = visual.material
    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    if image is None:
        return None
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def write_glb(rig, path) -> None:
    """Write the rig as a skinned GLB, atomically."""
    document = gltf_document(rig)
    with atomic_write(path, "wb") as f:
        f.write(b"".join(document.save_to_bytes()))
