"""Load scans (meshes or point clouds) into clean arrays, and write files atomically.

A raw scan arrives in any of the common formats and units, with NaNs, duplicate and
degenerate faces, floor slabs and floating debris. `load_scan` turns it into a `Scan`
whose arrays are clean, or raises `ScanError` with a message a user understands.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import tempfile
from pathlib import Path, PurePosixPath
from typing import NamedTuple

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph
import trimesh
from scipy.spatial import cKDTree

from .errors import ScanError
from .geometry import WindingNumbers, face_edges, same_position, unit
from .limits import ScanLimits
from .units import HUMAN_EXTENT_M, UNIT_SCALE, detect_units

# Autodesk FBX (game and DCC exports) and COLLADA read by assimp; Pixar's USD (Apple's
# Object Capture and iPhone scanning apps write .usdz) by usd-core, an extra; the others
# by trimesh
ASSIMP_SUFFIXES = (".fbx", ".dae")
USD_SUFFIXES = (".usdz", ".usd", ".usdc", ".usda")
# .3mf: 3D printing's (slicers, printable scans)
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf", ".3mf") + ASSIMP_SUFFIXES + USD_SUFFIXES
# text point clouds: rows of numbers, as scanners and CloudCompare write them (.pts with
# its count line, .csv with commas, a header line of names allowed)
TEXT_POINT_SUFFIXES = (".xyz", ".txt", ".asc", ".pts", ".csv")
TEXT_HEADER_LINES = 5  # lines (names, a count) a text point cloud may start with
# scanners' binary point clouds: PCL's (depth cameras, LiDAR apps), ASPRS LAS (LiDAR)
# and ASTM E57 (terrestrial scanners, photogrammetry)
SCANNER_POINT_SUFFIXES = (".pcd", ".las", ".laz", ".e57")
POINT_SUFFIXES = (".ply", ".npy") + TEXT_POINT_SUFFIXES + SCANNER_POINT_SUFFIXES
# a .zip of one scan with the files beside it (a Sketchfab or a photogrammetry download)
ARCHIVE_SUFFIXES = (".zip",)
SCAN_SUFFIXES = tuple(sorted(set(MESH_SUFFIXES + POINT_SUFFIXES + ARCHIVE_SUFFIXES)))
# a folder's or a zip's .txt and .csv files are more often notes and tables beside the
# scans than point clouds, and its .usd .usda .usdc files the layers of one asset (its
# geometry, materials, looks) rather than scans: a folder search passes them over (a
# glob or the file's own name takes them; a .usdz is a whole asset), and so does the
# search for a zip's one scan where it holds another
NOT_SEARCHED = (".txt", ".csv", ".usd", ".usda", ".usdc")


@dataclasses.dataclass
class CleanOptions:
    """How the loader cleans a scan. Lengths are shares of the body's largest extent,
    areas shares of the body's area, unless named otherwise."""
    min_points: int = 100             # scans with fewer vertices after cleaning are refused
    crack_width: float = 0.004        # the widest crack zipped (_zip_cracks): 7 mm on a body
    # a floor: the body's lowest point this close to its plane and the body this tall along it
    floor_gap: float = 0.05
    floor_min_height: float = 0.5
    floor_thin: float = 0.3           # a floor piece: thinner than this share of its width (a 3 cm fragment of 10 cm)
    floor_min_area: float = 0.002     # and at least this large (not the shreds of a hole)
    floor_plane_deg: float = 5.0      # the pieces of one floor: normals this close, offsets within floor_gap
    floor_face_deg: float = 30.0      # the faces whose normals give a floor's (a box's corners bias its spread)
    flat: float = 0.08                # a piece thinner than this share of its width is a floor, wall or turntable
    big_share: float = 0.1            # a big piece: at least this share of the largest solid one's area
    # a small piece is the body's when this close to the big ones, or when at least this
    # long, this large and this close (_body_pieces)
    touch_gap: float = 0.02
    part_min_length: float = 0.06
    part_min_area: float = 0.015
    part_max_gap: float = 0.12
    pole_min_length: float = 0.15     # a scanner's pole: a dropped rod this long
    rod_slenderness: float = 0.2      # a rod: its width under this share of its length ...
    rod_roundness: float = 0.15       # ... its points' distance from its axis varying under this share
    box_deg: float = 8.0              # a box: most of its area facing three square directions within this
    box_share: float = 0.5            # ... this much of it
    inner_winding: float = 0.75       # a piece inside the others: their mean winding number at its vertices
    point_voxels: int = 60            # point clouds: voxels of this share of the extent link one body's points


@dataclasses.dataclass
class Scan:
    """A cleaned scan in its own frame and units.

    vertices : (n, 3) float64, in `units`
    faces : (m, 3) int64, or None for a point cloud
    normals : (n, 3) float64 unit vectors, or None (point clouds only)
    colours : (n, 4) uint8 RGBA of a point cloud's points when the file gives them (the
      rigged GLB carries them), or None
    units : 'm', 'cm' or 'mm'
    source : where it came from (a path), for messages
    original : the mesh as given, kept when it has UVs or colours (the rigged GLB
      carries it, with its look), less the pieces cleaning dropped as no part of the
      body (a floor, a pole, debris); None otherwise
    floor_up : (3,) unit vector, the normal of the floor the body stands on when the
      cleaning dropped one (pointing to the body), or None
    pole_axis : (3,) unit vector (no sign), the axis of a scanner's pole the cleaning
      dropped, when there was no floor; or None
    floor_area : the floor's area (its pieces' in one plane) as a share of the body's
    missing_files : the files the scan names (an OBJ's .mtl and textures) that are not
      where it says, so its look lacks them
    """
    vertices: np.ndarray
    faces: np.ndarray | None
    units: str
    normals: np.ndarray | None = None
    colours: np.ndarray | None = None
    source: str = "<array>"
    original: trimesh.Trimesh | None = None
    floor_up: np.ndarray | None = None
    pole_axis: np.ndarray | None = None
    floor_area: float = 0.0
    missing_files: tuple[str, ...] = ()

    @property
    def scale(self) -> float:
        """Metres per unit of this scan."""
        return UNIT_SCALE[self.units]

    @property
    def is_point_cloud(self) -> bool:
        return self.faces is None


class Levels(NamedTuple):
    """What the pieces that cleaning drops tell of the vertical (see Scan)."""
    floor_up: np.ndarray | None = None
    pole_axis: np.ndarray | None = None
    floor_area: float = 0.0  # the floor's area, a share of the body's


def as_source(vertices, faces=None, normals=None):
    """Arrays as load_scan takes them: (vertices, faces) for a mesh, an (n, 3) array
    for points, (n, 6) with their normals."""
    if faces is not None:
        return vertices, faces
    return vertices if normals is None else np.hstack([vertices, normals])


def load_scan(source, units: str = "auto", *, limits: ScanLimits = ScanLimits(),
              cleaning: CleanOptions | None = None) -> Scan:
    """Load and clean a scan.

    Parameters
    ----------
    source : path-like, trimesh.Trimesh, trimesh.PointCloud, (V, F) tuple or (n, 3|6) array
      a file (MESH_SUFFIXES meshes, POINT_SUFFIXES points; a .ply either) optionally
      with normals (an .npy's columns 3..5, a .pcd's, a text file's first unit-vector
      columns after the position), or geometry already in memory
    units : 'auto', 'm', 'cm' or 'mm'
      'auto' picks the unit in which the body is 0.5 to 2.5 m tall
    limits : ScanLimits
      larger files, meshes and point clouds are refused, as early as their size is known
    cleaning : CleanOptions
      how debris, floors, poles, inner layers and cracks are told and mended

    Returns
    -------
    scan : Scan
    """
    if units != "auto" and units not in UNIT_SCALE:
        raise ScanError(f"unknown units {units!r}; use auto, m, cm or mm")
    cleaning = cleaning or CleanOptions()
    name = str(source) if isinstance(source, (str, os.PathLike)) else "<array>"
    vertices, faces, normals, read = _read(source, limits)
    original = _with_look(read)
    colours = _point_colours(read, len(vertices)) if faces is None else None
    not_body = None
    if faces is None:
        limits.check_points(len(vertices))
    else:
        limits.check_faces(len(faces))
    _check_shape(vertices[np.isfinite(vertices).all(axis=1)])
    given = len(vertices)
    if faces is None:
        vertices, normals, colours, levels = _clean_points(vertices, normals, colours, cleaning)
    else:
        vertices, faces, levels, not_body = _clean_mesh(vertices, faces, cleaning)
    if len(vertices) == 0:
        raise ScanError("the scan contains no usable geometry")
    if len(vertices) < cleaning.min_points:
        left = f" left of {given} once cleaned" if len(vertices) < given else ""
        raise ScanError(f"only {len(vertices)} points{left}; a scan needs at least {cleaning.min_points}")
    units = _resolve_units(vertices, units)
    if original is not None and not_body.any():
        original = _body_of(original, not_body)
    missing = tuple(getattr(read, "metadata", {}).get("missing_files", ()))
    return Scan(vertices=vertices, faces=faces, units=units, normals=normals, colours=colours, source=name,
                original=original, missing_files=missing,
                floor_up=levels.floor_up, pole_axis=levels.pole_axis, floor_area=levels.floor_area)


def _body_of(mesh, not_body) -> trimesh.Trimesh:
    """The mesh without the faces cleaning dropped as no part of the body (a floor, a
    pole, debris) and the vertices only they used, its look (UVs and the texture as
    read, colours) kept: the rigged file holds the body, which the skin moves, and not
    the ground under it. The pieces dropped inside the body (eyes, teeth, an inner
    layer) stay."""
    keep = ~not_body
    faces = np.asarray(mesh.faces)[keep]
    used = np.unique(faces)
    index = np.full(len(mesh.vertices), -1)
    index[used] = np.arange(len(used))
    visual = mesh.visual
    if visual.kind == "texture":  # the material itself: its image keeps the bytes it was read from
        look = trimesh.visual.TextureVisuals(uv=np.asarray(visual.uv)[used], material=visual.material)
    elif visual.kind == "vertex":
        look = trimesh.visual.ColorVisuals(vertex_colors=np.asarray(visual.vertex_colors)[used])
    else:
        look = trimesh.visual.ColorVisuals(face_colors=np.asarray(visual.face_colors)[keep])
    body = trimesh.Trimesh(np.asarray(mesh.vertices)[used], index[faces], visual=look, process=False,
                           vertex_normals=np.asarray(mesh.vertex_normals)[used])
    if "material" in mesh.face_attributes:  # a scene's meshes' materials (_joined)
        body.face_attributes["material"] = np.asarray(mesh.face_attributes["material"])[keep]
        body.metadata["materials"] = mesh.metadata["materials"]
    return body


def _point_colours(source, count) -> np.ndarray | None:
    """(count, 4) uint8: the RGBA of a point cloud's points as read, or None where the
    file gives none (trimesh's default grey is no colour of the scan's)."""
    if isinstance(source, trimesh.PointCloud):
        colours = np.asarray(source.colors)
    elif isinstance(source, trimesh.Trimesh) and source.visual.kind == "vertex":
        colours = np.asarray(source.visual.vertex_colors)
    else:
        return None
    if colours.shape != (count, 4):
        return None
    return colours.astype(np.uint8)


def _with_look(source) -> trimesh.Trimesh | None:
    """The mesh as read when it carries UVs with a texture, or colours; else None (and
    None when a vertex is not finite: it could be neither skinned nor written)."""
    if not isinstance(source, trimesh.Trimesh) or len(source.faces) == 0:
        return None
    if not np.isfinite(source.vertices).all():
        return None
    visual = source.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None and len(visual.uv) == len(source.vertices):
        return source
    if visual.kind in ("vertex", "face"):
        return source
    return None


# ---------------------------------------------------------------- reading

def _read(source, limits):
    """(vertices (n,3) float64, faces (m,3) int64 or None, normals (n,3) or None, the
    trimesh object read or None)."""
    if isinstance(source, trimesh.Trimesh):
        return (*_from_trimesh(source), source)
    if isinstance(source, trimesh.PointCloud):
        return np.asarray(source.vertices, np.float64), None, None, source
    if isinstance(source, tuple) and len(source) == 2:
        return _as_vertices(source[0]), _as_faces(source[1]), None, None
    if isinstance(source, np.ndarray):
        return (*_from_point_array(source), None)
    if not isinstance(source, (str, os.PathLike)):
        raise ScanError(f"cannot read a scan from a {type(source).__name__}")
    path = Path(source)
    if not path.exists():
        raise ScanError("file not found")
    if not path.is_file():
        raise ScanError("not a file")
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise ScanError(f"unsupported file type {suffix or '(none)'}; use one of " + " ".join(SCAN_SUFFIXES))
    if path.stat().st_size == 0:
        raise ScanError("the file is empty")
    limits.check_bytes(path.stat().st_size)
    if suffix in ARCHIVE_SUFFIXES:
        return _read_zip(path, limits)
    if suffix == ".npy":
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception:
            raise ScanError("not a readable .npy array") from None
        if array.ndim >= 1:  # counted before it is read
            limits.check_points(len(array))
        return (*_from_point_array(np.array(array)), None)
    if suffix in TEXT_POINT_SUFFIXES:
        array, colours = _read_text_points(path)
        return (*_from_point_array(array),
                None if colours is None else trimesh.PointCloud(array[:, :3], colors=colours))
    if suffix in SCANNER_POINT_SUFFIXES:
        array, colours = _read_scanner_points(path, limits)
        return (*_from_point_array(array),
                None if colours is None else trimesh.PointCloud(array[:, :3], colors=colours))
    if suffix == ".ply":
        _check_ply_header(path, limits)
    try:
        if suffix in (".glb", ".gltf"):
            loaded = _read_gltf(path)
        elif suffix in ASSIMP_SUFFIXES:
            loaded = _read_assimp(path)
        elif suffix in USD_SUFFIXES:
            loaded = _read_usd(path)
        else:
            loaded = trimesh.load(path, process=False, force=None)
    except ScanError:
        raise
    except Exception as error:
        reason = _reason(error)
        if isinstance(error, FileNotFoundError):  # a .gltf's buffer or texture beside it
            reason = f"a file it refers to is missing: {reason}"
        raise ScanError(f"not a readable {suffix[1:].upper()} mesh ({reason})") from None
    if isinstance(loaded, trimesh.Scene):
        # a glTF scene: bake every node's transform into one mesh
        placed = _placed(loaded)
        meshes = [g for g in placed if isinstance(g, trimesh.Trimesh)]
        clouds = [g for g in placed if isinstance(g, trimesh.PointCloud)]
        if len(meshes) == 1:
            loaded = meshes[0]
        elif meshes:
            loaded = _joined(meshes)
        elif clouds:
            loaded = trimesh.PointCloud(np.vstack([c.vertices for c in clouds]))
        else:
            raise ScanError("the file holds no mesh or point cloud")
    if isinstance(loaded, trimesh.Trimesh):
        loaded.metadata["missing_files"] = missing_files(path)
        if len(loaded.faces) == 0:
            return np.asarray(loaded.vertices, np.float64), None, _ply_normals(loaded), loaded
        return (*_from_trimesh(loaded), loaded)
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, np.float64), None, _ply_normals(loaded), loaded
    raise ScanError("the file holds no mesh or point cloud")


def _placed(scene) -> list:
    """Every geometry of a scene, placed by its node's transform. A mesh shares its
    material with the one read, so its texture keeps the bytes it was read from (which
    the GLB then carries as they are; scene.dump copies the image's pixels)."""
    placed = []
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        geometry = scene.geometry[name]
        if isinstance(geometry, trimesh.Trimesh):
            visual = geometry.visual
            look = (trimesh.visual.TextureVisuals(uv=visual.uv, material=visual.material)
                    if visual.kind == "texture" else visual.copy())
            mesh = trimesh.Trimesh(geometry.vertices, geometry.faces, vertex_normals=geometry.vertex_normals,
                                   visual=look, process=False)
        elif isinstance(geometry, trimesh.PointCloud):
            mesh = geometry.copy()
        else:
            continue
        placed.append(mesh.apply_transform(transform))
    return placed


def _joined(meshes) -> trimesh.Trimesh:
    """One mesh of a scene's several. Where each has a material (a glTF avatar's body,
    clothes, hair and eyes), they stay apart: the faces' "material" attribute indexes
    metadata["materials"], each mesh keeps its own UVs, and the rigged GLB has a
    primitive per material with its texture as read (trimesh's concatenate packs them
    into one atlas, which had to be encoded again, and drops an alpha mode: hair cards
    turned opaque). Else trimesh's concatenate."""
    if not all(isinstance(mesh.visual, trimesh.visual.TextureVisuals) for mesh in meshes):
        return trimesh.util.concatenate(meshes)
    materials, which = [], []
    for mesh in meshes:  # one entry per material, however many meshes share it
        known = next((k for k, m in enumerate(materials) if m is mesh.visual.material), None)
        if known is None:
            materials.append(mesh.visual.material)
        which.append(len(materials) - 1 if known is None else known)
    uv = [np.asarray(mesh.visual.uv, float) if mesh.visual.uv is not None and len(mesh.visual.uv) == len(mesh.vertices)
          else np.zeros((len(mesh.vertices), 2)) for mesh in meshes]
    start = np.cumsum([0] + [len(mesh.vertices) for mesh in meshes])
    joined = trimesh.Trimesh(np.vstack([mesh.vertices for mesh in meshes]),
                             np.vstack([mesh.faces + first for mesh, first in zip(meshes, start)]),
                             vertex_normals=np.vstack([mesh.vertex_normals for mesh in meshes]), process=False,
                             visual=trimesh.visual.TextureVisuals(uv=np.vstack(uv), material=materials[0]))
    joined.face_attributes["material"] = np.repeat(which, [len(mesh.faces) for mesh in meshes])
    joined.metadata["materials"] = materials
    return joined


# glTF extensions that leave trimesh without the geometry (no fallback is written with them)
GLTF_UNREADABLE = {"EXT_meshopt_compression": "meshopt", "KHR_meshopt_compression": "meshopt"}
# a normalized integer component's largest value, which stands for 1 (the glTF spec, 3.11)
_NORMALIZED_MAX = {5120: 127, 5121: 255, 5122: 32767, 5123: 65535}
_COMPONENT_DTYPE = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5126: np.float32}
_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def _read_gltf(path):
    """A .glb or .gltf as trimesh reads it, with what trimesh misses mended first, as
    gltfpack and gltf-transform write them: integers that stand for -1..1 or 0..1
    (KHR_mesh_quantization's positions, normals and UVs; trimesh reads them as raw
    integers) and a base colour texture's KHR_texture_transform (the UVs' offset, turn
    and scale) are written into float accessors. Draco trimesh decodes with DracoPy;
    meshopt compression is refused by name."""
    import io as bytes_io

    import pygltflib

    document = pygltflib.GLTF2().load(str(path))
    for extension, name in GLTF_UNREADABLE.items():
        if extension in (document.extensionsRequired or []):
            raise ScanError(f"its geometry is {name}-compressed ({extension}), which scanrig cannot read; "
                            "export it without (gltf-transform copy, or gltfpack without -c)")
    mended = {i: None for i, a in enumerate(document.accessors)
              if a.normalized and a.sparse is None and a.bufferView is not None and a.componentType in _NORMALIZED_MAX}
    for mesh in document.meshes:
        for primitive in mesh.primitives:
            transform = _texture_transform(document, primitive)
            if transform is not None:
                mended[getattr(primitive.attributes, f"TEXCOORD_{transform[1]}")] = transform[0]
    mended.pop(None, None)
    if not mended:
        return trimesh.load(path, process=False, force=None)
    # every buffer (a .gltf's files or data URIs, a .glb's chunk) in one binary blob, the floats after them
    blob, starts = bytearray(), []
    for buffer in document.buffers:
        data = document.get_data_from_buffer_uri(buffer.uri)
        if data is None:
            raise ScanError(f"not a readable {path.suffix[1:].upper()} mesh (a buffer it refers to is missing)")
        blob.extend(b"\0" * (-len(blob) % 4))
        starts.append(len(blob))
        blob.extend(data)
    for view in document.bufferViews:
        view.byteOffset, view.buffer = starts[view.buffer] + (view.byteOffset or 0), 0
    given = bytes(blob)
    for index, matrix in mended.items():
        accessor = document.accessors[index]
        view = document.bufferViews[accessor.bufferView]
        dtype = np.dtype(_COMPONENT_DTYPE[accessor.componentType]).newbyteorder("<")
        width = _COMPONENTS[accessor.type]
        values = np.ndarray((accessor.count, width), dtype, buffer=given, offset=view.byteOffset
                            + (accessor.byteOffset or 0), strides=(view.byteStride or dtype.itemsize * width,
                                                                   dtype.itemsize)).astype(np.float64)
        if accessor.normalized:
            values = np.maximum(values / _NORMALIZED_MAX[accessor.componentType], -1.0)
        if matrix is not None:
            values = values @ matrix[:, :2].T + matrix[:, 2]
        floats = values.astype("<f4")
        blob.extend(b"\0" * (-len(blob) % 4))
        document.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=floats.nbytes,
                                                         target=view.target))
        blob.extend(floats.tobytes())
        accessor.bufferView, accessor.byteOffset = len(document.bufferViews) - 1, 0
        accessor.componentType, accessor.normalized = pygltflib.FLOAT, False
        accessor.min, accessor.max = floats.min(axis=0).tolist(), floats.max(axis=0).tolist()
    document.buffers = [pygltflib.Buffer(byteLength=len(blob))]
    document.set_binary_blob(bytes(blob))
    if any(image.uri and not image.uri.startswith("data:") for image in document.images):
        document.convert_images(pygltflib.ImageFormat.DATAURI)  # the files beside a .gltf
    return trimesh.load(bytes_io.BytesIO(b"".join(document.save_to_bytes())), file_type="glb", process=False,
                        force=None)


def _read_assimp(path):
    """An .fbx's or .dae's meshes (assimp_py), every node's transform applied, as one
    trimesh.Trimesh, each with its UVs and material (_assimp_material: its diffuse
    colour, and its diffuse texture from the file beside it or embedded in the FBX)."""
    import assimp_py

    scene = assimp_py.import_file(str(path), assimp_py.Process_Triangulate | assimp_py.Process_PreTransformVertices
                                  | assimp_py.Process_JoinIdenticalVertices)
    embedded = _fbx_images(path.read_bytes())[0] if path.suffix.lower() == ".fbx" else {}
    materials = [_assimp_material(material, path.parent, embedded) for material in scene.materials]
    meshes = []
    for mesh in scene.meshes:
        if not mesh.num_indices or mesh.num_indices % 3:  # points or lines
            continue
        vertices = np.frombuffer(mesh.vertices, np.float32).reshape(-1, 3).astype(np.float64)
        faces = np.frombuffer(mesh.indices, np.uint32).reshape(-1, 3).astype(np.int64)
        uv = None
        if mesh.texcoords and mesh.num_uv_components and mesh.num_uv_components[0] >= 2:
            uv = np.frombuffer(mesh.texcoords[0], np.float32).reshape(len(vertices), -1)[:, :2].astype(np.float64)
        normals = np.frombuffer(mesh.normals, np.float32).reshape(-1, 3) if mesh.normals else None
        material = materials[mesh.material_index] if mesh.material_index < len(materials) else None
        look = None if material is None else trimesh.visual.TextureVisuals(
            uv=uv if uv is not None else np.zeros((len(vertices), 2)), material=material)
        meshes.append(trimesh.Trimesh(vertices, faces, vertex_normals=normals if normals is not None and len(normals)
                                      == len(vertices) else None, visual=look, process=False))
    if not meshes:
        raise ScanError("the file holds no mesh or point cloud")
    return meshes[0] if len(meshes) == 1 else _joined(meshes)


def _assimp_material(material: dict, folder: Path, embedded: dict):
    """A trimesh PBRMaterial of an assimp material: its name, diffuse colour and the
    diffuse texture's image (from its bytes, which then go into the GLB as they are):
    the file where the path says, or by its name beside the scan or in a textures
    folder beside it or its folder (as a download lays them out), or else the image the
    FBX embeds under that name (`embedded`: _fbx_images)."""
    import io as bytes_io

    import PIL.Image

    image = None
    for name in material.get("TEXTURES", {}).get(1, [])[:1]:  # assimp's diffuse textures
        name = str(name).replace("\\", "/")
        base = Path(name).name
        candidates = (folder / name, folder / base, folder / "textures" / base, folder.parent / "textures" / base)
        data = next((c.read_bytes() for c in candidates if not name.startswith("*") and c.is_file()),
                    embedded.get(base.lower()))
        if data is not None:
            try:
                image = PIL.Image.open(bytes_io.BytesIO(data))
            except (OSError, ValueError):  # not an image PIL reads: the mesh keeps its colour
                image = None
    colour = material.get("COLOR_DIFFUSE")
    factor = None
    if image is None and colour is not None and len(colour) >= 3:
        factor = np.clip(np.round(np.r_[np.asarray(colour[:3], float), material.get("OPACITY", 1.0)] * 255), 0, 255)
    return trimesh.visual.material.PBRMaterial(name=material.get("NAME"), baseColorTexture=image,
                                               baseColorFactor=None if factor is None else factor.astype(np.uint8))


def _fbx_images(data: bytes) -> tuple[dict, list[str]]:
    """A binary FBX's images: those it embeds (its Video objects' Content), by their
    file's name in lower case (what assimp names such a texture by), and the relative
    file names its textures and videos give. An ASCII FBX: none."""
    import struct

    if not data.startswith(b"Kaydara FBX Binary  \x00") or len(data) < 27:
        return {}, []
    record = struct.Struct("<QQQB" if struct.unpack_from("<I", data, 23)[0] >= 7500 else "<IIIB")
    embedded, relative = {}, []
    wanted = (b"Content", b"RelativeFilename", b"Filename", b"FileName")

    def first_bytes(offset, count):  # a node's first property, when it is a string or raw bytes
        kind = data[offset:offset + 1]
        if count and kind in (b"S", b"R"):
            (length,) = struct.unpack_from("<I", data, offset + 1)
            return data[offset + 5:offset + 5 + length]
        return None

    def walk(offset, end, image):
        while offset + record.size <= end:
            stop, count, length, name_length = record.unpack_from(data, offset)
            if stop <= offset or stop > end:  # the null record that ends a list (or a broken one)
                return
            name = data[offset + record.size:offset + record.size + name_length]
            start = offset + record.size + name_length
            if name in (b"Video", b"Texture"):
                fields = {}
                walk(start + length, stop, fields)
                if fields.get(b"RelativeFilename"):
                    relative.append(fields[b"RelativeFilename"].decode("utf-8", "replace").replace("\\", "/"))
                named = fields.get(b"RelativeFilename") or fields.get(b"Filename") or fields.get(b"FileName")
                if fields.get(b"Content") and named:
                    embedded[named.decode("utf-8", "replace").replace("\\", "/").rsplit("/", 1)[-1].lower()] = \
                        fields[b"Content"]
            elif image is not None and name in wanted:
                image[name] = first_bytes(start, count)
            else:
                walk(start + length, stop, None)
            offset = stop

    try:
        walk(27, len(data), None)
    except (struct.error, RecursionError):  # a record that is not what the format says
        pass
    return embedded, list(dict.fromkeys(relative))


def _read_usd(path):
    """A USD stage's meshes (usd-core), each placed by its world transform and its
    polygons cut into triangles (fans), as one trimesh.Trimesh; guides and proxies are
    left out, textures not read."""
    try:
        from pxr import Usd, UsdGeom
    except ImportError:
        raise ScanError(f"reading {path.suffix} needs usd-core: pip install 'scanrig[usd]'") from None
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception:  # usd-core's own message names its C++ source, not the file's fault
        stage = None
    if stage is None:
        raise ScanError(f"not a readable {path.suffix[1:].upper()} file (usd-core cannot open it as a stage)")
    time = Usd.TimeCode.Default()
    meshes = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh) or UsdGeom.Imageable(prim).ComputePurpose() in (UsdGeom.Tokens.guide,
                                                                                       UsdGeom.Tokens.proxy):
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get(time) or [], np.float64).reshape(-1, 3)
        sides = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], np.int64)
        corners = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], np.int64)
        if not len(points) or sides.sum() != len(corners):
            continue
        matrix = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))  # acts on row vectors
        triangles = np.maximum(sides - 2, 0)
        first = np.repeat(np.cumsum(sides) - sides, triangles)  # each fan's first corner
        step = np.arange(len(first)) - np.repeat(np.cumsum(triangles) - triangles, triangles) + 1
        fans = np.column_stack([corners[first], corners[first + step], corners[first + step + 1]])
        meshes.append(trimesh.Trimesh(points @ matrix[:3, :3] + matrix[3, :3], fans, process=False))
    if not meshes:
        raise ScanError("the file holds no mesh or point cloud")
    return trimesh.util.concatenate(meshes)


def _texture_transform(document, primitive):
    """(the 2x3 matrix of its base colour texture's KHR_texture_transform, the UV set it
    applies to) for a primitive, taken off the material; None when it has none."""
    if primitive.material is None:
        return None
    pbr = document.materials[primitive.material].pbrMetallicRoughness
    texture = pbr.baseColorTexture if pbr is not None else None
    transform = (texture.extensions or {}).pop("KHR_texture_transform", None) if texture is not None else None
    if transform is None:
        return None
    (dx, dy), (sx, sy) = transform.get("offset", (0.0, 0.0)), transform.get("scale", (1.0, 1.0))
    c, s = np.cos(transform.get("rotation", 0.0)), np.sin(transform.get("rotation", 0.0))
    # translation x rotation x scale, the extension's order
    matrix = np.array([[c * sx, s * sy, dx], [-s * sx, c * sy, dy]])
    return matrix, transform.get("texCoord", texture.texCoord or 0)


def _reason(error) -> str:
    """A reader's exception as the end of a one-line refusal: its first line that says
    something (cut to 120 characters), else its type."""
    return next((line.strip()[:120] for line in str(error).splitlines() if line.strip()), type(error).__name__)


def _from_trimesh(mesh):
    return _as_vertices(mesh.vertices), _as_faces(mesh.faces), None


def _as_vertices(vertices):
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ScanError(f"vertices must be an (n, 3) array, got shape {vertices.shape}")
    return vertices


def _as_faces(faces):
    faces = np.asarray(faces)
    if faces.size == 0:
        return np.zeros((0, 3), np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ScanError(f"faces must be an (m, 3) integer array, got {faces.dtype} {faces.shape}")
    return faces.astype(np.int64)


def _from_point_array(array):
    if not np.issubdtype(array.dtype, np.number) or array.ndim != 2 or array.shape[1] not in (3, 6):
        raise ScanError(f"a point array must be (n, 3) or (n, 6) numbers, got {array.dtype} {array.shape}")
    array = array.astype(np.float64)
    normals = array[:, 3:6] if array.shape[1] == 6 else None
    return array[:, :3], None, normals


def _read_zip(path, limits):
    """The one scan in a .zip, read with the archive's other files beside it (a
    scene.gltf with its buffers and textures, an OBJ with its .mtl and images). The
    archive's size unpacked is held to the limits as a file's; one of no scan or of
    several is refused by name."""
    import zipfile

    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError):
        raise ScanError("not a readable ZIP archive") from None
    with archive, tempfile.TemporaryDirectory(prefix="scanrig-zip-") as folder:
        members = [m for m in archive.infolist() if not m.is_dir()]
        limits.check_bytes(sum(m.file_size for m in members))
        scans = sorted(m.filename for m in members if Path(m.filename).suffix.lower() in SCAN_SUFFIXES
                       and not m.filename.startswith("__MACOSX/") and not Path(m.filename).name.startswith("._"))
        scans = [n for n in scans if Path(n).suffix.lower() not in NOT_SEARCHED] or scans  # not its licence.txt
        if not scans:
            raise ScanError("the .zip holds no scan (" + " ".join(SCAN_SUFFIXES) + ")")
        if len(scans) > 1:
            listed = ", ".join(scans[:4]) + (", ..." if len(scans) > 4 else "")
            raise ScanError(f"the .zip holds {len(scans)} scans ({listed}); zip one")
        try:
            archive.extractall(folder)  # zipfile keeps every name inside the folder
        except (zipfile.BadZipFile, OSError, ValueError) as error:
            raise ScanError(f"not a readable ZIP archive ({_reason(error)})") from None
        return _read(Path(folder) / scans[0], limits)  # what it returns holds its images' bytes


def named_files(path: Path, fetch) -> list[str]:
    """Each file a scan names (referenced_files, and those they name in turn), once:
    fetch(name) gives the local path of that file, or None where it is not there.
    Returns the names not there, sorted."""
    missing, wanted, seen = [], referenced_files(path), set()
    while wanted:
        name = wanted.pop()
        if name in seen:
            continue
        seen.add(name)
        target = fetch(name)
        if target is None:
            missing.append(name)
            continue
        wanted += [str(PurePosixPath(name).parent / more) for more in referenced_files(target)]
    return sorted(missing)


def missing_files(path: Path) -> list[str]:
    """The files a scan names that are not where it says, by the names it gives."""
    return named_files(path, lambda name: path.parent / name if (path.parent / name).is_file() else None)


def referenced_files(path: Path) -> list[str]:
    """The files a scan file refers to by relative name, which must lie beside it to
    be read: an OBJ's material libraries (.mtl), a material library's texture maps, a
    .gltf's buffers and images (not data URIs), a COLLADA file's images, a binary
    FBX's textures. Names as written, '/'-separated; for the other formats none."""
    import json
    import re
    from urllib.parse import unquote

    suffix = path.suffix.lower()
    data = path.read_bytes() if suffix in (".obj", ".mtl", ".gltf", ".dae", ".fbx") else b""
    if suffix == ".fbx":  # its textures' files, but for those it embeds
        embedded, names = _fbx_images(data)
        return [name for name in names if name and name.rsplit("/", 1)[-1].lower() not in embedded]
    if suffix == ".obj":  # the word found, then its line's start checked: a pattern anchored at
        # every line's start took 0.58 s on a 69 MB OBJ, this 0.03 s
        names = [m.group(1).rstrip() for m in re.finditer(rb"mtllib[ \t]+([^\r\n]*)", data)
                 if not data[data.rfind(b"\n", 0, m.start()) + 1:m.start()].strip()]
    elif suffix == ".mtl":  # a map's options (-bm 1, -o u v) come before its file name
        names = [line.split()[-1] for line in re.findall(
            rb"^[ \t]*(?:map_\w+|bump|disp|decal|refl|norm)[ \t]+(.+?)[ \t]*\r?$", data, re.M | re.I)]
    elif suffix == ".dae":
        names = [n for n in re.findall(rb"<init_from>\s*([^<]+?)\s*</init_from>", data) if b"." in n]
    elif suffix == ".gltf":
        try:
            document = json.loads(data)
        except ValueError:
            return []
        names = [entry.get("uri", "").encode() for key in ("buffers", "images") for entry in document.get(key, [])
                 if isinstance(entry, dict)]
        names = [unquote(n.decode()).encode() for n in names if n and not n.startswith(b"data:")]
    else:
        return []
    return [n.decode("utf-8", "replace").replace("\\", "/") for n in names if n]


def _read_text_points(path, header_lines: int = TEXT_HEADER_LINES):
    """A text point cloud's points (n, 3), with their normals as columns 3 to 5 if it
    holds any: the first three columns after the position that are unit vectors on
    nearly every line (exports also write colours, 0-255 or 0-1, and intensities); and
    their colours (n, 4) uint8 RGBA, the first three other columns after the position
    that hold whole numbers from 0 to 255 on every line, or None.
    Numbers apart by spaces or commas; lines before the first of 3 or more numbers (up to
    header_lines: names, a .pts file's count) are skipped."""
    with open(path, "rb") as file:
        head = [file.readline().decode("latin-1") for _ in range(header_lines + 1)]
    delimiter = "," if any("," in line for line in head) else None
    skip = next((i for i, line in enumerate(head) if number_row(line, delimiter)), None)
    if skip is None:
        raise ScanError("no line of 3 or more numbers at its start: not a point cloud")
    try:
        array = np.loadtxt(path, dtype=np.float64, comments="#", delimiter=delimiter, skiprows=skip, ndmin=2)
    except Exception:
        raise ScanError("not a readable point cloud (expected the same count of numbers, 3 or more, "
                        "on every line)") from None
    starts = range(3, array.shape[1] - 2)
    normal = next((start for start in starts if np.mean(np.abs(np.linalg.norm(
        array[:, start:start + 3], axis=1) - 1.0) < 0.01) >= 0.99), None)
    rgb = next((start for start in starts if (normal is None or abs(start - normal) >= 3) and np.all(
        (array[:, start:start + 3] == np.rint(array[:, start:start + 3]))
        & (array[:, start:start + 3] >= 0) & (array[:, start:start + 3] <= 255))), None)
    colours = None if rgb is None else _eight_bit_rgba(array[:, rgb:rgb + 3])
    if normal is None:
        return array[:, :3], colours
    return np.hstack([array[:, :3], array[:, normal:normal + 3]]), colours


def _read_scanner_points(path, limits):
    """A .pcd's (pypcd4: ascii, binary or compressed), a .las/.laz's (laspy) or an
    .e57's (pye57: every station's scan, placed by its pose, its invalid points left
    out) points (n, 3), with a .pcd's normals (normal_x, _y, _z) as columns 3 to 5 if
    it has them; and their colours (n, 4) uint8 RGBA, or None where the file has none
    (a .pcd's packed rgb, a LAS's or E57's red, green and blue). The points a depth
    camera's organised cloud leaves empty (NaN) are dropped. A LAS's or E57's count is
    checked against `limits` before they are read (a .laz holds ten times its size)."""
    suffix = path.suffix.lower()
    rgb = None
    try:
        if suffix == ".pcd":
            import pypcd4

            cloud = pypcd4.PointCloud.from_path(path)
            fields = ("x", "y", "z") + (("normal_x", "normal_y", "normal_z")
                                        if {"normal_x", "normal_y", "normal_z"} <= set(cloud.fields) else ())
            array = np.asarray(cloud.numpy(fields), np.float64)
            packed = next((name for name in ("rgb", "rgba") if name in cloud.fields), None)
            if packed:  # 0x00RRGGBB in a float's or an integer's four bytes
                code = np.ascontiguousarray(cloud.pc_data[packed]).view(np.uint32)
                rgb = np.column_stack([(code >> 16) & 255, (code >> 8) & 255, code & 255])
        elif suffix == ".e57":
            import pye57

            e57 = pye57.E57(str(path))
            limits.check_points(sum(e57.get_header(i).point_count for i in range(e57.scan_count)))
            scans = [e57.read_scan(i, transform=True, ignore_missing_fields=True, colors=True)
                     for i in range(e57.scan_count)]
            array = np.vstack([np.zeros((0, 3))] + [np.column_stack([scan["cartesianX"], scan["cartesianY"],
                                                                   scan["cartesianZ"]]) for scan in scans])
            colour = ("colorRed", "colorGreen", "colorBlue")
            if scans and all(all(name in scan for name in colour) for scan in scans):
                rgb = np.vstack([np.column_stack([scan[name] for name in colour]) for scan in scans])
        else:
            import laspy

            with laspy.open(path) as reader:
                limits.check_points(reader.header.point_count)
                points = reader.read()
            array = np.column_stack([points.x, points.y, points.z]).astype(np.float64)
            if {"red", "green", "blue"} <= set(points.point_format.dimension_names):
                rgb = np.column_stack([points.red, points.green, points.blue])
    except ScanError:
        raise
    except Exception as error:
        raise ScanError(f"not a readable {suffix[1:].upper()} point cloud ({_reason(error)})") from None
    finite = np.isfinite(array[:, :3]).all(axis=1)
    return array[finite], None if rgb is None else _eight_bit_rgba(np.asarray(rgb)[finite])


def _eight_bit_rgba(rgb) -> np.ndarray:
    """(n, 4) uint8 from (n, 3) colours in 0-255, or in 16 bits (LAS's, and an E57's
    that says so by a value over 255)."""
    rgb = np.asarray(rgb, np.float64)
    if rgb.size and rgb.max() > 255:
        rgb = rgb / 257.0
    return np.column_stack([np.clip(np.rint(rgb), 0, 255), np.full(len(rgb), 255)]).astype(np.uint8)


def number_row(line: str, delimiter=None) -> bool:
    """Whether a line holds 3 or more numbers (and nothing else), apart by the delimiter
    (None: whitespace): a row of a text point cloud."""
    try:
        return len([float(word) for word in line.split(delimiter)]) >= 3
    except ValueError:
        return False


def _check_ply_header(path, limits):
    """Refuse an over-sized PLY from its header, before reading the body."""
    with open(path, "rb") as file:
        head = file.read(4096)
    if not head.startswith(b"ply"):
        raise ScanError("not a PLY file (missing 'ply' header)")
    counts = {}
    for line in head.split(b"\n"):
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[2].isdigit():
            counts[parts[1]] = int(parts[2])
        if line.strip() == b"end_header":
            break
    if counts.get(b"face"):
        limits.check_faces(counts[b"face"])
    else:
        limits.check_points(counts.get(b"vertex", 0))


def _ply_normals(geometry):
    """Per-vertex normals stored in a PLY's vertex element, if any. trimesh keeps a
    binary PLY's element as a structured array and an ASCII one's as a dict of columns."""
    raw = geometry.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is None:
        return None
    names = (raw.dtype.names or ()) if isinstance(raw, np.ndarray) else raw
    if not all(k in names for k in ("nx", "ny", "nz")):
        return None
    return np.column_stack([np.ravel(raw[k]) for k in ("nx", "ny", "nz")]).astype(np.float64)


# ---------------------------------------------------------------- cleaning

def _clean_mesh(vertices, faces, options: CleanOptions):
    """Drop bad vertices and faces, then debris and flat pieces (floors, walls).
    Returns vertices, faces, the Levels its dropped pieces give, and (f,) bool over the
    faces given: those of the pieces dropped as no part of the body (a floor, a pole,
    debris; not those inside it)."""
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ScanError("the mesh has faces that point at missing vertices")
    not_body = np.zeros(len(faces), bool)
    finite = np.isfinite(vertices).all(axis=1)
    given = np.flatnonzero(finite[faces].all(axis=1))  # each face's place in the faces given
    faces = faces[given]
    vertices, faces = weld(vertices, faces)
    finite = np.isfinite(vertices).all(axis=1)
    vertices, faces = _zip_cracks(vertices, faces, options.crack_width * np.ptp(vertices[finite], axis=0).max())
    # degenerate: a repeated index or (numerically) zero area
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces, given = faces[keep], given[keep]
    if len(faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), Levels(), not_body
    area = _face_areas(vertices, faces)
    extent = np.ptp(vertices[finite], axis=0).max()
    keep = area > 1e-14 * extent ** 2
    faces, area, given = faces[keep], area[keep], given[keep]
    # duplicates: the same three vertices in any order
    ordered = np.sort(faces, axis=1).astype(np.int64, copy=False)
    n = len(vertices)
    if n < 2 ** 21:  # one key per face, n^3 < 2^63: sorted as the lexical sort would, in a third of its time
        order = np.argsort((ordered[:, 0] * n + ordered[:, 1]) * n + ordered[:, 2], kind="stable")
    else:
        order = np.lexsort((ordered[:, 2], ordered[:, 1], ordered[:, 0]))
    ranked = np.take(ordered, order, axis=0)
    repeat = np.zeros(len(faces), bool)
    repeat[order[1:]] = (ranked[1:] == ranked[:-1]).all(axis=1)
    faces, area, given = faces[~repeat], area[~repeat], given[~repeat]
    if len(faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), Levels(), not_body
    kept, outside, levels = _keep_body_components(vertices, faces, area, options)
    not_body[given[outside]] = True
    faces = faces[kept]
    # drop unreferenced vertices, keeping the original order of the others
    used = np.zeros(len(vertices), bool)
    used[faces] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[faces], levels, not_body


def weld(vertices, faces):
    """Merge vertices at exactly the same position (STL soups, UV and normal seams).

    Without it every seam would look like a hole and every STL triangle like a piece.
    The first copy of each vertex is kept, in the input's order, so the result does not
    depend on where the scan sits in space.
    """
    index = same_position(vertices)
    _, first = np.unique(index, return_index=True)  # numbered in the order of first copies
    return vertices[first], index[faces]


def _zip_cracks(vertices, faces, width):
    """Merge the vertices of open boundaries that lie within a crack's width of each
    other and within half their shortest edge: the copies of one vertex moved apart (a
    seam whose copies were noised on their own, a triangle soup whose corners were).
    Each merged vertex goes to its copies' mean. A closed surface is left as it is, the
    half-edge bound keeps a boundary from being merged along itself, and a group that
    would join two corners of one face (near copies of distinct vertices chained
    together) is left open."""
    n = len(vertices)
    following = np.roll(faces, -1, axis=1).astype(np.int64, copy=False)  # each corner's edge to the next
    key = np.minimum(faces, following)  # keyed by (low, high) alone, in place: a 1.7M-face scan's arrays are big
    np.maximum(faces, following, out=following)
    key *= n
    key += following
    key = key.ravel()
    keys, count = np.unique(key, return_counts=True)
    boundary = np.unique(np.concatenate([keys[count == 1] // n, keys[count == 1] % n]))
    if not len(boundary):
        return vertices, faces
    edges = np.column_stack([key // n, key % n])
    length = np.linalg.norm(np.take(vertices, edges[:, 0], axis=0) - np.take(vertices, edges[:, 1], axis=0), axis=1)
    shortest = np.full(n, np.inf)
    np.minimum.at(shortest, edges[:, 0], length)
    np.minimum.at(shortest, edges[:, 1], length)
    reach = np.minimum(width, 0.5 * shortest[boundary])
    points = vertices[boundary]
    pairs = cKDTree(points).query_pairs(float(reach.max()), output_type="ndarray")
    gap = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
    pairs = pairs[gap < np.minimum(reach[pairs[:, 0]], reach[pairs[:, 1]])]
    if not len(pairs):
        return vertices, faces
    m = len(boundary)
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    groups, group = scipy.sparse.csgraph.connected_components(graph, directed=False)
    first = np.full(groups, m)
    np.minimum.at(first, group, np.arange(m))  # each group's first copy stands for it
    vertex_group = np.full(n, -1)
    vertex_group[boundary] = group
    corner = vertex_group[faces]
    collapsed = np.zeros(len(faces), bool)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        collapsed |= (corner[:, a] == corner[:, b]) & (corner[:, a] >= 0)
    stuck = corner[collapsed].ravel()
    merges = np.ones(groups, bool)
    merges[stuck[stuck >= 0]] = False
    index = np.arange(n)
    mine = merges[group]
    index[boundary[mine]] = boundary[first[group[mine]]]
    size = np.bincount(group[mine], minlength=groups)
    vertices = vertices.copy()
    for axis in range(3):
        total = np.bincount(group[mine], points[mine, axis], minlength=groups)
        vertices[boundary[first[size > 0]], axis] = total[size > 0] / size[size > 0]
    return vertices, index[faces]


def _face_areas(vertices, faces):
    """(m,) float: triangle areas."""
    v0, v1, v2 = (np.take(vertices, faces[:, i], axis=0) for i in range(3))
    return triangle_areas(v1 - v0, v2 - v0)


def triangle_areas(e1, e2):
    """(m,) float: areas of the triangles spanned by edge vectors e1, e2 (m, 3).

    The cross product written out: np.cross on (m, 3) arrays is several times slower.
    """
    return 0.5 * np.sqrt((e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]) ** 2
                         + (e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]) ** 2
                         + (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) ** 2)


def _keep_body_components(vertices, faces, area, options: CleanOptions):
    """Keep the connected pieces that make up the body; drop debris and flat slabs.
    Returns (f,) bool twice: the faces kept, and those of the pieces dropped as no part
    of the body (not those dropped inside it); and the Levels the dropped pieces give."""
    n = len(vertices)
    edges = face_edges(faces)[:2 * len(faces)]
    graph = scipy.sparse.coo_matrix((np.ones(len(edges), np.int8), (edges[:, 0], edges[:, 1])),
                                    shape=(n, n))
    count, vertex_label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    # number the pieces that have faces 0..k-1 (unreferenced vertices are pieces too)
    present = np.zeros(count, bool)
    present[vertex_label[faces[:, 0]]] = True
    if present.sum() == 1:
        return np.ones(len(faces), bool), np.zeros(len(faces), bool), Levels()
    label = (np.cumsum(present) - 1)[vertex_label[faces[:, 0]]]
    def normals(mask):  # unit normals of the faces in mask, asked for a floor's faces only
        f = faces[mask]
        v0 = vertices[f[:, 0]]
        return np.cross(vertices[f[:, 1]] - v0, vertices[f[:, 2]] - v0) / np.maximum(2 * area[mask], 1e-300)[:, None]

    keep, big, levels = _body_pieces(vertices[faces[:, 0]], area, label, int(present.sum()), options, normals)
    largest = np.argmax(np.bincount(label, area))
    inner = _inner_pieces(vertices, faces, label, big, keep & ~big, options)
    pieces = np.arange(len(big))
    for piece in np.flatnonzero(keep & big & (pieces != largest)):
        inner |= _inner_pieces(vertices, faces, label, keep & big & (pieces != piece), pieces == piece, options)
    return keep[label] & ~inner[label], ~keep[label], levels


def _inner_pieces(vertices, faces, label, outer, candidates, options: CleanOptions):
    """(count,) bool: the candidate pieces that lie inside the outer ones (generalized
    winding number of the outer pieces' faces above inner_winding at their vertices): an
    avatar's eyes and teeth, a mouth bag a hole cut loose, or a big piece other than
    the largest inside the others (an inner garment layer, a body under its clothes).
    Kept, they would add skin inside the body."""
    if not candidates.any() or not outer.any():
        return np.zeros(len(outer), bool)
    in_candidate = candidates[label]
    corners = np.unique(faces[in_candidate])
    corners = corners[:: max(1, len(corners) // 5000)]  # a sample is enough for a mean
    vertex_piece = np.full(len(vertices), -1)
    vertex_piece[faces[in_candidate]] = label[in_candidate][:, None]
    winding = WindingNumbers(vertices, faces[outer[label]])(vertices[corners])
    pieces = vertex_piece[corners]
    mean = np.bincount(pieces, winding, len(outer)) / np.maximum(np.bincount(pieces, minlength=len(outer)), 1)
    return candidates & (mean > options.inner_winding)


def _body_pieces(points, weight, label, count, options: CleanOptions, normals=None):
    """Which of `count` labelled pieces to keep: the big, non-flat ones and the small
    ones that touch them.

    points : (n, 3) float, weight : (n,) float (area or 1), label : (n,) int in [0, count),
    normals : function (n,) bool mask -> (m, 3) unit face normals, or None (points)
    Returns keep, big : (count,) bool, and the Levels the dropped pieces give
    """
    total = np.bincount(label, weight, minlength=count)
    mean = np.stack([np.bincount(label, weight * points[:, i], minlength=count)
                     for i in range(3)], axis=1) / np.maximum(total, 1e-300)[:, None]
    centred = points - mean[label]
    cov = np.empty((count, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.bincount(
                label, weight * centred[:, i] * centred[:, j], minlength=count)
    cov /= np.maximum(total, 1e-300)[:, None, None]
    eigenvalues, axes = np.linalg.eigh(cov)  # ascending
    spread = np.sqrt(np.maximum(eigenvalues, 0))
    # a flat piece is a floor, wall or turntable, never a body (a 3 cm slab of 80 cm is
    # 4 % as thick as wide; a limb or torso is 30 % and more)
    flat = spread[:, 0] < options.flat * np.maximum(spread[:, 1], 1e-300)
    solid = np.where(flat, 0.0, total)
    solid[_straight_rods(centred, weight, label, axes, spread, solid, options)] = 0.0
    if solid.max() <= 0:
        largest = total >= total.max()  # all flat: keep the largest, the shape check decides
        return largest, largest, Levels()
    big = solid >= options.big_share * solid.max()
    # a small piece is the body's too when it touches a big one: a hand cut off by a
    # hole, or an avatar's separate face, hair and clothes (Rocketbox has up to 80
    # pieces); or when it is as long and large as a hand (part_min_length and _area),
    # not thin and lies near one (part_max_gap): a head or a forearm that a bite out
    # of the neck or the elbow cut loose. Debris is smaller and floats further off, a
    # floor's fragments are thin or boxy, a pole is a straight rod.
    small = np.flatnonzero((solid > 0) & ~big)
    in_big = big[label]
    size = float(np.ptp(points[in_big], axis=0).max())  # the body's
    touching = np.zeros(count, bool)
    if len(small):
        tree = _thinned_tree(points[in_big])
        in_small = np.isin(label, small)
        gap, _ = tree.query(points[in_small], distance_upper_bound=options.part_max_gap * size)
        nearest = np.full(count, np.inf)
        np.minimum.at(nearest, label[in_small], gap)
        touching = nearest <= options.touch_gap * size
        length = _lengths(spread)
        thick = spread[:, 0] >= options.floor_thin * spread[:, 1]  # not a fragment of a floor
        sizeable = (length >= options.part_min_length * size) & (total >= options.part_min_area * total[big].sum())
        for piece in np.flatnonzero(~touching & np.isfinite(nearest) & thick & sizeable):
            touching[piece] = not (_is_rod(piece, centred, weight, label, axes, spread, options)
                                   or _is_boxy(piece, weight, label, normals, options))
    keep = big | touching
    floor_up, floor = _floor_up(points, weight, label, total, size, keep, big, spread, mean, axes, options, normals)
    keep &= ~floor  # a fragment of the floor touching a foot goes too
    if floor_up is not None:
        levels = Levels(floor_up, floor_area=float(total[floor].sum() / total[big].sum()))
    else:
        levels = Levels(pole_axis=_pole_axis(points, label, total, size, keep, big, centred, weight, axes, spread,
                                             options))
    return keep, big, levels


def _thinned_tree(points):
    """A k-d tree of at most about 200,000 of the points, evenly taken: enough to tell
    how near a piece comes to the body, on a scan of millions."""
    return cKDTree(points[:: max(1, len(points) // 200_000)])


def _floor_up(points, weight, label, total, size, keep, big, spread, mean, axes, options: CleanOptions, normals=None):
    """The floor the body stands on: the dropped thin pieces (slabs and fragments of a
    floor, a turntable) and the small ones kept for touching the body that lie in one
    plane with the largest dropped one, when the body's lowest point is within
    floor_gap of the body's size from that plane and the body is tall along it (at
    least floor_min_height of its size: a body lying on a table is not).

    points, weight, label, normals : as _body_pieces; total : (count,) the pieces'
    weights; size : the body's largest extent; keep, big : (count,) bool, the body's
    pieces and its big ones; spread, mean, axes : per piece (ascending spreads,
    centroid, principal axes as columns).
    Returns the floor's normal pointing to the body (or None) and its pieces (count,) bool."""
    none = None, np.zeros(len(keep), bool)
    thin = ~big & (spread[:, 0] < options.floor_thin * spread[:, 1]) & (total >= options.floor_min_area * total[big].sum())
    if not (thin & ~keep).any():
        return none
    largest = np.flatnonzero(thin & ~keep)[np.argmax(total[thin & ~keep])]
    normal = axes[:, :, 0]
    n = normal[largest]
    plane = thin & (np.abs(normal @ n) > np.cos(np.radians(options.floor_plane_deg))) \
        & (np.abs((mean - mean[largest]) @ n) < options.floor_gap * size)
    if normals is not None:  # a box's corners bias its spread; its top and bottom faces do not
        in_plane = plane[label]
        face_normal, face_weight = normals(in_plane), weight[in_plane]
        mine = np.abs(face_normal @ n) > np.cos(np.radians(options.floor_face_deg))
        n = unit((face_weight[mine] * np.sign(face_normal[mine] @ n)) @ face_normal[mine])
    else:
        n = unit((total[plane] * np.sign(normal[plane] @ n)) @ normal[plane])
    height = (points[big[label]] - mean[largest]) @ n
    if np.median(height) < 0:
        n, height = -n, -height
    if abs(height.min()) > options.floor_gap * size or np.ptp(height) < options.floor_min_height * size:
        return none
    return n, plane


def _straight_rods(centred, weight, label, axes, spread, solid, options: CleanOptions):
    """(count,) bool: the big pieces (see _body_pieces) other than the largest that
    are straight rods (_is_rod). A scanner's pole beside the body; kept, the
    segmentation takes it for a limb and the skeleton goes wrong (all 4 of the
    synthetic val scans with such a pole). The small rods of an avatar's gear are
    left to the touching rule."""
    rod = np.zeros(len(solid), bool)
    big = (solid >= options.big_share * solid.max()) & (solid < solid.max())
    for piece in np.flatnonzero(big):
        rod[piece] = _is_rod(piece, centred, weight, label, axes, spread, options)
    return rod


def _lengths(spread) -> np.ndarray:
    """Each piece's length from its spread along its long axis (a uniform rod's)."""
    return np.sqrt(12.0) * spread[:, 2]


def _is_boxy(piece, weight, label, normals, options: CleanOptions) -> bool:
    """Made of planes square to each other, as a fragment of a floor slab: most of its
    area (box_share) faces along three square directions (within box_deg; the first
    that of its largest face). Skin curves. False for points (normals None)."""
    if normals is None:
        return False
    mine = label == piece
    n, area = normals(mine), weight[mine]
    first = n[np.argmax(area)]
    across = np.abs(n @ first) < np.sin(np.radians(options.box_deg))
    if not across.any():
        return False
    second = n[across][np.argmax(area[across])]
    square = np.stack([first, second, np.cross(first, second)])
    facing = np.abs(n @ square.T).max(axis=1) > np.cos(np.radians(options.box_deg))
    return bool(area[facing].sum() > options.box_share * area.sum())


def _is_rod(piece, centred, weight, label, axes, spread, options: CleanOptions) -> bool:
    """A straight rod: slender (rod_slenderness: five times longer than wide), its points
    all at one distance from its long axis (their spread under rod_roundness of the
    mean). A limb tapers and bends."""
    if spread[piece, 1] >= options.rod_slenderness * spread[piece, 2]:
        return False
    mine = label == piece
    axis = axes[piece][:, 2]
    points, w = centred[mine], weight[mine]
    radial = np.linalg.norm(points - np.outer(points @ axis, axis), axis=1)
    mean = np.average(radial, weights=w)
    return bool(np.sqrt(np.average((radial - mean) ** 2, weights=w)) < options.rod_roundness * mean)


def _pole_axis(points, label, total, size, keep, big, centred, weight, axes, spread, options: CleanOptions):
    """(3,) unit axis (no sign) of the longest straight rod (_is_rod) dropped as not
    the body's, at least pole_min_length of the body's size long and floor_min_area of
    its area, that stands apart from every piece kept (beyond touch_gap): a scanner's
    pole, which stands upright beside the body; or None. A rod hanging from the
    avatar's gear (a baton in its holster) is not one. (Arguments as _floor_up's.)"""
    length = _lengths(spread)
    candidates = np.flatnonzero(~keep & (total >= options.floor_min_area * total[big].sum())
                                & (length >= options.pole_min_length * size))
    rods = [k for k in candidates[np.argsort(-length[candidates])]
            if _is_rod(k, centred, weight, label, axes, spread, options)]
    if not rods:
        return None
    tree = _thinned_tree(points[keep[label]])
    for rod in rods:
        gap, _ = tree.query(points[label == rod], distance_upper_bound=options.touch_gap * size)
        if not np.isfinite(gap).any():
            return axes[rod][:, 2]
    return None


def _clean_points(vertices, normals, colours, options: CleanOptions):
    """The finite points, each position once, without debris and floors; their normals
    and colours (each None or per point) with them; and the Levels the dropped give."""
    finite = np.isfinite(vertices).all(axis=1)
    if normals is not None:
        finite &= np.isfinite(normals).all(axis=1)
    kept = np.flatnonzero(finite)
    if len(kept) == 0:
        return vertices[kept], None if normals is None else normals[kept], None, Levels()
    _, first = np.unique(vertices[kept], axis=0, return_index=True)
    kept = kept[np.sort(first)]
    vertices = vertices[kept]
    normals = normals[kept] if normals is not None else None
    if normals is not None:
        length = np.linalg.norm(normals, axis=1)
        normals = normals / np.where(length > 0, length, 1.0)[:, None]
        if (length == 0).mean() > 0.5:
            normals = None  # mostly missing: estimate them later instead
    keep, levels = _point_body_mask(vertices, options)
    return (vertices[keep], normals[keep] if normals is not None else None,
            colours[kept[keep]] if colours is not None else None, levels)


def _point_body_mask(points, options: CleanOptions):
    """Drop point clusters that are debris or flat (floor) by voxel connectivity.
    Returns the points kept and the Levels the dropped clusters give."""
    extent = np.ptp(points, axis=0).max()
    if extent <= 0 or len(points) < 10:
        return np.ones(len(points), bool), Levels()
    # voxels of a share of the extent link points of one body, debris stays apart
    voxel = extent / options.point_voxels
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    grid = np.zeros(keys.max(axis=0) + 1, bool)
    grid[tuple(keys.T)] = True
    labels, count = scipy.ndimage.label(grid, structure=np.ones((3, 3, 3)))
    if count <= 1:
        return np.ones(len(points), bool), Levels()
    label = labels[tuple(keys.T)] - 1
    keep, _, levels = _body_pieces(points, np.ones(len(points)), label, count, options)
    return keep[label], levels


def _check_shape(vertices):
    if len(vertices) < 3:
        return  # too few to have a shape: the point count check says so
    centred = vertices - vertices.mean(axis=0)
    spread = np.linalg.svd(centred[:: max(1, len(centred) // 100_000)], compute_uv=False)
    if spread[0] <= 0:
        raise ScanError("all points are the same point")
    if spread[1] < 1e-3 * spread[0]:
        raise ScanError("all points lie on a line; this is not a body")
    if spread[2] < 1e-3 * spread[0]:
        raise ScanError("all points lie in a plane; this is not a body")


def _resolve_units(vertices, units):
    extent = float(np.ptp(vertices, axis=0).max())
    lo, hi = HUMAN_EXTENT_M
    if units == "auto":
        detected = detect_units(extent)
        if detected is None:
            raise ScanError(f"its size ({extent:.4g} units across) is not a human's in m, cm "
                            f"or mm; is it a person? (say --units if it is)")
        return detected
    metres = extent * UNIT_SCALE[units]
    if not lo / 5 <= metres <= hi * 2:
        hint = detect_units(extent)
        raise ScanError(f"in {units} it is {metres:.3g} m across, not a human size"
                        + (f"; did you mean --units {hint}?" if hint else ""))
    return units


# ---------------------------------------------------------------- writing

def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_CREATE_MODE = _umask_mode()


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file beside `path`; rename it onto `path` only on success.

    A crash or an exception leaves no half-written `path` behind.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.chmod(tmp, _CREATE_MODE)  # mkstemp makes 0600; outputs get what open() would give
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_points_ply(path, points, **scalars):
    """Write a binary PLY point cloud with optional per-point float properties, atomically.

    points : (n, 3) float; scalars : name -> (n,) float (e.g. radius=...)
    """
    points = np.asarray(points, np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + [(k, "<f4") for k in scalars]
    table = np.empty(len(points), dtype=fields)
    table["x"], table["y"], table["z"] = points.T
    for name, values in scalars.items():
        table[name] = values
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property float {name}" for name, _ in fields] + ["end_header"]
    with atomic_write(path) as file:
        file.write(("\n".join(header) + "\n").encode("ascii"))
        file.write(table.tobytes())
