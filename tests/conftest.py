import json
import shutil
import subprocess

import numpy as np
import pytest
import trimesh
from pathlib import Path

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools" / "gltf"
WEB = ROOT / "src" / "scanrig" / "web"


# the quick tier (-m "not slow") leaves out the tests that need npm, a browser, the
# data engine (anny) or a cluster: those that use these fixtures, and whole modules
# marked slow (pytestmark)
SLOW_FIXTURES = {"validator", "viewer_assets", "fixed_scans"}


def pytest_collection_modifyitems(items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def npm_ci(folder):
    """Install a folder's locked npm packages (first use only)."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.fail("node and npm are needed (apt install nodejs npm)")
    if not (folder / "node_modules").exists():
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=folder, check=True, capture_output=True)


@pytest.fixture(scope="session")
def viewer_assets():
    """three.js for scanrig serve's page, from the committed lockfile."""
    npm_ci(WEB)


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


@pytest.fixture(scope="session")
def validator():
    """The Khronos glTF Validator (npm gltf-validator), installed on first use."""
    npm_ci(TOOLS)

    def validate(path):
        out = subprocess.run(["node", str(TOOLS / "validate.mjs"), str(path)], capture_output=True,
                             text=True, check=True)
        return json.loads(out.stdout)["issues"]
    return validate


@pytest.fixture
def s3():
    """An empty S3 server for this test, its environment set (tests/s3_server.py);
    yields an s3fs filesystem on it."""
    import fsspec
    from s3_server import environment, s3_server

    with s3_server() as variables, environment(variables):
        yield fsspec.filesystem("s3", skip_instance_cache=True)


def segmented_upright(body):
    """The body's cloud segmented in its own upright frame, facing +Z, as the pipeline
    does before its refinement: (canonical centres, radii, the Segmentation, the
    extracted joints, their attention confidence, the refined joints)."""
    from scanrig.geometry import volume_centroid
    from scanrig.interior import interior_cloud
    from scanrig.io import load_scan
    from scanrig.orient import CanonicalFrame
    from scanrig.frames import read
    from scanrig.pipeline import RigOptions, _Clock
    from scanrig.refine import refine_joints

    cloud = interior_cloud(load_scan(body))
    frame = CanonicalFrame.from_orientation([0, 1, 0], [0, 0, 1], volume_centroid(cloud.centers, cloud.radii))
    found = read(cloud, frame, RigOptions(refine_joints=False), _Clock(), refine_facing=False)
    centers = found.frame.to_canonical(cloud.centers)
    return (centers, cloud.radii, found.parts, found.joints, found.confidence,
            refine_joints(centers, cloud.radii, found.parts, found.joints))


def write_rigged_subjects(folder, body, truth):
    """A folder shaped like realval: two subjects, the body and a copy 0.9 its size,
    whose truth is `truth` (21, 3) (scaled with the copy)."""
    from scanrig.skeleton import JOINT_NAMES

    for name, scale in (("house_a", 1.0), ("house_b", 0.9)):
        subject = Path(folder) / name
        subject.mkdir(parents=True)
        scaled = body.copy()
        scaled.apply_scale(scale)
        scaled.export(subject / "rest.ply")
        joints = {n: list(scale * p) for n, p in zip(JOINT_NAMES, truth)}
        (subject / "rest_joints.json").write_text(json.dumps({"joints21": joints}))
