"""The joint refinement network: its input, its mirror symmetry, and that it helps."""
import numpy as np
import pytest

from scanrig.geometry import volume_centroid
from scanrig.interior import interior_cloud
from scanrig.io import load_scan
from scanrig.orient import CanonicalFrame
from scanrig.pipeline import RigOptions, _segment_and_extract, _Clock
from scanrig.refine import NEIGHBOURS, POINT_FEATURES, mirrored, refine_inputs, shipped_model
from scanrig.skeleton import JOINT_INDEX, MIRROR, N_JOINTS


@pytest.fixture(scope="module")
def segmented(body):
    """The test body, upright and facing +Z: its canonical cloud, segmentation, joints."""
    scan = load_scan(body)
    cloud = interior_cloud(scan)
    frame = CanonicalFrame.from_orientation([0, 1, 0], [0, 0, 1], volume_centroid(cloud.centers, cloud.radii))
    frame, joints, _, parts = _segment_and_extract(cloud, frame, RigOptions(refine_facing=False), _Clock())
    return frame.to_canonical(cloud.centers), cloud.radii, parts, joints


@pytest.fixture(scope="module")
def rigged_joints(body):
    """The test body's rigged joints in the rig's canonical frame (a fresh copy each time)."""
    import scanrig

    rig = scanrig.rig(body, skin=False)
    joints = rig.frame.to_canonical(rig.joints)
    return lambda: joints.copy()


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


@pytest.mark.parametrize("facing", [1.0, -1.0])
def test_the_turn_round_check_keeps_the_front(body, monkeypatch, facing):
    """The orientation stage answers 'facing +Z' (right) or '-Z' (seen from behind)
    for a body facing +Z: the check keeps the right frame and turns the wrong one
    round. (This clean body's joints are only 0.005 more confident in the right frame,
    below the margin the rule needs on scans, so the margin is 0 here.)"""
    import scanrig
    from scanrig import pipeline
    from scanrig.metrics import angle_deg
    from scanrig.orient import Orientation

    monkeypatch.setattr(pipeline, "TURN_MIN_GAIN", 0.0)
    monkeypatch.setattr(pipeline, "estimate_orientation",
                        lambda cloud, up=None: Orientation(np.array([0.0, 1, 0]), np.array([0.0, 0, facing])))
    checked = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False)
    assert angle_deg(checked.facing, [0, 0, 1]) < 1
    assert checked.joints[JOINT_INDEX["l_shoulder"], 0] > 0  # the body's left is +X
    unchecked = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False, turn_round_check=False)
    assert angle_deg(unchecked.facing, [0, 0, facing]) < 1


def test_toes_tell_a_body_seen_from_behind(rigged_joints):
    """The test body facing +Z has its toes in front ("front"); turned half round about
    up they point back; a kneeling body's toes, behind but well below the ankles,
    say nothing."""
    from scanrig import pipeline

    joints = rigged_joints()
    assert pipeline.toes_point(joints) == "front"
    turned = joints * [-1, 1, -1]
    assert pipeline.toes_point(turned) == "back"
    kneeling = turned.copy()
    for side in "lr":
        kneeling[JOINT_INDEX[f"{side}_toe"], 1] = kneeling[JOINT_INDEX[f"{side}_ankle"], 1] - 0.12
    assert pipeline.toes_point(kneeling) is None


def test_knees_tell_a_body_seen_from_behind(rigged_joints):
    """The test body's knees bent (each ankle moved 10 cm back, -Z) bend "back"; the
    skeleton turned half round about up bends them "front"; one knee bent and one
    straight says nothing."""
    from scanrig import pipeline

    bent = rigged_joints()
    for side in "lr":
        bent[JOINT_INDEX[f"{side}_ankle"], 2] -= 0.10
    assert pipeline.knees_bend(bent) == "back"
    assert pipeline.knees_bend(bent * [-1, 1, -1]) == "front"
    one = bent.copy()
    one[JOINT_INDEX["l_ankle"]] = one[JOINT_INDEX["l_knee"]] + (one[JOINT_INDEX["l_knee"]] - one[JOINT_INDEX["l_hip"]])
    assert pipeline.knees_bend(one) is None


def test_the_legs_check_turns_round_only_where_the_legs_agree(rigged_joints, monkeypatch):
    """Knees bending forwards send the skeleton to be segmented turned half round; that
    frame is taken when its knees bend backwards, and not when its legs are straight."""
    from scanrig import pipeline

    straight = rigged_joints()
    for side in "lr":  # legs straight, toes level with the ankles (the toes test says nothing)
        hip, knee, ankle, toe = (JOINT_INDEX[f"{side}_{name}"] for name in ("hip", "knee", "ankle", "toe"))
        straight[ankle] = straight[knee] + (straight[knee] - straight[hip])
        straight[toe] = straight[ankle] + [0.0, -0.05, 0.0]
    joints = straight.copy()
    for side in "lr":
        joints[JOINT_INDEX[f"{side}_ankle"], 2] -= 0.10
        joints[JOINT_INDEX[f"{side}_toe"], 2] -= 0.10
    behind = pipeline.Reading("frame", None, None, None, joints * [-1, 1, -1])
    ahead = pipeline.Reading("turned", None, None, None, joints)
    straight = pipeline.Reading("straight", None, None, None, straight)
    for turned, expected in ((ahead, "turned"), (straight, "frame")):
        monkeypatch.setattr(pipeline, "_segment_turned_round", lambda *args, turned=turned: turned)
        assert pipeline._legs_check(None, None, None, behind).frame == expected
    assert pipeline._legs_check(None, None, None, ahead).frame == "turned"  # nothing to check


def test_the_legs_check_turns_round_a_skeleton_whose_legs_say_nothing(rigged_joints, monkeypatch):
    """Legs that say nothing (straight, toes level: legs_facing 0) send the skeleton to
    be segmented turned half round; that frame is taken when both its toes point
    forwards and its knees bend backwards there (+2), not on one test alone (+1)."""
    from scanrig import pipeline

    level = rigged_joints()
    for side in "lr":
        hip, knee, ankle, toe = (JOINT_INDEX[f"{side}_{name}"] for name in ("hip", "knee", "ankle", "toe"))
        level[ankle] = level[knee] + (level[knee] - level[hip])
        level[toe] = level[ankle] + [0.0, -0.05, 0.0]
    both = rigged_joints()  # toes forwards
    for side in "lr":
        both[JOINT_INDEX[f"{side}_ankle"], 2] -= 0.10  # knees bent backwards
    toes_only = rigged_joints()
    for side in "lr":  # straight legs, toes forwards
        hip, knee, ankle = (JOINT_INDEX[f"{side}_{name}"] for name in ("hip", "knee", "ankle"))
        toes_only[ankle] = toes_only[knee] + (toes_only[knee] - toes_only[hip])
        toes_only[JOINT_INDEX[f"{side}_toe"]] = toes_only[ankle] + [0.0, -0.05, 0.10]
    assert [pipeline.legs_facing(j) for j in (level, both, toes_only)] == [0, 2, 1]
    found = pipeline.Reading("frame", None, None, None, level)
    for turned, expected in ((pipeline.Reading("turned", None, None, None, both), "turned"),
                             (pipeline.Reading("turned", None, None, None, toes_only), "frame")):
        monkeypatch.setattr(pipeline, "_segment_turned_round", lambda *args, turned=turned: turned)
        assert pipeline._legs_check(None, None, None, found).frame == expected


@pytest.mark.parametrize("facing", [1.0, -1.0])
def test_the_upside_down_check_turns_the_body_back_up(body, monkeypatch, facing):
    """The orientation stage answers 'up -Y' for a body standing up +Y and facing +Z,
    either facing right (turned about the facing axis: its left becomes its right)
    or facing back (turned about left): the check finds its lopsided skeleton and
    puts it back on its feet; a body oriented right is left alone."""
    import scanrig
    from scanrig import pipeline
    from scanrig.confidence import FEATURES
    from scanrig.metrics import angle_deg
    from scanrig.orient import Orientation
    from scanrig.skeleton import limb_asymmetry

    def answer(sign):
        monkeypatch.setattr(pipeline, "estimate_orientation",
                            lambda cloud, up=None: Orientation(np.array([0.0, sign, 0]), np.array([0.0, 0, facing])))

    answer(-1.0)
    unchecked = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False, turn_round_check=False,
                            upside_down_check=False)
    assert limb_asymmetry(unchecked.joints) > pipeline.UPSIDE_DOWN_ASYMMETRY or \
        np.mean(unchecked.evidence[:, FEATURES.index("attention")]) < pipeline.UPSIDE_DOWN_CONFIDENCE
    checked = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False, turn_round_check=False)
    assert angle_deg(checked.up, [0, 1, 0]) < 15 and angle_deg(checked.facing, [0, 0, 1]) < 30
    assert checked.joints[JOINT_INDEX["l_shoulder"], 0] > 0  # the body's left is +X
    answer(1.0)
    if facing > 0:
        right = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False, turn_round_check=False)
        assert angle_deg(right.up, [0, 1, 0]) < 1 and limb_asymmetry(right.joints) < pipeline.UPSIDE_DOWN_ASYMMETRY


def test_the_lopsided_check_tilts_a_frame_that_is_off_back(body, monkeypatch):
    """The orientation stage answers an up 30 degrees off about the facing axis: the
    cloud segmented there gives a lopsided skeleton, and the check takes the frame
    tilted 20 degrees back, where the limbs match again. With the up given it may
    only turn about it, so the tilt stays."""
    import scanrig
    from scanrig import pipeline
    from scanrig.metrics import angle_deg
    from scanrig.orient import Orientation
    from scanrig.skeleton import limb_asymmetry

    off = np.radians(30)
    wrong_up = np.array([np.sin(off), np.cos(off), 0.0])
    monkeypatch.setattr(pipeline, "estimate_orientation", lambda cloud, up=None: Orientation(
        wrong_up, np.array([0.0, 0, 1])))
    options = dict(skin=False, refine_facing=False, skeleton_frame=False, turn_round_check=False,
                   upside_down_check=False, limb_ends=False)  # the lopsided check alone
    unchecked = scanrig.rig(body, lopsided_check=False, **options)
    assert limb_asymmetry(unchecked.joints) > pipeline.LOPSIDED_ASYMMETRY
    checked = scanrig.rig(body, **options)
    assert angle_deg(checked.up, [0, 1, 0]) < 12 and angle_deg(checked.facing, [0, 0, 1]) < 5
    assert limb_asymmetry(checked.joints) < pipeline.SYMMETRIC
    given = scanrig.rig(body, up=wrong_up, **options)
    assert angle_deg(given.up, wrong_up) < 1e-6
