"""Human test bodies for the benchmarks and tests, made from the `anny` body model.

    python benchmarks/bodies.py body tests/data/anny_body.ply
    python benchmarks/bodies.py example examples/scan.ply

The first regenerates the committed body: anny's default phenotype, topology
`anny-noeyes-notongue`, rest pose, metres, +Y up (needs `pip install anny`; anny builds
its cache, ~1 min, on first use). The second makes the bundled example scan from it:
damaged as `damage` says, turned by a seeded uniform random rotation, in millimetres.
"""
import os
import sys
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

BODY = Path(__file__).resolve().parents[1] / "tests" / "data" / "anny_body.ply"


def anny_body() -> trimesh.Trimesh:
    """The default anny body in its rest pose: Y up, facing +Z, metres, feet on y = 0."""
    os.environ.setdefault("ANNY_CACHE_DIR", os.path.expanduser("~/.cache/anny"))
    import anny
    import torch

    model = anny.Anny(topology="anny-noeyes-notongue")
    with torch.no_grad():
        out = model()
    vertices = out["vertices"][0].double().numpy()
    faces = model.get_triangular_faces().numpy()
    # anny is Z up, facing -Y; turn it to Y up, facing +Z (the realval convention)
    vertices = vertices[:, [0, 2, 1]] * np.array([1.0, 1.0, -1.0])
    vertices[:, 1] -= vertices[:, 1].min()
    return trimesh.Trimesh(vertices, faces, process=False)


def body(subdivisions: int = 0) -> trimesh.Trimesh:
    """The committed body, midpoint-subdivided (4x faces) `subdivisions` times."""
    mesh = trimesh.load(BODY, process=False)
    vertices, faces = mesh.vertices, mesh.faces
    for _ in range(subdivisions):
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    return trimesh.Trimesh(vertices, faces, process=False)


def damage(mesh: trimesh.Trimesh, seed: int) -> trimesh.Trimesh:
    """Six holes (~15 % of faces), 2 mm noise, three floating fragments, a shifted patch.

    Noise: Gaussian, 2 mm standard deviation per axis. Holes: faces within a radius of
    six random surface points, the radius chosen to remove 15 % of faces. Fragments:
    spheres of 2-4 cm radius 15-30 cm off the body. Patch: the faces within 15 cm of a
    random surface point, copied and shifted 1.5 cm along a random direction, so it
    cuts through the original skin.
    """
    rng = np.random.default_rng(seed)
    vertices = mesh.vertices.copy()
    faces = mesh.faces.copy()
    centres = mesh.triangles_center
    seeds = centres[rng.choice(len(faces), 6, replace=False)]
    nearest = np.min(np.linalg.norm(centres[:, None] - seeds[None], axis=2), axis=1)
    radius = np.quantile(nearest, 0.15)
    holed = faces[nearest > radius]
    patch_centre = centres[rng.integers(len(faces))]
    patch = faces[np.linalg.norm(centres - patch_centre, axis=1) < 0.15]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    shifted = vertices + 0.015 * direction
    parts_v = [vertices, shifted]
    parts_f = [holed, patch + len(vertices)]
    offset = 2 * len(vertices)
    for _ in range(3):
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.02, 0.04))
        away = rng.normal(size=3)
        away /= np.linalg.norm(away)
        where = vertices.mean(axis=0) + away * (np.ptp(vertices, axis=0).max() / 2 + rng.uniform(0.15, 0.3))
        parts_v.append(sphere.vertices + where)
        parts_f.append(sphere.faces + offset)
        offset += len(sphere.vertices)
    vertices = np.vstack(parts_v)
    vertices[: 2 * len(mesh.vertices)] += rng.normal(scale=0.002, size=(2 * len(mesh.vertices), 3))
    return trimesh.Trimesh(vertices, np.vstack(parts_f), process=False)


def example_scan(seed: int = 7) -> trimesh.Trimesh:
    """A damaged body in a random 3D rotation, in millimetres."""
    scan = damage(body(0), seed)
    rotation = Rotation.random(random_state=seed).as_matrix()
    return trimesh.Trimesh((scan.vertices @ rotation.T + [0.3, 1.2, -0.5]) * 1000.0,
                           scan.faces, process=False)


if __name__ == "__main__":
    what, target = sys.argv[1], sys.argv[2]
    mesh = anny_body() if what == "body" else example_scan()
    print(len(mesh.vertices), "vertices", len(mesh.faces), "faces", mesh.extents, "extent")
    Path(target).parent.mkdir(parents=True, exist_ok=True)
    mesh.export(target)
