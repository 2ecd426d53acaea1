"""The joint refinement network: its input, its mirror symmetry, and that it helps."""
import numpy as np
import pytest

from scanrig.frames import read
from scanrig.geometry import volume_centroid
from scanrig.interior import interior_cloud
from scanrig.io import load_scan
from scanrig.orient import CanonicalFrame
from scanrig.pipeline import RigOptions, _Clock
from scanrig.refine import NEIGHBOURS, POINT_FEATURES, mirrored, refine_inputs, shipped_model
from scanrig.skeleton import JOINT_INDEX, MIRROR, N_JOINTS


@pytest.fixture(scope="module")
def segmented(body):
    """The test body, upright and facing +Z: its canonical cloud, segmentation, joints."""
    scan = load_scan(body)
    cloud = interior_cloud(scan)
    frame = CanonicalFrame.from_orientation([0, 1, 0], [0, 0, 1], volume_centroid(cloud.centers, cloud.radii))
    found = read(cloud, frame, RigOptions(refine_joints=False), _Clock(), refine_facing=False)
    return found.frame.to_canonical(cloud.centers), cloud.radii, found.parts, found.joints


def test_inputs_name_the_joint_the_points_look_at(segmented):
    canonical, radii, parts, joints = segmented
    points, context = refine_inputs(canonical, radii, parts.probabilities, parts.attention, parts.votes, joints)
    assert points.shape == (N_JOINTS, NEIGHBOURS, POINT_FEATURES) and context.shape[0] == N_JOINTS
    elbow, shoulder, hand = JOINT_INDEX["l_elbow"], JOINT_INDEX["l_shoulder"], JOINT_INDEX["l_hand"]
    p = points[elbow, :, -N_JOINTS:]
    assert np.allclose(points[elbow, :, 8], p[:, elbow])      # "is k"
    assert np.allclose(points[elbow, :, 9], p[:, shoulder])   # "is k's parent"
    assert np.allclose(points[elbow, :, 10], p[:, hand])      # "is one of k's children"
    # the nearest sphere to a joint comes first, positions relative to the joint
    assert np.linalg.norm(points[:, 0, :3], axis=1).max() < np.linalg.norm(points[:, -1, :3], axis=1).min() + 1e-6
    assert np.allclose(context[:, :N_JOINTS], np.eye(N_JOINTS))


def test_refinement_is_mirror_symmetric(segmented):
    """The mirror image of a body gets the mirror image of its refined joints."""
    canonical, radii, parts, joints = segmented
    model = shipped_model()
    moved = model.refine(canonical, radii, parts, joints)
    m_canonical, m_probabilities, m_votes, m_joints = mirrored(canonical, parts.probabilities, parts.votes, joints)
    m_parts = type(parts)(m_probabilities.argmax(1), m_probabilities, parts.attention, m_votes)
    m_moved = model.refine(m_canonical, radii, m_parts, m_joints)
    assert np.allclose(m_moved, moved[list(MIRROR)] * [-1, 1, 1], atol=1e-5)
    assert 0 < np.abs(moved - joints).max() < 0.15


def test_refinement_brings_the_joints_nearer_on_fixed_scans(fixed_scans):
    """On three fixed synthetic scans (never trained on) the refined joints are nearer
    the truth on average than the extractor's."""
    import scanrig

    errors = {True: [], False: []}
    for s in fixed_scans:
        for refine in errors:
            rig = scanrig.rig((s["vertices"], s["faces"]), units=str(s["units"]), skin=False, refine_joints=refine)
            errors[refine].append(np.linalg.norm(rig.joints - s["joints"], axis=1) * rig.scan.scale)
    assert np.mean(errors[True]) < np.mean(errors[False])
