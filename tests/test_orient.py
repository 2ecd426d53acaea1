import numpy as np
import pytest

from scanrig.orient import CanonicalFrame, OrientConfig, align_up, slice_images, up_input, yaw_of

from conftest import random_rotation


def test_canonical_frame_round_trip_is_exact():
    rotation = random_rotation(3)
    frame = CanonicalFrame.from_orientation(up=rotation[:, 1], facing=rotation[:, 2] + 0.1 * rotation[:, 1],
                                            origin=[0.3, -1.0, 2.0], scale=0.001)
    points = np.random.default_rng(0).normal(size=(50, 3)) * 1000
    canonical = frame.to_canonical(points)
    assert np.allclose(frame.to_input(canonical), points, atol=1e-9)
    homogeneous = np.column_stack([points, np.ones(50)]) @ frame.matrix.T
    assert np.allclose(homogeneous[:, :3], canonical)
    # the canonical axes: up -> +Y, facing (made orthogonal) -> +Z, left = up x facing -> +X
    assert np.allclose(frame.rotation @ rotation[:, 1], [0, 1, 0])
    assert np.allclose(frame.rotation @ rotation[:, 2], [0, 0, 1])
    assert np.allclose(np.linalg.det(frame.rotation), 1)


def test_align_up():
    for seed in range(5):
        up = random_rotation(seed)[:, 0]
        assert np.allclose(align_up(up) @ up, [0, 1, 0])
    assert np.allclose(align_up([0, -1, 0]) @ [0, -1, 0], [0, 1, 0])


def test_up_input_turns_with_the_cloud(body):
    from scanrig import interior_cloud, load_scan

    cloud = interior_cloud(load_scan(body))
    x, axes = up_input(cloud.centers, cloud.radii, 256)
    rotation = random_rotation(7)
    x2, axes2 = up_input(cloud.centers @ rotation.T, cloud.radii, 256)
    assert np.allclose(x, x2, atol=1e-6)          # the network sees the same input...
    assert np.allclose(axes2, axes @ rotation.T)  # ...and its answer turns with the cloud


def test_slices_turn_with_yaw(body):
    from scanrig import interior_cloud, load_scan

    cloud = interior_cloud(load_scan(body))
    up = np.array([0.0, 1.0, 0.0])
    images = slice_images(cloud.centers, cloud.radii, up, 8, 64)
    assert images.shape == (8, 64, 64) and 0.01 < images.mean() < 0.3
    # a quarter turn about up: (x, z) -> (z, -x), the image turns with it
    turn = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    turned = slice_images(cloud.centers @ turn.T, cloud.radii, up, 8, 64)
    overlap = (np.rot90(images, k=1, axes=(1, 2)) * turned).sum() / turned.sum()
    assert overlap > 0.8 or (np.rot90(images, k=-1, axes=(1, 2)) * turned).sum() / turned.sum() > 0.8
    assert np.allclose(yaw_of([0, 0, 1], up), [0, 1])


def test_network_shapes():
    torch = pytest.importorskip("torch")
    import dataclasses

    from scanrig.nets import FacingViT, UpNet

    config = OrientConfig()
    up_net, facing_net, flip_net = UpNet(), FacingViT(**dataclasses.asdict(config)), UpNet(4)
    assert up_net(torch.zeros(2, config.up_points, 4)).shape == (2, 3)
    assert flip_net(torch.zeros(2, config.flip_points, 4)).shape == (2, 4)
    merged, per_slice = facing_net(torch.zeros(2, config.slices, config.image, config.image))
    assert merged.shape == (2, 2) and per_slice.shape == (2, config.slices, 2)


def test_shipped_weights_on_fixed_scans(body, fixed_scans):
    """A regression guard, not the benchmark: the shipped weights on the test body under
    six fixed rotations, and on three fixed synthetic scans (seed 7777, never trained on)."""
    from scanrig import interior_cloud, load_scan
    from scanrig.metrics import angle_deg
    from scanrig.orient import estimate_orientation
    up_errors, facing_errors = [], []
    cloud = interior_cloud(load_scan(body))
    for seed in range(6):
        rotation = random_rotation(100 + seed)
        turned = type("Cloud", (), {"centers": cloud.centers @ rotation.T, "radii": cloud.radii})
        o = estimate_orientation(turned)
        up_errors.append(angle_deg(o.up, rotation[:, 1]))
        facing_errors.append(angle_deg(o.facing, rotation[:, 2]))
    for s in fixed_scans:
        scan = load_scan((s["vertices"], s["faces"]), units=str(s["units"]))
        o = estimate_orientation(interior_cloud(scan))
        up_errors.append(angle_deg(o.up, s["up"]))
        facing_errors.append(angle_deg(o.facing, s["facing"]))
    assert np.median(up_errors) < 10 and np.median(facing_errors) < 25, (up_errors, facing_errors)
    assert np.max(facing_errors) < 120  # no scan turned fully around


def test_half_turn_check_names_the_half_turn(body):
    """The shipped half-turn check on the upright test body (Y up, facing +Z) put in
    each of the four half-turned frames; with the up given, it never turns up over."""
    from scanrig import interior_cloud, load_scan
    from scanrig.orient import HALF_TURNS, estimate_orientation, shipped_model

    cloud = interior_cloud(load_scan(body))
    model = shipped_model()
    up, facing = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    for k, turn in enumerate(HALF_TURNS):
        found, posterior = model.half_turn(cloud.centers, cloud.radii, turn[1] * up, turn[2] * facing)
        assert found == k and posterior > 0.8, (k, found, posterior)
        found, _ = model.half_turn(cloud.centers, cloud.radii, turn[1] * up, turn[2] * facing, hypotheses=2)
        assert found in (0, 1)
    given = estimate_orientation(cloud, up=-up)  # a wrong up, given: it stands
    assert np.allclose(given.up, -up)


def test_skeleton_frame_is_mirror_symmetric_and_turns_with_the_skeleton(fixed_scans):
    """The skeleton-frame model gives the mirror image of a skeleton the mirrored frame
    exactly, and for a true skeleton tilted by 8 degrees it finds most of the tilt."""
    from scipy.spatial.transform import Rotation

    from scanrig.metrics import angle_deg
    from scanrig.orient import skeleton_frame
    from scanrig.skeleton import MIRROR
    from scanrig.units import UNIT_SCALE

    flip = np.array([-1.0, 1.0, 1.0])
    errors, before = [], []
    for i, s in enumerate(fixed_scans):
        frame = np.stack([np.cross(s["up"], s["facing"]), s["up"], s["facing"]])
        joints = s["joints"] * UNIT_SCALE[str(s["units"])] @ frame.T  # upright, facing +Z
        up, facing = skeleton_frame(joints)
        m_up, m_facing = skeleton_frame((joints * flip)[list(MIRROR)])
        assert np.allclose(m_up, up * flip, atol=1e-5) and np.allclose(m_facing, facing * flip, atol=1e-5)
        tilt = Rotation.from_rotvec(np.radians(8.0) * np.array([[1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 1.0]])[i]
                                    / np.linalg.norm([[1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 1.0]][i])).as_matrix()
        up, _ = skeleton_frame(joints @ tilt.T)
        errors.append(angle_deg(up, tilt[:, 1]))
    assert np.median(errors) < 5, errors


def test_skeleton_frame_turns_a_twisted_facing_but_not_a_large_tilt(fixed_scans, monkeypatch):
    """The skeleton frame reads a facing 30 degrees off, and the pipeline lets it turn
    the facing that far (a body twisted at the waist leaves the networks so far off)
    but not tilt up by as much."""
    from scipy.spatial.transform import Rotation

    from scanrig import frames, pipeline
    from scanrig.metrics import angle_deg
    from scanrig.orient import CanonicalFrame
    from scanrig.units import UNIT_SCALE

    start = CanonicalFrame(np.eye(3), np.zeros(3))
    yaw = Rotation.from_rotvec(np.radians(30.0) * np.array([0.0, 1.0, 0.0])).as_matrix()
    for s in fixed_scans:
        frame = np.stack([np.cross(s["up"], s["facing"]), s["up"], s["facing"]])
        joints = s["joints"] * UNIT_SCALE[str(s["units"])] @ frame.T  # upright, facing +Z
        turned, _ = pipeline._skeleton_frame(start, joints @ yaw.T, given_up=False)
        assert angle_deg(turned.rotation[2], yaw[:, 2]) < 15
    # the limits alone, with the model's answer given
    tilt = Rotation.from_rotvec(np.radians(30.0) * np.array([1.0, 0.0, 0.0])).as_matrix()
    monkeypatch.setattr(frames, "skeleton_frame", lambda joints: (tilt[:, 1], tilt[:, 2]))
    assert pipeline._skeleton_frame(start, joints, given_up=False)[0] is start
    monkeypatch.setattr(frames, "skeleton_frame", lambda joints: (yaw[:, 1], yaw[:, 2]))
    assert angle_deg(pipeline._skeleton_frame(start, joints, given_up=False)[0].rotation[2], yaw[:, 2]) < 1e-6


def test_skeleton_frame_reads_a_skeleton_with_a_joint_missing(body, monkeypatch):
    """A joint placed from its neighbours (no sphere had its label) does not keep the
    skeleton frame from turning the rig's frame."""
    import scanrig
    from scanrig import frames, pipeline
    from scanrig.confidence import FEATURES
    from scanrig.joints import MISSING_CONFIDENCE
    from scanrig.skeleton import JOINT_INDEX

    extract = frames.extract_joints

    def hand_missing(*args, **kwargs):
        joints, confidence = extract(*args, **kwargs)
        confidence = confidence.copy()
        confidence[JOINT_INDEX["l_hand"]] = MISSING_CONFIDENCE
        return joints, confidence

    read = []
    skeleton_frame = pipeline._skeleton_frame
    monkeypatch.setattr(frames, "extract_joints", hand_missing)
    monkeypatch.setattr(pipeline, "_skeleton_frame", lambda *a, **k: read.append(1) or skeleton_frame(*a, **k))
    rig = scanrig.rig(body, skin=False)
    assert read and rig.evidence[JOINT_INDEX["l_hand"], FEATURES.index("attention")] == MISSING_CONFIDENCE


def test_the_soles_give_the_up_of_a_body_standing_on_them(body):
    """A body standing on both feet gets the up of the floor under them, within half a
    degree, whatever its turn; leaning off its feet, or with a foot lifted, none."""
    import scanrig
    from scanrig.geometry import volume_centroid
    from scanrig.orient import soles_up
    from scanrig.skeleton import JOINT_INDEX

    rotation = random_rotation(11)
    rig = scanrig.rig((np.asarray(body.vertices) @ rotation.T, np.asarray(body.faces)), skin=False, units="m")
    assert rig.up_from == "soles"
    assert np.degrees(np.arccos(np.clip(rig.up @ rotation[:, 1], -1, 1))) < 0.5

    points = rig.frame.to_canonical(np.asarray(body.vertices) @ rotation.T)
    joints = rig.frame.to_canonical(rig.joints)
    centroid = volume_centroid(rig.centers, rig.radii)
    assert np.allclose(soles_up(points, joints, centroid), rig.frame.rotation @ rotation[:, 1], atol=1e-3)
    assert soles_up(points, joints, centroid + [0.0, 0.0, 0.4]) is None  # its weight in front of its toes
    foot = np.linalg.norm(points - joints[JOINT_INDEX["l_ankle"]], axis=1) < 0.2
    lifted = points + np.where(foot[:, None], [0.0, 0.05, 0.0], 0.0)
    assert soles_up(lifted, joints, centroid) is None
