"""`<stem>.rig.glb`: the scan as a skinned glTF 2.0 binary (DESIGN.md 3b).

By default in glTF's own convention: metres, +Y up, facing +Z, the feet on y = 0 at
the origin, with no scaled or rotated root, so that an engine's or Blender's importer
and a retargeter see the body as they expect. `ExportOptions.keep_frame` writes the
same rig in the input's frame and units. Every joint's rest rotation has +Y along its
bone (to its first child; an end joint along its leaf bone: the hand along the
forearm, the toe along the foot, the head along the neck), with inverse bind matrices
that make the rest pose the bind pose. The scene's extras keep the turn from the
file's frame to upright metres (`scanrig.to_upright`), which `scanrig animate` reads.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..geometry import rotation_between, unit
from ..io import atomic_write
from ..skeleton import CHILDREN, JOINT_INDEX, JOINT_NAMES, PARENTS, bone_directions
from . import ExportOptions

# glTF constants
FLOAT, UNSIGNED_BYTE, UNSIGNED_INT = 5126, 5121, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
TRIANGLES, POINTS = 4, 0
LEFT, UP, FRONT = np.eye(3)  # the upright frame's axes: the body's left, up and front
# the arms' direction from the shoulder in a T- and an A-pose (upright, left arm)
REST_ARMS = {"t": LEFT, "a": unit(LEFT - UP)}


def upright_matrix(rig) -> np.ndarray:
    """(4, 4): input frame and units -> metres, +Y up, facing +Z, feet on y = 0."""
    matrix = rig.frame.matrix.copy()
    lowest = rig.frame.to_canonical(rig.scan.vertices)[:, 1].min()
    matrix[1, 3] -= lowest
    return matrix


@dataclasses.dataclass
class ExportPose:
    """The rig as written: the mesh's vertices (v, 3) and normals (or None), the
    joints (21, 3) and their rest rotations (21, 3, 3) in the file's frame, and the
    maps (4, 4) from that frame to upright metres and to the input's frame and units."""
    vertices: np.ndarray
    normals: np.ndarray | None
    joints: np.ndarray
    rotations: np.ndarray
    to_upright: np.ndarray
    to_input: np.ndarray

    def extras(self) -> dict:
        """The maps for the scene's extras, as glTF writes matrices (column-major)."""
        return {"scanrig": {"to_upright": self.to_upright.T.reshape(-1).tolist(),
                            "to_input": self.to_input.T.reshape(-1).tolist()}}


def rest_rotations(joints) -> np.ndarray:
    """(21, 3, 3) each joint's rest rotation in the upright frame, columns (x, y, z):
    y along its bone; the second axis from the body's left (as x) or its front (as z),
    whichever lies further from the bone (the front for the arms, the left elsewhere),
    so bones roll alike on every body."""
    out = np.empty((len(joints), 3, 3))
    for k, y in enumerate(bone_directions(joints)):
        if abs(y @ LEFT) < abs(y @ FRONT):
            x = unit(LEFT - (LEFT @ y) * y)
            out[k] = np.stack([x, y, np.cross(x, y)], axis=1)
        else:
            z = unit(FRONT - (FRONT @ y) * y)
            out[k] = np.stack([np.cross(y, z), y, z], axis=1)
    return out


def repose_arms(vertices, weights, joints, pose: str):
    """The mesh and joints (upright metres) with both arms turned to a T- or A-pose
    (REST_ARMS) by linear blend skinning: the upper arm and then the forearm turned
    onto the pose's direction, the hand with them. Returns (vertices, joints, turns
    (21, 3, 3) each joint's global turn)."""
    turns = np.tile(np.eye(3), (len(joints), 1, 1))
    moved = np.array(joints, float)
    for side, sign in (("l", 1.0), ("r", -1.0)):
        want = REST_ARMS[pose] * [sign, 1.0, 1.0]
        shoulder, elbow, hand = (JOINT_INDEX[f"{side}_{n}"] for n in ("shoulder", "elbow", "hand"))
        upper = rotation_between(joints[elbow] - joints[shoulder], want)
        lower = rotation_between(upper @ (joints[hand] - joints[elbow]), want) @ upper
        turns[shoulder], turns[elbow], turns[hand] = upper, lower, lower
        moved[elbow] = joints[shoulder] + upper @ (joints[elbow] - joints[shoulder])
        moved[hand] = moved[elbow] + lower @ (joints[hand] - joints[elbow])
    # linear blend skinning: each vertex's blend of the joints' turns about their rest
    # positions and moves to where the joints went
    blend = np.einsum("vk,kij->vij", weights, turns)
    shift = weights @ (moved - np.einsum("kij,kj->ki", turns, joints))
    return np.einsum("vij,vj->vi", blend, vertices) + shift, moved, turns


def export_pose(rig, vertices, normals, weights, options: ExportOptions) -> ExportPose:
    """The mesh (input frame and units) and the rig's skeleton as the file holds them."""
    to_upright = upright_matrix(rig)
    turn = to_upright[:3, :3] / rig.frame.scale
    upright = np.asarray(vertices, float) @ to_upright[:3, :3].T + to_upright[:3, 3]
    joints = np.asarray(rig.joints, float) @ to_upright[:3, :3].T + to_upright[:3, 3]
    normals = None if normals is None else np.asarray(normals, float) @ turn.T
    if options.rest_pose != "scan":
        weights = np.asarray(weights, float)
        upright, joints, turns = repose_arms(upright, weights, joints, options.rest_pose)
        if normals is not None:
            normals = np.einsum("vij,vj->vi", np.einsum("vk,kij->vij", weights, turns), normals)
            normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    rotations = rest_rotations(joints)
    back = np.linalg.inv(to_upright)
    if not options.keep_frame:
        return ExportPose(upright, normals, joints, rotations, np.eye(4), back)
    return ExportPose(upright @ back[:3, :3].T + back[:3, 3], None if normals is None else normals @ turn,
                      joints @ back[:3, :3].T + back[:3, 3], turn.T @ rotations, to_upright, np.eye(4))


def bone_name_list(bone_names: str) -> list[str]:
    """The 21 joints' node names in a naming standard (ExportOptions.bone_names)."""
    if bone_names == "scanrig":
        return list(JOINT_NAMES)
    from ..bvh import JOINT_MAPS

    return [JOINT_MAPS[bone_names][name] for name in JOINT_NAMES]


def gltf_document(rig, options: ExportOptions = ExportOptions()):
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
    pose = export_pose(rig, vertices, normals, weights, options)
    weights = np.asarray(weights, np.float32)
    order = np.argsort(-weights, axis=1)[:, :4]
    joints0 = order.astype(np.uint8)
    weights0 = np.take_along_axis(weights, order, axis=1)
    weights0 /= weights0.sum(axis=1, keepdims=True)
    joints0[weights0 == 0] = 0  # unused influences point at joint 0, as the spec asks
    document = g.GLTF2(asset=g.Asset(version="2.0", generator="scanrig"))
    buffer = BufferWriter(document)
    add = buffer.accessor

    attributes = g.Attributes(POSITION=add(pose.vertices.astype(np.float32), FLOAT, "VEC3", ARRAY_BUFFER, minmax=True),
                              JOINTS_0=add(joints0, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER),
                              WEIGHTS_0=add(weights0, FLOAT, "VEC4", ARRAY_BUFFER))
    if pose.normals is not None:
        attributes.NORMAL = add(pose.normals.astype(np.float32), FLOAT, "VEC3", ARRAY_BUFFER)
    document.textures, document.images, document.samplers = [], [], []
    materials, face_material = [], None
    if original is not None:
        visual = original.visual
        if visual.kind == "texture":
            uv = np.asarray(visual.uv, np.float32).copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down the image
            attributes.TEXCOORD_0 = add(uv, FLOAT, "VEC2", ARRAY_BUFFER)
            given = original.metadata.get("materials", [visual.material])  # a scene's several (io._joined)
            materials = [_material(document, buffer, material, stem) for material in given]
            face_material = np.asarray(original.face_attributes.get("material", np.zeros(len(faces), int)))
        else:
            colours = np.asarray(visual.vertex_colors, np.uint8)
            attributes.COLOR_0 = add(colours, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER, normalized=True)
    elif faces is None and rig.scan.colours is not None:  # a point cloud's own colours
        attributes.COLOR_0 = add(rig.scan.colours, UNSIGNED_BYTE, "VEC4", ARRAY_BUFFER, normalized=True)
    if faces is None:
        primitives = [g.Primitive(attributes=attributes, mode=POINTS)]
    elif face_material is None:
        indices = add(np.asarray(faces, np.uint32).reshape(-1), UNSIGNED_INT, "SCALAR", ELEMENT_ARRAY_BUFFER)
        primitives = [g.Primitive(attributes=attributes, indices=indices, mode=TRIANGLES)]
    else:  # one primitive per material, over the same vertices
        primitives = [g.Primitive(attributes=attributes, mode=TRIANGLES, material=k, indices=add(
            np.asarray(faces, np.uint32)[face_material == k].reshape(-1), UNSIGNED_INT, "SCALAR", ELEMENT_ARRAY_BUFFER))
            for k in range(len(materials)) if (face_material == k).any()]
    rest = np.tile(np.eye(4), (len(JOINT_NAMES), 1, 1))
    rest[:, :3, :3], rest[:, :3, 3] = pose.rotations, pose.joints
    ibm = add(np.linalg.inv(rest).transpose(0, 2, 1).astype(np.float32), FLOAT, "MAT4")

    # nodes: 0 the skinned mesh, 1 the skeleton's root (no transform: Blender makes it
    # the armature, named after the scan), 2.. the joints in skeleton order; both
    # scene roots, as glTF ignores a skinned mesh's parents
    joint_node = {k: 2 + k for k in range(len(JOINT_NAMES))}
    nodes = [g.Node(name=stem, mesh=0, skin=0), g.Node(name=f"{stem}_skeleton", children=[2])]
    for k, name in enumerate(bone_name_list(options.bone_names)):
        parent = PARENTS[k]
        local = np.linalg.inv(rest[parent]) @ rest[k] if parent >= 0 else rest[k]
        quaternion = _quaternion(local[:3, :3])
        children = [joint_node[c] for c in CHILDREN[k]]
        nodes.append(g.Node(name=name, translation=[float(x) for x in local[:3, 3]],
                            rotation=quaternion, children=children or None))
    document.scene = 0
    document.scenes = [g.Scene(name=stem, nodes=[0, 1], extras=pose.extras())]
    document.nodes = nodes
    document.meshes = [g.Mesh(name=stem, primitives=primitives)]
    document.skins = [g.Skin(name=f"{stem}_skeleton", joints=[joint_node[k] for k in range(len(JOINT_NAMES))],
                             inverseBindMatrices=ibm, skeleton=joint_node[0])]
    document.materials = materials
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


def _quaternion(matrix) -> list[float]:
    """glTF's (x, y, z, w) of a rotation matrix, w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(matrix).as_quat()
    return [float(x) for x in (q if q[3] >= 0 else -q)]


def _material(document, buffer, material, stem):
    """A glTF material of a trimesh material, its texture (_texture_image), base colour,
    alpha mode and sidedness carried over; metal 0 and roughness 1 unless it says."""
    import pygltflib as g

    def given(name, default=None):
        value = getattr(material, name, None)
        return default if value is None else value

    pbr = g.PbrMetallicRoughness(metallicFactor=float(given("metallicFactor", 0.0)),
                                 roughnessFactor=float(given("roughnessFactor", 1.0)))
    image = _texture_image(material)
    # an OBJ's (a SimpleMaterial's) diffuse colour where it has no texture: with one,
    # clients disagree whether it tints the texture (three.js does, Blender does not)
    factor = given("baseColorFactor", None if image is not None else given("diffuse"))
    if factor is not None:  # trimesh keeps it as RGBA bytes
        pbr.baseColorFactor = (np.asarray(factor, float).ravel()[:4] / 255.0).tolist()
    if image is not None:
        document.images.append(g.Image(bufferView=buffer.view(image[0]), mimeType=image[1]))
        if not document.samplers:
            document.samplers.append(g.Sampler())
        document.textures.append(g.Texture(source=len(document.images) - 1, sampler=0))
        pbr.baseColorTexture = g.TextureInfo(index=len(document.textures) - 1)
    alpha = given("alphaMode")
    return g.Material(name=given("name") or stem, pbrMetallicRoughness=pbr,
                      alphaMode=alpha if alpha in ("MASK", "BLEND") else None,
                      alphaCutoff=float(given("alphaCutoff", 0.5)) if alpha == "MASK" else None,
                      doubleSided=True if given("doubleSided") else None)


def _texture_image(material) -> tuple[bytes, str] | None:
    """The base colour texture of a trimesh material as JPEG or PNG bytes with its
    MIME type, or None: the file's own bytes where the image still holds them (an
    OBJ's .jpg or .png, a GLB's), else the image encoded, as JPEG (quality 95) where it
    is opaque and as PNG where it is not. A photogrammetry texture is a JPEG of 4k to
    16k pixels: written as PNG, an 8k one took 27 s and 109 MB for its 16 MB."""
    import io

    image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
    if image is None:
        return None
    source = getattr(image, "fp", None)  # what PIL read it from
    if image.format in ("JPEG", "PNG") and isinstance(source, io.BytesIO):
        data = source.getvalue()
        if data.startswith(b"\xff\xd8\xff"):
            return data, "image/jpeg"
        if data.startswith(b"\x89PNG\r\n\x1a\n"):
            return data, "image/png"
    opaque = image.mode in ("RGB", "L") or (image.mode == "RGBA" and image.getchannel("A").getextrema()[0] == 255)
    buffer = io.BytesIO()
    if opaque:
        image.convert("RGB").save(buffer, format="JPEG", quality=95)
        return buffer.getvalue(), "image/jpeg"
    image.save(buffer, format="PNG")
    return buffer.getvalue(), "image/png"


def write_glb(rig, path, options: ExportOptions = ExportOptions()) -> None:
    """Write the rig as a skinned GLB, atomically."""
    document = gltf_document(rig, options)
    with atomic_write(path, "wb") as f:
        f.write(b"".join(document.save_to_bytes()))
