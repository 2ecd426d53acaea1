import numpy as np
import pytest
import trimesh
from pathlib import Path

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def body() -> trimesh.Trimesh:
    """A human body from anny: Y up, metres, watertight, 26.7k faces."""
    return trimesh.load(DATA / "anny_body.ply", process=False)


@pytest.fixture(scope="session")
def ball() -> trimesh.Trimesh:
    """A sphere of 0.5 m radius: a human-sized closed surface with known distances."""
    return trimesh.creation.icosphere(subdivisions=5, radius=0.5)


def random_rotation(seed):
    from scipy.spatial.transform import Rotation
    return Rotation.random(random_state=seed).as_matrix()


def winding(mesh, points):
    import igl
    return igl.fast_winding_number(np.asarray(mesh.vertices, float),
                                   np.asarray(mesh.faces, np.int64), np.asarray(points, float))


def punch_holes(mesh, centres, radius):
    """The mesh without the faces within `radius` of any centre."""
    near = np.min(np.linalg.norm(mesh.triangles_center[:, None] - np.asarray(centres)[None], axis=2), axis=1)
    return trimesh.Trimesh(mesh.vertices, mesh.faces[near > radius], process=False)


@pytest.fixture(scope="session")
def fixed_scans():
    """Three fixed synthetic scans with their truth (seed 7777: no dataset uses it)."""
    from scanrig.synth.sample import make_sample
    return [make_sample(7777, index) for index in range(3)]
