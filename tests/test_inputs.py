"""Every kind of input users bring gives the same body: cracked seams, triangle soups,
layers, point clouds; a single view is refused (the robustness matrix's kinds)."""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import scanrig
from scanrig.geometry import volume_centroid
from scanrig.interior import _MeshSurface, _PointSurface
from scanrig.synth.damage import (INPUT_KINDS, cracked_seams, inner_layer, input_kind, scanner_views, triangle_soup,
                                  truncated)

from conftest import winding

pytestmark = pytest.mark.slow  # rigs whole bodies as every kind of input


@pytest.fixture(scope="module")
def upright(body):
    """The test body as the kinds take it, with joints placed by a first rig."""
    vertices, faces = np.asarray(body.vertices, float), np.asarray(body.faces)
    return vertices, faces, scanrig.rig((vertices, faces), units="m", skin=False).joints


@pytest.mark.parametrize("kind", [k for k in INPUT_KINDS if k != "subdivided_1m"])  # (no seed: plain subdivision)
def test_every_kind_is_deterministic_by_seed(upright, kind):
    vertices, faces, joints = upright
    a, b = (input_kind(kind, vertices, faces, joints, np.random.default_rng(1)) for _ in range(2))
    for x, y in zip(a, b):
        assert (x is None and y is None) or np.array_equal(x, y)


def test_a_cracked_copy_and_a_soup_load_as_the_same_body(upright):
    """The loader zips the seams that noise opened and welds a soup: the same faces,
    the same surface within the crack's width, and the same interior cloud."""
    vertices, faces, _ = upright
    welded = scanrig.load_scan((vertices, faces), units="m")
    # a mesh split at its seams into 60 islands (faces by their nearest of 60 seeds),
    # every island with its own vertex copies, as UV islands are
    centres = vertices[faces].mean(axis=1)
    seeds = centres[np.random.default_rng(0).choice(len(faces), 60, replace=False)]
    island = cKDTree(seeds).query(centres)[1]
    copies = [np.unique(faces[island == k]) for k in range(60)]
    split_vertices = np.vstack([vertices[c] for c in copies])
    offsets = np.cumsum([0] + [len(c) for c in copies])
    split_faces = np.vstack([np.searchsorted(c, faces[island == k]) + offsets[k] for k, c in enumerate(copies)])
    cracked_vertices, _, _ = cracked_seams(split_vertices, split_faces, np.random.default_rng(0), sigma=0.001)
    soup_vertices, soup_faces, _ = triangle_soup(vertices, faces, np.random.default_rng(0))
    cloud = scanrig.interior_cloud(welded)
    for source in ((cracked_vertices, split_faces), (soup_vertices, soup_faces)):
        scan = scanrig.load_scan(source, units="m")
        assert abs(len(scan.faces) - len(welded.faces)) <= 0.002 * len(welded.faces)
        gap, _ = cKDTree(welded.vertices).query(scan.vertices)
        assert np.percentile(gap, 99) < 0.005
        other = scanrig.interior_cloud(scan)
        # the packings may differ (by up to a fifth in count); the volume they fill may not
        assert abs(len(other) - len(cloud)) <= 0.2 * len(cloud)
        assert np.linalg.norm(volume_centroid(other.centers, other.radii)
                              - volume_centroid(cloud.centers, cloud.radii)) < 0.01
        assert np.mean(winding_inside(vertices, faces, other.centers)) >= 0.99


def winding_inside(vertices, faces, points):
    return winding(trimesh.Trimesh(vertices, faces, process=False), points) > 0.5


def _depths(surface, points):
    """|SDF| of an interior surface (interior._MeshSurface or _PointSurface) at points."""
    return surface.tree.query((points - surface.origin) @ surface.rotation)[0]


@pytest.mark.parametrize("depth, tolerance", [(0.015, 0.003), (0.006, 0.007)])
def test_a_hidden_inner_layer_is_not_the_skin(upright, depth, tolerance):
    """An inner garment layer 15 mm under the torso's skin, kept in the mesh (the
    loader would drop it as a piece inside the body: here the interior cloud gets it),
    changes neither the interior's volume nor the joints much: the layer test leaves
    it out of the distances. One 6 mm under it, shallower than InteriorOptions.layer_gap, is taken for
    skin, but the caps across its openings (at the neck, arms and waist, inside the
    body) are not."""
    vertices, faces, joints = upright
    layered_vertices, layered_faces, _ = inner_layer(vertices, faces, joints, np.random.default_rng(3), depth=depth)
    plain = scanrig.interior_cloud((vertices, faces))
    error = np.abs(_depths(_MeshSurface(layered_vertices, layered_faces), plain.centers) - plain.radii)
    assert np.percentile(error, 99) < tolerance
    rig = scanrig.rig((layered_vertices, layered_faces), units="m", skin=False)
    assert np.linalg.norm(rig.joints - joints, axis=1).max() < 0.05


@pytest.mark.parametrize("with_normals", [False, True])
def test_surface_points_of_every_layer_give_the_mesh_joints(upright, with_normals):
    """Points sampled from the skin and from an inner layer 15 mm under the torso's:
    the cloud fills what the skin's points alone fill, and the joints are the mesh's."""
    vertices, faces, joints = upright
    layered = inner_layer(vertices, faces, joints, np.random.default_rng(3), depth=0.015)
    points, _, normals = input_kind("points_normals" if with_normals else "points", *layered[:2], joints,
                                    np.random.default_rng(0))
    plain = scanrig.interior_cloud((vertices, faces))
    error = np.abs(_depths(_PointSurface(points, normals), plain.centers) - plain.radii)
    assert np.percentile(error, 95) < 0.005
    rig = scanrig.rig(points if normals is None else np.hstack([points, normals]), units="m", skin=False)
    assert np.mean(np.linalg.norm(rig.joints - joints, axis=1) <= 0.05) >= 0.9


def test_a_single_view_is_refused_with_a_clear_message(upright):
    vertices, faces, _ = upright
    front, _, _ = scanner_views(vertices, faces, np.random.default_rng(0), views=1)
    assert scanrig.interior_cloud(front).coverage < 0.9
    with pytest.raises(scanrig.ScanError, match="covers too little of the body"):
        scanrig.rig(front, units="m")
    eight, _, _ = scanner_views(vertices, faces, np.random.default_rng(0), views=8)
    assert scanrig.interior_cloud(eight).coverage > 0.95


@pytest.mark.parametrize("as_points", [False, True])
def test_a_scan_that_missed_the_feet_sees_out_of_the_cut(upright, as_points):
    """The body cut across the shins (truncated: the mesh past the cut gone, the cut left
    open): rays from the joints by the cut leave through it, though the mesh's hole cap
    closes it for the inside test; the whole body's joints see (nearly) no way out, and
    the rig's confidence says the feet are a guess."""
    from scanrig.confidence import FEATURES
    from scanrig.skeleton import JOINT_INDEX

    vertices, faces, joints = upright
    cut, cut_faces, _ = truncated(vertices, faces, joints, np.random.default_rng(0), part="feet")
    feet = [JOINT_INDEX[n] for n in ("l_ankle", "r_ankle", "l_toe", "r_toe")]
    assert (cut[:, 1] < joints[feet, 1].max()).sum() == 0  # the feet are gone
    whole = scanrig.interior_cloud(scanrig.load_scan((vertices, faces), units="m"))
    assert whole.open_share(joints).max() < 0.05
    source = (cut, cut_faces)
    if as_points:
        source = trimesh.Trimesh(cut, cut_faces, process=False).sample(60_000, seed=0)
    rig = scanrig.rig(source, units="m", skin=False)
    cloud = scanrig.interior_cloud(scanrig.load_scan(source, units="m"))
    ankles = [JOINT_INDEX["l_ankle"], JOINT_INDEX["r_ankle"]]
    assert cloud.open_share(rig.joints[ankles]).min() > 0.05
    assert rig.evidence[ankles, FEATURES.index("open_rays")].min() > 0.05
    assert rig.confidence[feet].max() < 0.5


def test_a_truncated_scan_loses_the_part_past_its_cut(upright):
    vertices, faces, joints = upright
    from scanrig.skeleton import JOINT_INDEX

    for part, gone in (("head", "head"), ("hand", None)):
        cut, cut_faces, _ = truncated(vertices, faces, joints, np.random.default_rng(3), part=part)
        assert 0.5 * len(faces) < len(cut_faces) < len(faces) and cut_faces.max() < len(cut)
        if gone:  # the head keeps its joint, but not its crown
            assert cut[:, 1].max() < vertices[:, 1].max() - 0.02
            assert cut[:, 1].max() > joints[JOINT_INDEX[gone], 1]
