import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from scanrig import interior_cloud, load_scan
from scanrig.geometry import WindingNumbers
from scanrig.interior import InteriorOptions, _hole_caps

from conftest import punch_holes, random_rotation, winding


def test_sphere_centres_and_radii_are_exact(ball):
    cloud = interior_cloud(load_scan(ball), n_spheres=300)
    distance_to_centre = np.linalg.norm(cloud.centers, axis=1)
    assert (distance_to_centre < 0.5).all()
    # |SDF| of a sphere is 0.5 - |c|; faceting and 4 mm samples cost well under 2 mm
    assert np.abs(cloud.radii - (0.5 - distance_to_centre)).max() < 0.002
    assert 250 <= len(cloud) <= 350


@pytest.mark.parametrize("accuracy", sorted({InteriorOptions().mesh_accuracy, InteriorOptions().surfel_accuracy}))
def test_winding_numbers_tell_inside_from_outside_as_the_exact_ones_do(body, accuracy):
    import igl

    vertices, faces = np.asarray(body.vertices, float), np.asarray(body.faces, np.int64)
    rng = np.random.default_rng(0)
    queries = rng.uniform(body.bounds[0] - 0.05, body.bounds[1] + 0.05, size=(20_000, 3))
    gap, _ = cKDTree(body.sample(200_000, seed=0)).query(queries)
    queries = queries[gap > 0.01]  # where the surface's facets cannot make it a close call
    exact = igl.winding_number(vertices, faces, queries)
    winding = WindingNumbers(vertices, faces, accuracy)
    fast = winding(queries)
    assert ((fast > 0.5) == (exact > 0.5)).all()
    assert (exact > 0.5).sum() > 300  # inside and outside both tried
    assert np.abs(fast - exact).max() < 0.2
    # the hierarchy is built once: each query set gets what it gets alone
    assert np.array_equal(np.concatenate([winding(queries[:100]), winding(queries[100:])]), fast)
    assert winding(np.zeros((0, 3))).shape == (0,)


def test_holed_sphere_inside_test(ball):
    rng = np.random.default_rng(0)
    centres = ball.vertices[rng.choice(len(ball.vertices), 5, replace=False)]
    holed = punch_holes(ball, centres, radius=0.15)
    assert not holed.is_watertight
    cloud = interior_cloud(load_scan(holed), n_spheres=300)
    assert (np.linalg.norm(cloud.centers, axis=1) < 0.5).all()
    # the caps put the skin back where it was: radii still match the intact sphere
    error = np.abs(cloud.radii - (0.5 - np.linalg.norm(cloud.centers, axis=1)))
    assert np.percentile(error, 95) < 0.01


def test_hole_caps_close_the_chain(ball):
    holed = punch_holes(ball, [ball.vertices[0], ball.vertices[100]], radius=0.1)
    cap_vertices, cap_faces = _hole_caps(np.asarray(holed.vertices), np.asarray(holed.faces),
                                         InteriorOptions().cap_flatness)
    assert len(cap_vertices) == 2
    closed = trimesh.Trimesh(np.vstack([holed.vertices, cap_vertices]),
                             np.vstack([holed.faces, cap_faces]), process=False)
    assert closed.is_watertight and closed.is_winding_consistent


def test_holed_damaged_body(body):
    rng = np.random.default_rng(1)
    centres = body.triangles_center[rng.choice(len(body.faces), 6, replace=False)]
    holed = punch_holes(body, centres, radius=0.05)
    noisy = trimesh.Trimesh(holed.vertices + rng.normal(scale=0.002, size=holed.vertices.shape),
                            holed.faces, process=False)
    cloud = interior_cloud(load_scan(noisy))
    assert np.mean(winding(body, cloud.centers) > 0.5) >= 0.995
    assert 1800 <= len(cloud) <= 2600


def test_deterministic(body):
    scan = load_scan(body)
    a, b = interior_cloud(scan), interior_cloud(scan)
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.radii, b.radii)


@pytest.mark.parametrize("seed", [0, 1])
def test_invariant_to_rotation_translation_and_millimetres(body, seed):
    cloud = interior_cloud(load_scan(body))
    rotation = random_rotation(seed)
    shift = np.array([0.7, -1.3, 2.0])
    scan = load_scan(((body.vertices @ rotation.T + shift) * 1000.0, body.faces))
    assert scan.units == "mm"
    moved = interior_cloud(scan)
    assert abs(len(moved) - len(cloud)) <= 0.02 * len(cloud)
    back = (moved.centers - shift) @ rotation
    gap, _ = cKDTree(cloud.centers).query(back)
    assert gap.max() < 0.001
    # the input-frame view is in millimetres
    assert np.allclose(moved.centers_in_input(), moved.centers * 1000.0)
    assert np.allclose((moved.to_input @ np.append(moved.centers[0], 1))[:3], moved.centers[0] * 1000)


@pytest.mark.parametrize("with_normals", [True, False])
def test_point_cloud_input(body, with_normals):
    points, face = trimesh.sample.sample_surface(body, 60000, seed=0)
    array = np.hstack([points, body.face_normals[face]]) if with_normals else points
    cloud = interior_cloud(load_scan(array))
    inside = np.mean(winding(body, cloud.centers) > 0.5)
    assert inside >= (0.98 if with_normals else 0.95)
    assert 1800 <= len(cloud) <= 2600


def test_a_surface_turned_inside_out_gives_the_same_cloud(body):
    """A mesh wound inside out (a mirrored export) and points whose normals point into
    the body are read the right way out."""
    cloud = interior_cloud(load_scan(body), n_spheres=300)
    inverted = interior_cloud((np.asarray(body.vertices), np.asarray(body.faces)[:, ::-1]), n_spheres=300)
    assert np.allclose(inverted.centers, cloud.centers, atol=1e-9)
    assert np.allclose(inverted.radii, cloud.radii, atol=1e-9)
    points, face = trimesh.sample.sample_surface(body, 20000, seed=0)
    outwards = interior_cloud(np.hstack([points, body.face_normals[face]]), n_spheres=300)
    inwards = interior_cloud(np.hstack([points, -body.face_normals[face]]), n_spheres=300)
    assert np.allclose(inwards.centers, outwards.centers, atol=1e-9)


def test_a_part_wound_the_other_way_is_inside_too(body):
    """A part of a mesh exported wound the other way (a mirrored shin: its winding
    number is near -1 inside) fills with spheres as it does wound the right way."""
    vertices, faces = np.asarray(body.vertices), np.asarray(body.faces)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = vertices[faces].mean(axis=1)
    shin = (centre[:, 1] < low[1] + 0.28 * (high[1] - low[1])) & (centre[:, 0] > 0.5 * (low[0] + high[0]))
    mirrored = faces.copy()
    mirrored[shin] = mirrored[shin][:, ::-1]
    clouds = [interior_cloud((vertices, f), n_spheres=600) for f in (faces, mirrored)]
    corner = low[1] + 0.25 * (high[1] - low[1]), 0.5 * (low[0] + high[0])
    in_shin = [np.sum((c.centers[:, 1] < corner[0]) & (c.centers[:, 0] > corner[1])) for c in clouds]
    assert in_shin[0] > 10
    assert in_shin[1] >= 0.8 * in_shin[0]


def test_takes_whatever_load_scan_takes(body, tmp_path):
    """A trimesh, (V, F) arrays, a point array or a path give the cloud of the loaded scan."""
    expected = interior_cloud(load_scan(body), n_spheres=300)
    path = tmp_path / "body.ply"
    body.export(path)
    for source in (body, (np.asarray(body.vertices), np.asarray(body.faces)), path):
        cloud = interior_cloud(source, n_spheres=300)
        assert np.allclose(cloud.centers, expected.centers, atol=1e-6)
    points = np.asarray(body.sample(20000, seed=0))
    assert np.allclose(interior_cloud(points, n_spheres=300).centers,
                       interior_cloud(load_scan(points), n_spheres=300).centers, atol=1e-6)
    with pytest.raises(ValueError, match="n_spheres"):
        interior_cloud(body, n_spheres=0)


def test_estimated_normals_point_out_where_two_parts_press_together():
    """A thigh pressed to the belly, as two cylinders touching along their length and
    sampled all over: the propagation's neighbours cross from one to the other with
    parallel normals, and before the |w| check 39 % of the normals pointed in."""
    from scanrig.interior import _PointSurface

    trunk = trimesh.creation.cylinder(radius=0.08, height=0.5, sections=64)
    thigh = trimesh.creation.cylinder(radius=0.06, height=0.4, sections=64)
    thigh.apply_translation([0.14, 0.0, 0.0])
    points, normals = [], []
    for seed, part in enumerate((trunk, thigh)):
        sample, face = trimesh.sample.sample_surface(part, 30_000, seed=seed)
        points.append(sample)
        normals.append(part.face_normals[face])
    points, normals = np.vstack(points), np.vstack(normals)
    surface = _PointSurface(points, None)
    _, nearest = cKDTree(points).query(surface.points @ surface.rotation.T + surface.origin)
    estimated = surface.normals @ surface.rotation.T
    assert np.mean(np.einsum("ij,ij->i", estimated, normals[nearest]) > 0) > 0.99
