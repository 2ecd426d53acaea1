"""Scan damage: what a body scanner and photogrammetry do to a clean body.

Every operation takes an upright body mesh in metres (body frame: +X left, +Y up, +Z
facing) and a seeded generator, and returns the damaged arrays; `damage_scan` draws
which ones to apply, with what strength, and records it.
"""
from __future__ import annotations

import numpy as np
import scipy.ndimage
import trimesh
from scipy.spatial import cKDTree

from ..io import weld
from ..skeleton import JOINT_INDEX, JOINT_NAMES, nearest_bone

J = JOINT_INDEX

# probability of each operation
PROBABILITY = {
    "clothing": 0.75, "decimate": 0.3, "noise": 0.7, "holes": 0.6, "chunk": 0.2,
    "floor": 0.35, "debris": 0.4, "prop": 0.2,
}


def damage_scan(vertices, faces, joints, rng):
    """Apply a random selection of damage operations.

    vertices : (v, 3) float, faces : (f, 3) int, joints : (21, 3) float (body frame, m)
    Returns vertices, faces, is_body (v,) bool (False for props, floor and debris),
    and a record: dict operation -> its parameters.
    """
    record = {}
    if rng.random() < PROBABILITY["clothing"]:
        vertices, faces, record["clothing"] = clothe_and_remesh(vertices, faces, joints, rng)
    if rng.random() < PROBABILITY["decimate"] and len(faces) > 30_000:
        keep = float(rng.uniform(0.3, 0.7))
        vertices, faces = decimate(vertices, faces, keep)
        record["decimate"] = {"kept": keep}
    if rng.random() < PROBABILITY["noise"]:
        sigma = float(rng.uniform(0.0005, 0.003))
        vertices = vertices + _noise_per_position(vertices, rng.normal(scale=sigma, size=vertices.shape))
        record["noise"] = {"sigma_m": sigma}
    if rng.random() < PROBABILITY["holes"]:
        vertices, faces, record["holes"] = holes(vertices, faces, joints, rng)
    if rng.random() < PROBABILITY["chunk"]:
        faces, record["chunk"] = missing_chunk(vertices, faces, rng)
    is_body = np.ones(len(vertices), bool)
    extras = []
    if rng.random() < PROBABILITY["floor"]:
        extras.append(floor(vertices, rng))
        record["floor"] = {"kind": extras[-1][2]}
    if rng.random() < PROBABILITY["debris"]:
        extras.append(debris(vertices, rng))
        record["debris"] = {"pieces": extras[-1][2]}
    if rng.random() < PROBABILITY["prop"]:
        extras.append(prop(vertices, rng))
        record["prop"] = {"kind": extras[-1][2]}
    for extra_v, extra_f, _ in extras:
        faces = np.vstack([faces, extra_f + len(vertices)])
        vertices = np.vstack([vertices, extra_v])
        is_body = np.concatenate([is_body, np.zeros(len(extra_v), bool)])
    return vertices, faces, is_body, record


def _noise_per_position(vertices, noise):
    """The noise of the first copy of each position, for every copy of it: a mesh split
    at UV or normal seams (Rocketbox avatars) keeps its seams closed, as a scanner's
    noise moves the surface, not the file's vertex copies. A welded mesh (anny's) gets
    `noise` unchanged."""
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    return noise[first[inverse.reshape(-1)]]


# ---------------------------------------------------------------- clothing and re-meshing

def clothe_and_remesh(vertices, faces, joints, rng, voxel=None):
    """Clothing and hair bulk, a skirt or dress now and then, shoes; re-meshed by
    marching cubes at scanner resolution, as photogrammetry meshes come out.

    The body's signed distance on a grid is lowered by a per-region offset (tops,
    trousers, hair on the top and back of the head, shoes), and a skirt is the union
    with a flared tube around both thighs.
    """
    voxel = float(rng.uniform(0.008, 0.012)) if voxel is None else voxel
    offsets = {
        "torso": rng.uniform(0.0, 0.03) * (rng.random() < 0.85),
        "arms": rng.uniform(0.0, 0.02) * (rng.random() < 0.6),
        "legs": rng.uniform(0.0, 0.025) * (rng.random() < 0.8),
        "hair": rng.uniform(0.0, 0.04) * (rng.random() < 0.7),
        "shoes": rng.uniform(0.005, 0.02) * (rng.random() < 0.7),
    }
    standing = joints[J["hips"], 1] - 0.5 * (joints[J["l_knee"], 1] + joints[J["r_knee"], 1]) > 0.3
    skirt = _skirt(joints, rng) if standing and rng.random() < 0.2 else None
    band = max(offsets.values()) + 2 * voxel  # offsets move the surface only this far
    low = vertices.min(axis=0) - band
    shape = np.ceil((vertices.max(axis=0) + band - low) / voxel).astype(int) + 1
    field = _offset_field(vertices, faces, _vertex_offsets(vertices, joints, offsets), low, shape, voxel, band)
    if skirt is not None:
        grid = low + voxel * np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
        field = np.minimum(field, skirt(grid.reshape(-1, 3)).reshape(shape))
    from skimage.measure import marching_cubes

    verts, tris, _, _ = marching_cubes(field, level=0.0, spacing=(voxel,) * 3)
    return verts + low, tris.astype(np.int64), {
        "voxel_m": round(voxel, 4), "skirt": skirt is not None,
        **{k: round(float(v), 4) for k, v in offsets.items()}}


def _offset_field(vertices, faces, vertex_offset, low, shape, voxel, band):
    """(shape) float: the body's signed distance (negative inside) minus the offset of
    the nearest body vertex, on a grid; exact where it is near zero.

    Inside is the filled voxelised surface (the posed body is closed). A first pass
    measures to the centres of the surface voxels; the voxels that pass puts within
    1.5 voxels of the offset surface get the exact distance to dense surface samples,
    and the surface voxels among them their side from the sample's normal.
    """
    from ..interior import _face_samples

    points_on_faces, face = _face_samples(vertices, faces, 0.5 * voxel, return_faces=True,
                                          vertices_cover=True)
    samples = np.vstack([vertices, points_on_faces])
    sample_vertex = np.concatenate([np.arange(len(vertices)), faces[face, 0]])
    keys = np.clip(np.floor((samples - low) / voxel).astype(int), 0, np.array(shape) - 1)
    shell = np.zeros(shape, bool)
    shell[tuple(keys.T)] = True
    shell_vertex = np.zeros(shape, np.int64)
    shell_vertex[tuple(keys.T)] = sample_vertex
    inside = scipy.ndimage.binary_fill_holes(shell) & ~shell
    field = np.where(inside, -band, band)
    # the band, dilated on a grid twice as coarse (8x cheaper), then brought back
    coarse = np.zeros(tuple((np.array(shape) + 1) // 2), bool)
    coarse[tuple((keys // 2).T)] = True
    coarse = scipy.ndimage.binary_dilation(coarse, iterations=int(np.ceil(band / (2 * voxel))))
    near = coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)[: shape[0], : shape[1], : shape[2]]
    cells = np.argwhere(near)
    points = low + voxel * cells
    shell_cells = np.argwhere(shell)
    rough, nearest = cKDTree(low + voxel * shell_cells).query(points, distance_upper_bound=band, workers=-1)
    found = nearest < len(shell_cells)
    offset = np.zeros(len(points))
    offset[found] = vertex_offset[shell_vertex[tuple(shell_cells[nearest[found]].T)]]
    side = np.where(inside[tuple(cells.T)], -1.0, 1.0)
    on_shell = shell[tuple(cells.T)]
    side[on_shell] = -1.0  # unless refined below, a surface voxel is under any offset
    values = side * np.minimum(rough, band) - offset
    refine = np.abs(values) < 1.5 * voxel + 0.87 * voxel
    exact, index = cKDTree(samples).query(points[refine], workers=-1)
    facing = np.einsum("ij,ij->i", points[refine] - samples[index],
                       _vertex_normals(vertices, faces)[sample_vertex[index]])
    refined_side = np.where(on_shell[refine], np.where(facing < 0, -1.0, 1.0), side[refine])
    values[refine] = refined_side * exact - offset[refine]
    field[near] = values
    return field


def _vertex_normals(vertices, faces):
    return np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals)


def _vertex_offsets(vertices, joints, offsets):
    """(v,) float: the clothing offset at each body vertex, from the bone it is nearest."""
    region_of_joint = {}
    for name in JOINT_NAMES:
        if name in ("hips", "spine", "chest") or "clavicle" in name or "shoulder" in name:
            region_of_joint[name] = "torso"
        elif "elbow" in name:
            region_of_joint[name] = "arms"
        elif "hip" in name or "knee" in name:
            region_of_joint[name] = "legs"
        elif "ankle" in name or "toe" in name:
            region_of_joint[name] = "shoes"
        else:
            region_of_joint[name] = None  # neck, head and hands stay bare (hair: below)
    bone, _, _ = nearest_bone(vertices, joints)
    out = np.zeros(len(vertices))
    for k, name in enumerate(JOINT_NAMES):
        if region_of_joint[name] is not None:
            out[bone == k] = offsets[region_of_joint[name]]
    # hair: the top and back of the head
    head, neck = joints[J["head"]], joints[J["neck"]]
    up = (head - neck) / max(np.linalg.norm(head - neck), 1e-9)
    out[(bone == J["head"]) & (((vertices - head) @ up) > 0.02)] = offsets["hair"]
    return out


def _skirt(joints, rng):
    """SDF of a flared tube (a skirt or dress) around both thighs."""
    hips = joints[J["hips"]]
    knees = 0.5 * (joints[J["l_knee"]] + joints[J["r_knee"]])
    top_y = hips[1] + (0.2 if rng.random() < 0.4 else 0.0)  # a dress starts higher
    hem_y = float(rng.uniform(knees[1] - 0.15, hips[1] - 0.15))
    half_width = 0.5 * np.linalg.norm(joints[J["l_hip"]] - joints[J["r_hip"]]) + 0.08
    flare = rng.uniform(0.0, 0.25)
    centre = 0.5 * (hips + knees)

    def sdf(points):
        y = points[:, 1]
        t = np.clip((top_y - y) / max(top_y - hem_y, 1e-3), 0, 1)
        radius = half_width * (1 + flare * t)
        radial = np.hypot(points[:, 0] - centre[0], (points[:, 2] - centre[2]) * 1.3) - radius
        vertical = np.maximum(y - top_y, hem_y - y)
        return np.maximum(radial, vertical)
    return sdf


# ---------------------------------------------------------------- geometry damage

def decimate(vertices, faces, keep):
    """Quadric decimation to `keep` of the faces (fast-simplification), of the mesh with
    its exact vertex copies (UV and normal seams) welded, as an authoring tool holds it:
    the decimator moves each copy on its own and would open the seams centimetres wide."""
    import fast_simplification

    vertices, faces = weld(vertices, faces)
    v, f = fast_simplification.simplify(vertices.astype(np.float32), faces.astype(np.int32), 1.0 - keep)
    return v.astype(np.float64), f.astype(np.int64)


def holes(vertices, faces, joints, rng):
    """Holes where scanners miss: armpits, crotch, soles, top of the head, anywhere."""
    up = np.array([0.0, 1.0, 0.0])
    sites = {
        "l_armpit": 0.6 * joints[J["l_shoulder"]] + 0.4 * joints[J["chest"]] - 0.07 * up,
        "r_armpit": 0.6 * joints[J["r_shoulder"]] + 0.4 * joints[J["chest"]] - 0.07 * up,
        "crotch": joints[J["hips"]] - 0.08 * up,
        "l_sole": joints[J["l_ankle"]] - 0.08 * up,
        "r_sole": joints[J["r_ankle"]] - 0.08 * up,
        "head_top": joints[J["head"]] + 0.2 * up,
    }
    chosen = [name for name in sites if rng.random() < 0.35]
    centres = [sites[name] for name in chosen]
    for _ in range(rng.integers(0, 4)):
        centres.append(vertices[faces[rng.integers(len(faces)), 0]])
        chosen.append("random")
    if not centres:
        return vertices, faces, {"sites": []}
    # holes sit on the skin: move each site to the nearest vertex
    _, nearest = cKDTree(vertices).query(np.array(centres))
    radii = rng.uniform(0.02, 0.07, len(centres))
    centre_of_face = vertices[faces].mean(axis=1)
    keep = np.ones(len(faces), bool)
    for vertex, radius in zip(nearest, radii):
        keep &= np.linalg.norm(centre_of_face - vertices[vertex], axis=1) > radius
    return vertices, faces[keep], {"sites": chosen, "radii_m": [round(float(r), 3) for r in radii]}


def missing_chunk(vertices, faces, rng):
    """A bite out of the surface: faces within a ball, beyond a plane through its centre."""
    centre = vertices[faces[rng.integers(len(faces)), 0]]
    radius = rng.uniform(0.06, 0.15)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    centre_of_face = vertices[faces].mean(axis=1)
    gone = (np.linalg.norm(centre_of_face - centre, axis=1) < radius) & ((centre_of_face - centre) @ normal > -0.3 * radius)
    return faces[~gone], {"radius_m": round(float(radius), 3)}


def floor(vertices, rng):
    """A floor slab under the feet, or a few fragments of one."""
    foot_y = vertices[:, 1].min()
    centre = np.array([vertices[:, 0].mean(), foot_y, vertices[:, 2].mean()])
    thickness = rng.uniform(0.005, 0.03)
    gap = rng.uniform(-0.003, 0.01)
    if rng.random() < 0.5:
        size = rng.uniform(0.8, 2.0, 2)
        slab = trimesh.creation.box(extents=[size[0], thickness, size[1]])
        slab.apply_translation(centre + [0, -gap - thickness / 2, 0])
        return np.asarray(slab.vertices), np.asarray(slab.faces), "slab"
    pieces = []
    for _ in range(rng.integers(2, 7)):
        size = rng.uniform(0.05, 0.3, 2)
        piece = trimesh.creation.box(extents=[size[0], thickness, size[1]])
        piece.apply_translation(centre + [rng.uniform(-0.5, 0.5), -gap - thickness / 2, rng.uniform(-0.5, 0.5)])
        pieces.append(piece)
    merged = trimesh.util.concatenate(pieces)
    return np.asarray(merged.vertices), np.asarray(merged.faces), "fragments"


def debris(vertices, rng):
    """Small floating blobs near the body (dust, background reconstructed by mistake)."""
    count = int(rng.integers(1, 7))
    centre, extent = vertices.mean(axis=0), np.ptp(vertices, axis=0)
    blobs = []
    for _ in range(count):
        blob = trimesh.creation.icosphere(subdivisions=1, radius=rng.uniform(0.005, 0.03))
        blob.vertices = blob.vertices * rng.uniform(0.6, 1.4, 3)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        blob.apply_translation(centre + direction * (0.5 * extent.max() + rng.uniform(0.15, 0.6)))
        blobs.append(blob)
    merged = trimesh.util.concatenate(blobs)
    return np.asarray(merged.vertices), np.asarray(merged.faces), count


def prop(vertices, rng):
    """A fragment of the scanner: a pole beside the body or a turntable under it."""
    foot_y = vertices[:, 1].min()
    centre = vertices.mean(axis=0)
    if rng.random() < 0.5:
        height = rng.uniform(0.3, 1.2)
        pole = trimesh.creation.cylinder(radius=rng.uniform(0.015, 0.04), height=height, sections=16)
        pole.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        angle = rng.uniform(0, 2 * np.pi)
        distance = 0.5 * np.ptp(vertices[:, [0, 2]], axis=0).max() + rng.uniform(0.1, 0.4)
        pole.apply_translation([centre[0] + distance * np.cos(angle), foot_y + height / 2 + rng.uniform(0, 0.5),
                                centre[2] + distance * np.sin(angle)])
        return np.asarray(pole.vertices), np.asarray(pole.faces), "pole"
    thickness = rng.uniform(0.02, 0.05)
    table = trimesh.creation.cylinder(radius=rng.uniform(0.35, 0.6), height=thickness, sections=48)
    table.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    table.apply_translation([centre[0], foot_y - thickness / 2 - rng.uniform(0, 0.01), centre[2]])
    return np.asarray(table.vertices), np.asarray(table.faces), "turntable"


# ---------------------------------------------------------------- input kinds
# What users bring besides a welded mesh: each kind turns a clean body (metres, +Y up,
# facing +Z) into (vertices, faces or None, normals or None), seeded by rng.

def cracked_seams(vertices, faces, rng, sigma=None):
    """Noise moving each vertex copy on its own (0.5 to 3 mm): an export split at its UV
    or normal seams then opens along them, as a mesh whose copies were noised apart."""
    sigma = float(rng.uniform(0.0005, 0.003)) if sigma is None else sigma
    return vertices + rng.normal(scale=sigma, size=vertices.shape), faces, None


def triangle_soup(vertices, faces, rng=None):
    """Every triangle with its own three vertices (STL), in a shuffled order."""
    order = np.arange(len(faces)) if rng is None else rng.permutation(len(faces))
    soup = vertices[faces[order]].reshape(-1, 3)
    return soup, np.arange(len(soup)).reshape(-1, 3), None


def decimated_to(vertices, faces, n_faces):
    """Quadric decimation to about n_faces (a game-ready low-poly export)."""
    if len(faces) <= n_faces:
        return vertices, faces, None
    return (*decimate(vertices, faces, n_faces / len(faces)), None)


def subdivided_past(vertices, faces, n_faces):
    """Midpoint subdivision until over n_faces (a raw high-resolution scan)."""
    while len(faces) <= n_faces:
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    return vertices, faces, None


def inner_layer(vertices, faces, joints, rng, depth=None):
    """An inner garment layer kept in the file: the torso's skin again, 4 to 10 mm (or
    `depth` metres) inside the body (a shirt under a jacket, a body under its clothes)."""
    depth = float(rng.uniform(0.004, 0.01)) if depth is None else depth
    bone, _, _ = nearest_bone(vertices, joints)
    torso = np.isin(bone, [J[n] for n in ("hips", "spine", "chest")])
    inner = torso[faces].all(axis=1)
    normals = _vertex_normals(vertices, faces)
    layer_vertices, layer_faces = _compact(vertices - depth * normals, faces[inner])
    return (np.vstack([vertices, layer_vertices]), np.vstack([faces, layer_faces + len(vertices)]), None)


def floor_and_debris(vertices, faces, rng):
    """A floor slab, its fragments or a turntable under the feet, and floating debris."""
    extras = [floor(vertices, rng) if rng.random() < 0.5 else prop_turntable(vertices, rng), debris(vertices, rng)]
    for extra_v, extra_f, _ in extras:
        faces = np.vstack([faces, extra_f + len(vertices)])
        vertices = np.vstack([vertices, extra_v])
    return vertices, faces, None


def prop_turntable(vertices, rng):
    """prop() until it gives a turntable."""
    while True:
        made = prop(vertices, rng)
        if made[2] == "turntable":
            return made


def surface_points(vertices, faces, rng, n=60_000, with_normals=False):
    """n points sampled uniformly over every layer's surface, with their faces' normals
    or none."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    points, face = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    return np.asarray(points), None, (np.asarray(mesh.face_normals[face]) if with_normals else None)


def scanner_views(vertices, faces, rng, views=8, spacing=0.006, distance=2.5):
    """A virtual multi-view depth scanner: `views` cameras on a circle round the body at
    chest height (the first in front when views is 1), each seeing only the surface it
    reaches first, with 1 to 3 mm of depth noise along its rays. Nothing where no view
    reaches (under the arms, the soles). No normals."""
    import point_cloud_utils as pcu

    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (low + high)
    eye_y = low[1] + 0.65 * (high[1] - low[1])
    half = 0.5 * np.linalg.norm(high - low) + 0.05
    noise = float(rng.uniform(0.001, 0.003))
    start = 0.0 if views == 1 else float(rng.uniform(0, 2 * np.pi))
    steps = np.arange(-half, half, spacing)
    grid_u, grid_v = (g.ravel() for g in np.meshgrid(steps, steps))
    found = []
    for k in range(views):
        angle = start + 2 * np.pi * k / views
        look = -np.array([np.sin(angle), 0.0, np.cos(angle)])  # angle 0: the camera in front (+Z)
        eye = np.array([centre[0], eye_y, centre[2]]) - distance * look
        right = np.cross(look, [0.0, 1.0, 0.0])
        target = centre + np.outer(grid_u, right) + np.outer(grid_v, [0.0, 1.0, 0.0])
        direction = target - eye
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        face, _, depth = pcu.ray_mesh_intersection(vertices, faces, np.broadcast_to(eye, direction.shape).copy(),
                                                   direction)
        hit = (face >= 0) & np.isfinite(depth)
        depth = depth[hit] + rng.normal(scale=noise, size=hit.sum())
        found.append(eye + direction[hit] * depth[:, None])
    return np.vstack(found), None, None


def truncated(vertices, faces, joints, rng, part=None):
    """A scan that missed a part of the body (a scanner's field of view, a booth too
    small): the feet (cut level between the lowest ankle and the knees), the top of the
    head, or one hand with some of its forearm (cut across the arm). The mesh past the
    cut is gone and the cut left open; `part` ('feet', 'head', 'hand') or drawn."""
    part = ("feet", "head", "hand")[rng.integers(3)] if part is None else part
    cut = np.ones(len(vertices), bool)  # what the cut may take
    if part == "feet":
        ankle = min(joints[J["l_ankle"], 1], joints[J["r_ankle"], 1])
        knee = 0.5 * (joints[J["l_knee"], 1] + joints[J["r_knee"], 1])
        normal, point = np.array([0.0, -1.0, 0.0]), np.array([0.0, ankle + rng.uniform(0.2, 0.7) * (knee - ankle), 0.0])
    elif part == "head":
        top = vertices[:, 1].max()
        level = top - rng.uniform(0.3, 0.6) * (top - joints[J["head"], 1])
        normal, point = np.array([0.0, 1.0, 0.0]), np.array([0.0, level, 0.0])
    else:
        side = "lr"[rng.integers(2)]
        hand, elbow = joints[J[f"{side}_hand"]], joints[J[f"{side}_elbow"]]
        normal = (hand - elbow) / max(np.linalg.norm(hand - elbow), 1e-9)
        point = hand + rng.uniform(0.0, 0.5) * (elbow - hand)
        cut = np.isin(nearest_bone(vertices, joints)[0], [J[f"{side}_elbow"], J[f"{side}_hand"]])  # that arm alone
    kept = ~(((vertices - point) @ normal > 0) & cut)[faces].any(axis=1)
    return (*_compact(vertices, faces[kept]), None)


def _compact(vertices, faces):
    """The vertices that faces use, renumbered."""
    used, inverse = np.unique(faces, return_inverse=True)
    return vertices[used], inverse.reshape(faces.shape)


def input_kind(kind, vertices, faces, joints, rng):
    """A clean body as one kind of input (INPUT_KINDS): (vertices, faces or None,
    normals or None), seeded by rng."""
    return INPUT_KINDS[kind](vertices, faces, joints, rng)


def _with_holes(vertices, faces, joints, rng):
    v, f, _ = holes(vertices, faces, joints, rng)
    return v, f, None


def _noised(vertices, faces, joints, rng):
    sigma = float(rng.uniform(0.0005, 0.003))
    return vertices + _noise_per_position(vertices, rng.normal(scale=sigma, size=vertices.shape)), faces, None


INPUT_KINDS = {
    "mesh": lambda v, f, j, rng: (v, f, None),
    "holes": _with_holes,
    "noise": _noised,
    "cracked": lambda v, f, j, rng: cracked_seams(v, f, rng),
    "soup": lambda v, f, j, rng: triangle_soup(v, f, rng),
    "decimated_5k": lambda v, f, j, rng: decimated_to(v, f, 5_000),
    "subdivided_1m": lambda v, f, j, rng: subdivided_past(v, f, 1_000_000),
    "inner_layer": inner_layer,
    "floor_debris": lambda v, f, j, rng: floor_and_debris(v, f, rng),
    "points": lambda v, f, j, rng: surface_points(v, f, rng),
    "points_normals": lambda v, f, j, rng: surface_points(v, f, rng, with_normals=True),
    "scanner_8": lambda v, f, j, rng: scanner_views(v, f, rng, views=8),
    "scanner_4": lambda v, f, j, rng: scanner_views(v, f, rng, views=4),
    "front_view": lambda v, f, j, rng: scanner_views(v, f, rng, views=1),
    "truncated": truncated,
}


def check_input_kinds(kinds) -> None:
    """ValueError naming those of `kinds` that are not INPUT_KINDS (and the known ones)."""
    unknown = sorted(set(kinds) - set(INPUT_KINDS))
    if unknown:
        raise ValueError(f"unknown input kinds {unknown}; known: {', '.join(INPUT_KINDS)}")
