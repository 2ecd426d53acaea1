"""The interior point cloud: sphere centres inside the body with their |SDF| radii.

The paper's first stage, made fast and robust to raw scans:

1. Surface. Holes are capped (a fan over each boundary loop, so distances near a hole
   are measured to where the skin would be) and, for very large meshes, the triangles
   are clustered onto a grid: a simplicial map keeps a closed surface closed, so the
   winding number is unchanged away from the surface.
2. Canonical grid. Everything happens in the body's principal-axis frame with a cubic
   grid centred on its centroid. That grid maps onto itself under axis flips and
   permutations, so rotating, moving or rescaling the scan moves the cells with it and
   the centres follow the scan exactly.
3. Octree. Cells are split while they touch the surface, down to `cell_size`, using a
   k-d tree of surface samples for the unsigned distance; leaves that do not touch
   the surface are between 0.9 and 2.6 of their size deep, so they are finer where the
   body is thinner.
4. Inside test, once, on every leaf: the generalized winding number of the triangle
   soup (Barnes-Hut fast winding numbers, geometry.WindingNumbers: libigl's hierarchy,
   built once per scan; benchmarks/inside_libs.py measures it against the other
   libraries), which needs no watertight mesh; point clouds the winding number of their oriented points, as surfels.
5. Sphere packing, largest first: a leaf becomes a sphere unless it lies within
   `overlap` x (r_i + r_j) of a bigger accepted sphere (overlap ~0.85: nearly disjoint
   spheres); `overlap` is tuned in a pass or two to give about `n_spheres` spheres.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools

import numpy as np
import scipy.ndimage
import scipy.sparse
import scipy.sparse.csgraph
from scipy.spatial import cKDTree

from .geometry import WindingNumbers, face_edges, grid_cells
from .io import Scan, load_scan, triangle_areas


@dataclasses.dataclass(frozen=True)
class InteriorOptions:
    """How the interior cloud is found (the benchmarks that set each value: docs/MODEL_CARD.md)."""
    n_spheres: int = 2200               # about how many sphere centres to return
    cell_size: float = 0.01             # smallest octree cell, metres; parts thinner than half of it get no centre
    max_winding_faces: int = 60_000     # larger meshes are grid-clustered for the inside test...
    winding_spacing: float = 0.007      # ...on a 7 mm grid (about 60k faces for an adult)
    layer_gap: float = 0.008            # surface deeper than this under another layer is not the skin (_layers)
    cap_flatness: float = 0.1           # a boundary loop is capped when its fan's net area is this share of its area
    max_distance_samples: int = 300_000  # denser scans are sampled for the distances
    mesh_accuracy: float = 1.5          # WindingNumbers.accuracy of a mesh's faces...
    surfel_accuracy: float = 2.0        # ...and of a point cloud's surfels


@dataclasses.dataclass
class InteriorCloud:
    """Sphere centres inside a body.

    centers : (n, 3) float64, metres, in the scan's own axes (input coordinates x scale)
    radii : (n,) float64, metres, |SDF| at each centre (distance to the surface)
    scale : float, metres per input unit: input coordinates = centers / scale
    coverage : float, the share of directions from inside the body in which a ray
      meets the surface (1 for a closed scan, about 0.8 for a single view)
    surface : SurfaceRays, the surface's samples that rays meet (None for a cloud
      made from stored spheres alone: every point then reads as enclosed)
    """
    centers: np.ndarray
    radii: np.ndarray
    scale: float = 1.0
    coverage: float = 1.0
    surface: "SurfaceRays | None" = dataclasses.field(default=None, repr=False, compare=False)

    def open_share(self, points) -> np.ndarray:
        """(k,) for points in the centres' frame: the share of OPEN_DIRECTIONS in which a
        ray from the point meets no surface within SurfaceRays.reach, a mesh's hole caps
        left out (a joint by a cut the scan left open sees out of it; 0 without a surface)."""
        points = np.asarray(points, float).reshape(-1, 3)
        if self.surface is None:
            return np.zeros(len(points))
        return 1.0 - self.surface.hits(points, OPEN_DIRECTIONS).mean(axis=1)

    @property
    def to_input(self) -> np.ndarray:
        """(4, 4) float: homogeneous transform from `centers` back to the input frame."""
        matrix = np.eye(4)
        matrix[:3, :3] /= self.scale
        return matrix

    def centers_in_input(self) -> np.ndarray:
        """(n, 3) float: the centres in the input's own frame and units."""
        return self.centers / self.scale

    @functools.cached_property
    def graph(self):
        """limbs.sphere_graph of the spheres (once per cloud: it does not depend on the frame)."""
        from .limbs import sphere_graph

        return sphere_graph(self.centers, self.radii)

    @functools.cached_property
    def segment_graph(self):
        """segment.Graph of the spheres for the shipped segmentation network (once per
        cloud: it depends on distances and radii only, so every frame shares it)."""
        from .segment import build_graph, shipped_model

        return build_graph(self.centers, self.radii, shipped_model().config)

    def __len__(self) -> int:
        return len(self.radii)


def interior_cloud(scan, options: InteriorOptions | None = None, **overrides) -> InteriorCloud:
    """Build the interior point cloud of a scan.

    Parameters
    ----------
    scan : Scan, or anything load_scan takes
      a loaded scan (mesh or point cloud), or a path, a trimesh geometry, (V, F)
      arrays or an (n, 3|6) point array, loaded and cleaned first
    options : InteriorOptions, or keyword overrides of its fields (`n_spheres=1000`)

    Returns
    -------
    cloud : InteriorCloud
    """
    options = dataclasses.replace(options or InteriorOptions(), **overrides)
    n_spheres, cell_size = options.n_spheres, options.cell_size
    if n_spheres < 1:
        raise ValueError(f"n_spheres must be >= 1, got {n_spheres}")
    if not 0 < cell_size < 1:
        raise ValueError(f"cell_size must be in (0, 1) metres, got {cell_size}")
    if not isinstance(scan, Scan):
        scan = load_scan(scan)
    points_m = scan.vertices * scan.scale
    if scan.is_point_cloud:
        surface = _PointSurface(points_m, scan.normals, options)
    else:
        surface = _MeshSurface(points_m, scan.faces, options)
    centers, radii = _leaf_cells(surface, cell_size)
    keep = _pack_spheres(centers, radii, n_spheres)
    rays = SurfaceRays(surface.tree, surface.rotation, surface.origin, surface.first_cap)
    centers_m = centers[keep] @ surface.rotation.T + surface.origin
    return InteriorCloud(centers=centers_m, radii=radii[keep], scale=scan.scale,
                         coverage=_coverage(rays, centers_m), surface=rays)


def _coverage(rays, centers, samples=150) -> float:
    """The share of (centre, direction) rays from `samples` of the centres that meet the
    surface (SurfaceRays.hits)."""
    if len(centers) == 0:
        return 0.0
    return float(rays.hits(centers[:: max(1, len(centers) // samples)], caps=True).mean())


# the coverage's rays: the 26 directions of a cube's faces, edges and corners
RAY_DIRECTIONS = np.array([(x, y, z) for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                           if (x, y, z) != (0, 0, 0)], float)
RAY_DIRECTIONS /= np.linalg.norm(RAY_DIRECTIONS, axis=1, keepdims=True)


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    z = 1.0 - (2.0 * np.arange(n) + 1.0) / n
    angle = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(n)
    ring = np.sqrt(1.0 - z * z)
    return np.column_stack([ring * np.cos(angle), ring * np.sin(angle), z])


# open_share's rays: fine enough that the share open is the solid angle of a hole as
# seen from the point (the cube's 26 see a limb's cut 4 cm away through 2 of them)
OPEN_DIRECTIONS = sphere_directions(96)


@dataclasses.dataclass
class SurfaceRays:
    """Rays against a surface's samples: tree, a cKDTree of them in the frame of
    `rotation` (columns: its axes) and `origin` (the centres' frame = tree frame @
    rotation.T + origin), those from first_cap on from the caps over a mesh's holes.
    A ray meets the surface when it passes within twice the samples' spacing of one,
    within `reach` metres."""
    tree: object
    rotation: np.ndarray
    origin: np.ndarray
    first_cap: int
    reach: float = 0.6

    @functools.cached_property
    def step(self) -> float:
        spacing, _ = self.tree.query(self.tree.data[:: max(1, self.tree.n // 2000)], k=2)
        return max(0.012, 2 * float(np.median(spacing[:, 1])))

    def hits(self, points, directions=RAY_DIRECTIONS, caps: bool = False) -> np.ndarray:
        """(k, d) bool: whether the ray from each point (the centres' frame, metres)
        along each of the d directions (of the tree's frame) meets the surface; the caps
        count only with `caps` (else a ray passes through a hole)."""
        step = self.step
        steps = np.arange(step, self.reach, step)
        starts = (np.asarray(points, float) - self.origin) @ self.rotation
        origins = np.repeat(starts, len(directions), axis=0)
        ways = np.tile(directions, (len(starts), 1))
        hit = np.zeros(len(origins), bool)
        open_rays = np.arange(len(origins))
        for chunk in np.array_split(steps, max(1, len(steps) // 8)):  # most rays meet the skin in the first chunks
            if len(open_rays) == 0:
                break
            points = origins[open_rays, None] + ways[open_rays, None] * chunk[None, :, None]
            gap, index = self.tree.query(points.reshape(-1, 3), distance_upper_bound=step, workers=-1)
            met = np.isfinite(gap) & (caps | (index < self.first_cap))
            met = met.reshape(len(open_rays), len(chunk)).any(axis=1)
            hit[open_rays[met]] = True
            open_rays = open_rays[~met]
        return hit.reshape(len(starts), len(directions))


# ---------------------------------------------------------------- surfaces

def _principal_frame(points):
    """Origin (3,) and rotation (3, 3) (columns = axes) of the points' principal axes.

    Any frame that moves with the scan keeps the grid invariant; the principal axes
    of the vertices are one that costs O(n).
    """
    origin = points.mean(axis=0)
    centred = points - origin
    _, axes = np.linalg.eigh(centred.T @ centred)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1  # a reflection would turn the winding numbers inside out
    return origin, axes


class _Surface:
    """A scan's surface in its principal frame: `tree` of distance samples, `_winding`."""

    def inside(self, queries):
        """(q,) bool: |generalized winding number| > 1/2 (a part wound the other way, a
        mirrored shoe, has w near -1 inside it)."""
        if len(queries) == 0:
            return np.zeros(0, bool)
        return np.abs(self._winding(queries)) > 0.5


class _MeshSurface(_Surface):
    """A triangle mesh in its principal frame: distance samples and winding numbers."""

    def __init__(self, vertices, faces, options: InteriorOptions = InteriorOptions()):
        self.origin, self.rotation = _principal_frame(vertices)
        vertices = (vertices - self.origin) @ self.rotation
        if len(faces) > options.max_winding_faces:
            wn_vertices, wn_faces = _cluster_vertices(vertices, faces, options.winding_spacing)
        else:
            wn_vertices, wn_faces = vertices, faces
        corners = wn_vertices[wn_faces]
        # the volume it encloses, by the divergence theorem (the frame's origin is the
        # vertices' mean): negative for a mesh wound inside out, as a mirrored export is
        if np.einsum("ij,ij->", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) < 0:
            wn_faces, corners = wn_faces[:, ::-1], corners[:, ::-1]
        cap_vertices, self.cap_faces = _hole_caps(wn_vertices, wn_faces, options.cap_flatness)  # index wn_vertices
        self.wn_vertices = np.vstack([wn_vertices, cap_vertices])
        self._winding = WindingNumbers(self.wn_vertices, np.vstack([wn_faces, self.cap_faces]), options.mesh_accuracy)
        if len(vertices) <= options.max_distance_samples:
            samples = [vertices, _face_samples(vertices, faces, spacing=0.004, vertices_cover=True)]
        else:  # a dense mesh: its faces alone sample it finely enough
            samples = [_face_samples(vertices, faces, spacing=0.003)]
        samples = np.vstack(samples)
        # every face and cap checked for lying under another layer: the distances from
        # the outer layers alone, the winding numbers from every face (leaving some of a
        # layer out would open it, and the body with it)
        tris = np.vstack([corners, self.wn_vertices[self.cap_faces]])
        centres = tris.mean(axis=1)
        normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        inner, _ = _layers(self._winding, centres, normal, options.layer_gap)
        _, nearest = cKDTree(centres[:len(wn_faces)]).query(samples, workers=-1)
        samples = samples[~inner[nearest]]
        outer_caps = self.cap_faces[~inner[len(wn_faces):]]
        self.first_cap = len(samples)  # the samples from here on lie on the caps
        samples = np.vstack([samples, _face_samples(self.wn_vertices, outer_caps, spacing=0.004)])
        self.tree = cKDTree(samples, balanced_tree=False)  # builds in half the time; queries as fast
        self.extent = np.abs(samples).max()


def _layers(winding, points, normals, gap):
    """Each oriented surface element (points, unit normals (n, 3)) checked against the
    winding number of the whole surface (`winding`: queries -> (q,) float): a step
    `gap` (metres) out along its normal should leave the body and a step in should not.
    Returns (n,) bool twice: where both steps stay inside, the element lies under
    another layer (a body under its clothes, an inner garment, eyes in the head); where
    they swap, its normal points in."""
    # the step in only where the step out stays inside: near-surface queries are the
    # winding number's dearest, and on most surfaces the step out leaves the body
    out = winding(points + gap * normals) > 0.5
    inward = np.zeros(len(points), bool)
    if out.any():
        inward[out] = winding(points[out] - gap * normals[out]) > 0.5
    return out & inward, out & ~inward


class _PointSurface(_Surface):
    """An oriented point cloud in its principal frame.

    Inside test: the generalized winding number of the oriented points is over 1/2
    (Barill et al. 2018). Each point stands for a surfel, a triangle square to its
    normal with the area its K nearest neighbours span, and the surfels' soup goes to
    the mesh's fast winding number (libigl's point-cloud version agrees on 99.97 % of
    the queries and is 9 times slower). Being a sum over the whole surface, it is
    shifted by a mis-oriented patch or a hole only near them; a local vote of the
    nearest normals is fooled far from the surface. Estimated normals (_oriented_normals)
    are then checked against that field: where the step out along a normal is deeper
    inside (by |w|, which a patch of wrong signs does not turn over) than the step in, the
    normal turns (a crouching body's pressed thighs and belly, 30-45 % of its normals).
    """

    K = 8
    NORMAL_SPACING = 0.006  # normals are estimated and averaged on a 6 mm grid

    def __init__(self, points, normals, options: InteriorOptions = InteriorOptions()):
        self.accuracy = options.surfel_accuracy
        self.origin, self.rotation = _principal_frame(points)
        points = (points - self.origin) @ self.rotation
        if len(points) > options.max_distance_samples:
            distance_points = _voxel_means(points, 0.0025)
        else:
            distance_points = points
        self.tree = cKDTree(distance_points)
        self.first_cap = self.tree.n  # no caps
        self.extent = np.abs(distance_points).max()
        estimated = normals is None
        if estimated:
            self.points = _voxel_means(points, self.NORMAL_SPACING)
            self.normals = _oriented_normals(self.points)
        else:
            self.points, self.normals = _voxel_means(points, self.NORMAL_SPACING, normals @ self.rotation)
        self.areas = self._areas(self.points)
        # the volume, as for a mesh: negative for normals given pointing into the body
        if np.einsum("i,ij,ij->", self.areas, self.points, self.normals) < 0:
            self.normals = -self.normals
        if estimated:  # a patch given the wrong sign turns the field inside out there (w
            # near -1), but not |w|: each normal turns to the side that is less inside
            winding = self._surfels()
            ahead = np.abs(winding(self.points + options.layer_gap * self.normals))
            behind = np.abs(winding(self.points - options.layer_gap * self.normals))
            self.normals[ahead > behind] *= -1
        inner, inwards = _layers(self._surfels(), self.points, self.normals, options.layer_gap)
        self.normals[inwards] *= -1
        if inner.any():  # the distances and the winding number from the outer layer alone
            _, voxel = cKDTree(self.points).query(distance_points, workers=-1)
            self.tree = cKDTree(distance_points[~inner[voxel]])
            self.points, self.normals = self.points[~inner], self.normals[~inner]
            self.areas = self._areas(self.points)
        self._winding = self._surfels()

    def _areas(self, points):
        """Each point's share of the surface: the disc its K nearest neighbours span."""
        spacing, _ = cKDTree(points).query(points, k=self.K + 1, workers=-1)
        return np.pi * spacing[:, -1] ** 2 / (self.K + 1)

    def _surfels(self) -> WindingNumbers:
        """The winding numbers of the points as they stand: each a surfel, an equilateral
        triangle of the point's area, counter-clockwise about its normal."""
        normals = self.normals
        helper = np.where(np.abs(normals[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        u = np.cross(normals, helper)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        w = np.cross(normals, u)
        radius = np.sqrt(4 * self.areas / np.sqrt(27))  # an equilateral triangle's circumradius
        angles = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
        corners = self.points[:, None] + radius[:, None, None] * (
            np.cos(angles)[None, :, None] * u[:, None] + np.sin(angles)[None, :, None] * w[:, None])
        return WindingNumbers(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3), self.accuracy)


def _hole_caps(vertices, faces, flatness):
    """Triangles that close every hole: a fan from each boundary loop's centroid, for
    the loops whose fan is flat enough to be a hole's (its net area at least `flatness`
    of its area) and not a crack's.

    A boundary is where the faces' directed edges do not cancel (the chain boundary),
    so non-manifold scans and clustered meshes are handled alike. Each boundary edge
    a -> b gets the cap triangle (b, a, centre), which keeps the orientation.

    Returns cap_vertices (c, 3) float and cap_faces (f, 3) int indexing
    vstack([vertices, cap_vertices]).
    """
    n = len(vertices)
    edges = face_edges(faces)
    low, high = edges.min(axis=1), edges.max(axis=1)
    sign = np.where(edges[:, 0] < edges[:, 1], 1, -1)
    keys, inverse = np.unique(low * n + high, return_inverse=True)
    net = np.bincount(inverse, sign, minlength=len(keys))
    open_edge = net != 0
    if not open_edge.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    a, b = keys[open_edge] // n, keys[open_edge] % n
    forward = net[open_edge] > 0
    a, b = np.where(forward, a, b), np.where(forward, b, a)  # directed as the faces use them
    graph = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    loop_vertices = np.unique(np.concatenate([a, b]))
    loops, loop_of_vertex = np.unique(label[loop_vertices], return_inverse=True)
    centre = np.stack([np.bincount(loop_of_vertex, vertices[loop_vertices, i], len(loops))
                       for i in range(3)], axis=1)
    centre /= np.bincount(loop_of_vertex, minlength=len(loops))[:, None]
    loop = np.searchsorted(loops, label[a])
    # a hole's fan spans a disc; a crack's (its two sides run opposite ways) folds onto
    # itself, and capped it would lay a sheet across the body: its net area is small
    half = 0.5 * np.cross(vertices[a] - centre[loop], vertices[b] - centre[loop])
    net = np.stack([np.bincount(loop, half[:, i], len(loops)) for i in range(3)], axis=1)
    spread = np.bincount(loop, np.linalg.norm(half, axis=1), len(loops))
    hole = np.linalg.norm(net, axis=1) >= flatness * spread
    keep = hole[loop]
    return centre, np.column_stack([b[keep], a[keep], n + loop[keep]]).astype(np.int64)


def _cluster_vertices(vertices, faces, spacing):
    """Vertex clustering on a grid: (vertices, faces) of the coarser triangle soup.

    Faces that collapse are dropped; the chain stays closed where the input was.
    """
    cell, count = grid_cells(vertices, spacing)
    means = np.stack([np.bincount(cell, vertices[:, i]) for i in range(3)], axis=1)
    means /= count[:, None]
    faces = cell[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return means, np.ascontiguousarray(faces[keep])


def _face_samples(vertices, faces, spacing, return_faces=False, vertices_cover=False):
    """(s, 3) float: points spread evenly over the faces, about one per spacing^2.

    A face that needs m points is cut into L^2 equal sub-triangles (L = round(sqrt(m)),
    or more for a sliver) and gets their centroids, so there are no random gaps; a face smaller than one
    sample gets its centroid with probability area / spacing^2 (seeded, in face order,
    so the samples move with the mesh under any rigid transform).
    With return_faces, also the face of each sample. With vertices_cover, faces no
    longer than `spacing` get none: the mesh's own vertices sample them well enough.
    """
    if len(faces) == 0:
        return (np.zeros((0, 3)), np.zeros(0, np.int64)) if return_faces else np.zeros((0, 3))
    v0, v1, v2 = (np.take(vertices, faces[:, i], axis=0) for i in range(3))
    e1, e2 = v1 - v0, v2 - v0
    expected = triangle_areas(e1, e2) / spacing ** 2
    longest = np.sqrt(np.maximum.reduce([(e1 ** 2).sum(1), (e2 ** 2).sum(1), ((v2 - v1) ** 2).sum(1)]))
    # slivers (hole caps are fans of them) get cut finer so their long side has no gaps
    level = np.maximum(np.rint(np.sqrt(expected)), np.rint(longest / (2 * spacing))).astype(np.int64)
    small = level == 0
    small[small] = np.random.default_rng(0).random(small.sum()) < expected[small]
    level[small] = 1
    if vertices_cover:
        level[longest <= spacing] = 0
    out, owner = [np.zeros((0, 3))], [np.zeros(0, np.int64)]
    for lvl in np.unique(level[level > 0]).tolist():
        u, v = _subtriangle_centroids(lvl)
        f = np.flatnonzero(level == lvl)
        out.append((v0[f, None] + u[None, :, None] * e1[f, None] + v[None, :, None] * e2[f, None])
                   .reshape(-1, 3))
        owner.append(np.repeat(f, len(u)))
    points = np.vstack(out)
    return (points, np.concatenate(owner)) if return_faces else points


def _subtriangle_centroids(level):
    """Barycentric (u, v) of the centroids of the level^2 sub-triangles of a triangle."""
    i, j = np.meshgrid(np.arange(level), np.arange(level), indexing="ij")
    up = (i + j) < level
    # upward sub-triangles (i, j), (i+1, j), (i, j+1); downward (i+1, j), (i, j+1), (i+1, j+1)
    u = np.concatenate([(i[up] + 1 / 3), (i[(i + j) < level - 1] + 2 / 3)]) / level
    v = np.concatenate([(j[up] + 1 / 3), (j[(i + j) < level - 1] + 2 / 3)]) / level
    return u, v


def _voxel_means(points, spacing, normals=None):
    """Average points (and normals) per grid voxel centred on the origin."""
    cell, count = grid_cells(points, spacing)
    means = np.stack([np.bincount(cell, points[:, i]) for i in range(3)], axis=1) / count[:, None]
    if normals is None:
        return means
    summed = np.stack([np.bincount(cell, normals[:, i]) for i in range(3)], axis=1)
    return means, summed / np.maximum(np.linalg.norm(summed, axis=1, keepdims=True), 1e-12)


def _oriented_normals(points, k=10):
    """(n, 3) float: unit normals, estimated and consistently oriented outwards.

    Local PCA gives each normal up to sign. Signs are propagated along a minimum
    spanning tree of the k-nearest-neighbour graph, cheap between near-parallel normals
    (Hoppe et al. 1992), cut where neighbouring normals differ by more than 45 deg, so
    that a wrong jump (finger to finger, arm to torso) cannot flip a whole region. Each
    piece then takes the sign most of its points vote for: the normal should point
    towards the nearest voxel that a flood fill from the grid's border reaches.
    """
    tree = cKDTree(points)
    distance, index = tree.query(points, k=k, workers=-1)
    neighbours = points[index] - points[index].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", neighbours, neighbours))
    normals = vectors[:, :, 0]
    rows = np.repeat(np.arange(len(points)), k - 1)
    cols = index[:, 1:].ravel()
    agreement = np.abs(np.einsum("ij,ij->i", normals[rows], normals[cols]))
    weight = 1.0 - agreement + 1e-3 * distance[:, 1:].ravel() / max(distance[:, 1].mean(), 1e-12)
    graph = scipy.sparse.coo_matrix((weight, (rows, cols)), shape=(len(points),) * 2).tocsr()
    forest = scipy.sparse.csgraph.minimum_spanning_tree(graph + graph.T).tocoo()
    smooth = forest.data < 1.0 - np.cos(np.radians(45))
    forest = scipy.sparse.coo_matrix((forest.data[smooth] + 1e-12, (forest.row[smooth], forest.col[smooth])),
                                     shape=forest.shape).tocsr()
    count, piece = scipy.sparse.csgraph.connected_components(forest, directed=False)
    # sign relative to each piece's root: the parity of the disagreements on the way up
    # the tree, by pointer jumping (each step doubles the stretch a point has summed).
    # The parents come from one walk over every piece, from a node joined to each root.
    n = len(points)
    roots = np.full(count, -1)
    roots[piece[::-1]] = np.arange(n)[::-1]  # first point of each piece
    forest = forest.tocoo()
    joined = scipy.sparse.coo_matrix((np.r_[forest.data, np.ones(count)],
                                      (np.r_[forest.row, np.full(count, n)], np.r_[forest.col, roots])),
                                     shape=(n + 1, n + 1)).tocsr()
    _, predecessor = scipy.sparse.csgraph.breadth_first_order(joined, n, directed=False, return_predecessors=True)
    parent = predecessor[:n].copy()
    parent[roots] = roots
    relative = np.einsum("ij,ij->i", normals[parent], normals) < 0
    while (parent[parent] != parent).any():
        relative, parent = relative ^ relative[parent], parent[parent]
    normals = np.where(relative[:, None], -normals, normals)
    vote = np.sign(np.einsum("ij,ij->i", normals, _towards_outside(points)))
    flip_piece = np.bincount(piece, vote, minlength=count) < 0
    return np.where(flip_piece[piece][:, None], -normals, normals)


def _towards_outside(points, voxel=0.015):
    """(n, 3) float: direction from each point to the nearest surely-outside voxel.

    Points are splatted into a grid, thickened by one voxel (which seals holes of up to
    about 4 voxels), and the empty space connected to the grid's border is outside. The
    nearest outside voxel always touches one that is not (one a step nearer would be
    outside too), so only those are searched.
    """
    low = points.min(axis=0) - 3 * voxel
    keys = np.floor((points - low) / voxel).astype(np.int64)
    occupied = np.zeros(keys.max(axis=0) + 4, bool)
    occupied[tuple(keys.T)] = True
    occupied = scipy.ndimage.binary_dilation(occupied, iterations=1)
    labels, _ = scipy.ndimage.label(~occupied)
    outside = labels == labels[0, 0, 0]
    outside &= scipy.ndimage.binary_dilation(~outside, structure=np.ones((3, 3, 3), bool))
    outside_centres = (np.argwhere(outside) + 0.5) * voxel + low
    _, nearest = cKDTree(outside_centres).query(points, workers=-1)
    return outside_centres[nearest] - points


# ---------------------------------------------------------------- octree

def _leaf_cells(surface, cell_size):
    """The inside leaf cells of the surface octree (_octree_leaves): centres (c, 3) and
    depths (c,), metres. A coarse leaf's depth is measured once it is known to be
    inside: far outside the body the k-d tree's search is at its dearest."""
    centres, sizes, depths = _octree_leaves(surface, cell_size)
    inside = surface.inside(centres)
    for size in np.unique(sizes[inside & np.isnan(depths)]):
        at = np.flatnonzero(inside & (sizes == size))
        # a leaf that does not touch the surface is a child of one that does: nearer than 2.6 x its size
        depths[at], _ = surface.tree.query(centres[at], distance_upper_bound=3 * size, workers=-1)
    keep = inside & np.isfinite(depths)
    return centres[keep], depths[keep]


def _octree_leaves(surface, cell_size):
    """Leaf cells of the surface octree: centres (c, 3), sizes (c,) and depths (c,),
    metres, the depth NaN (not yet measured) but at the finest level.

    Start from a cubic grid of 16 cm cells centred on the origin and split every cell
    that touches the surface (whether it does needs the distance only up to its half
    diagonal), down to `cell_size`. A leaf that does not touch the surface is a child
    of one that does, so its depth d lies between 0.87 and 2.6 times its size: cells
    come out finer where the body is thinner, as the paper's octree. The finest leaves
    are kept when at least cell_size / 2 deep.
    """
    levels = max(0, int(np.ceil(np.log2(0.16 / cell_size))))
    size = cell_size * 2 ** levels
    half_count = int(np.ceil(surface.extent / size))
    axis = (np.arange(-half_count, half_count) + 0.5) * size
    cells = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    children = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) / 4.0
    leaves, sizes = [], []
    while size > cell_size * (1 + 1e-9):
        half_diagonal = size * np.sqrt(3) / 2
        depth, _ = surface.tree.query(cells, distance_upper_bound=half_diagonal * (1 + 1e-6), workers=-1)
        split = depth <= half_diagonal
        leaves.append(cells[~split])
        sizes.append(np.full(int((~split).sum()), size))
        cells = (cells[split][:, None, :] + children[None] * size).reshape(-1, 3)
        size /= 2
    depth, _ = surface.tree.query(cells, distance_upper_bound=3 * size, workers=-1)
    finest = (depth >= 0.5 * cell_size) & np.isfinite(depth)
    coarse = sum(len(leaf) for leaf in leaves)
    return (np.vstack(leaves + [cells[finest]]), np.concatenate(sizes + [np.full(int(finest.sum()), size)]),
            np.concatenate([np.full(coarse, np.nan), depth[finest]]))


# ---------------------------------------------------------------- packing

def _pack_spheres(centers, radii, n_spheres):
    """Indices of the spheres kept by greedy packing, largest first, about n_spheres."""
    order = np.argsort(-radii, kind="stable")
    if len(radii) <= n_spheres:
        return order
    tree = cKDTree(centers)
    best = None
    tried = []  # (log overlap, log count), one per pass
    overlap = 0.85  # about 2,200 spheres on an adult body with 1 cm cells
    for _ in range(6):
        kept = _greedy_packing(tree, centers, radii, order, overlap)
        if best is None or abs(len(kept) - n_spheres) < abs(len(best) - n_spheres):
            best = kept
        if abs(len(kept) - n_spheres) <= 0.1 * n_spheres:  # "about" n_spheres
            break
        tried.append((np.log(overlap), np.log(len(kept))))
        # the count falls about as overlap^-1.9; later passes use the measured slope,
        # kept inside the bracket of the passes so far
        slope = -1.9
        if len(tried) >= 2 and tried[-1][0] != tried[-2][0]:
            slope = min(-0.5, (tried[-1][1] - tried[-2][1]) / (tried[-1][0] - tried[-2][0]))
        guess = tried[-1][0] + (np.log(n_spheres) - tried[-1][1]) / slope
        below = [x for x, n in tried if n < np.log(n_spheres)]  # overlaps too large
        above = [x for x, n in tried if n > np.log(n_spheres)]  # overlaps too small
        if below and above and not max(above) < guess < min(below):
            guess = 0.5 * (max(above) + min(below))
        overlap = float(np.exp(guess))
    return best


def _greedy_packing(tree, centers, radii, order, overlap, batch=128):
    """Accept spheres in `order`; each accepted one blocks the smaller ones it overlaps.

    Spheres i and j overlap when |c_i - c_j| < overlap x (r_i + r_j). A later sphere is
    never larger, so the ball of radius 2 x overlap x r_i around i holds all it blocks.
    The balls are queried `batch` places of the order at a time, for the spheres not yet
    blocked there; one that an earlier one of its batch blocks is passed over as before.
    """
    blocked = np.zeros(len(radii), bool)
    kept = []
    for start in range(0, len(order), batch):
        block = order[start:start + batch]
        block = block[~blocked[block]]
        if not len(block):
            continue
        near = tree.query_ball_point(centers[block], 2 * overlap * radii[block], return_sorted=False)
        counts = np.fromiter(map(len, near), np.int64, len(near))
        j = np.fromiter(itertools.chain.from_iterable(near), np.int64, int(counts.sum()))
        owner = np.repeat(np.arange(len(block)), counts)  # the place in the block each ball's sphere has
        i = block[owner]
        offset = np.take(centers, j, axis=0) - np.take(centers, i, axis=0)
        reach = overlap * (radii[i] + radii[j])
        hit = np.einsum("ij,ij->i", offset, offset) < reach * reach
        ends = np.cumsum(np.bincount(owner[hit], minlength=len(block))).tolist()
        j = j[hit]
        begin = 0
        for k, end in zip(block.tolist(), ends):
            if not blocked[k]:
                kept.append(k)
                blocked[j[begin:end]] = True
            begin = end
    return np.asarray(kept, np.int64)
