"""The joint extractor on synthetic labelled clouds."""
import numpy as np

from scanrig.joints import JointOptions, extract_joints
from scanrig.skeleton import JOINT_INDEX, N_JOINTS


def _labelled_cloud(seed=0, per_joint=30):
    """Points scattered 2 cm around 21 joints on a line, labelled by their joint,
    attention 0.9, radii 1 cm."""
    rng = np.random.default_rng(seed)
    truth = np.column_stack([np.zeros(N_JOINTS), np.linspace(0, 1.7, N_JOINTS), np.zeros(N_JOINTS)])
    labels = np.repeat(np.arange(N_JOINTS), per_joint)
    points = truth[labels] + rng.normal(0, 0.02, (len(labels), 3))
    return truth, points, np.full(len(labels), 0.01), labels, np.full(len(labels), 0.9)


def test_centroids_of_clean_clusters():
    truth, points, radii, labels, attention = _labelled_cloud()
    joints, confidence = extract_joints(points, radii, labels, attention)
    assert np.linalg.norm(joints - truth, axis=1).max() < 0.02
    assert (confidence > 0.5).all()


def test_dbscan_drops_an_outlier_and_the_switch_keeps_it():
    truth, points, radii, labels, attention = _labelled_cloud()
    head = JOINT_INDEX["head"]
    points = np.vstack([points, truth[head] + [0.5, 0, 0]])  # a stray "head" point, 50 cm off
    radii, labels = np.append(radii, 0.05), np.append(labels, head)
    attention = np.append(attention, 0.9)
    joints, _ = extract_joints(points, radii, labels, attention)
    assert np.linalg.norm(joints[head] - truth[head]) < 0.015
    kept, _ = extract_joints(points, radii, labels, attention, options=JointOptions(use_dbscan=False))
    assert np.linalg.norm(kept[head] - truth[head]) > 0.05


def test_weights_are_honoured():
    # two points of one label: |SDF| x attention decides where the centroid falls
    truth, points, radii, labels, attention = _labelled_cloud()
    k = JOINT_INDEX["chest"]
    mine = np.flatnonzero(labels == k)
    points[mine] = truth[k]
    points[mine[:5]] = truth[k] + [0.02, 0, 0]
    radii[mine[:5]] = 0.1                      # 10x the |SDF| of the others
    joints, _ = extract_joints(points, radii, labels, attention)
    share = 5 * 0.1 / (5 * 0.1 + (len(mine) - 5) * 0.01)
    assert np.isclose(joints[k, 0], 0.02 * share, atol=1e-9)
    flat, _ = extract_joints(points, radii, labels, attention, options=JointOptions(use_sdf=False))
    assert np.isclose(flat[k, 0], 0.02 * 5 / len(mine), atol=1e-9)


def test_low_attention_falls_back_to_the_best_points():
    truth, points, radii, labels, attention = _labelled_cloud()
    attention[:] = 0.3  # nobody passes 0.6
    joints, confidence = extract_joints(points, radii, labels, attention)
    assert np.isfinite(joints).all()
    assert np.linalg.norm(joints - truth, axis=1).max() < 0.06


def test_votes_are_used_when_given():
    truth, points, radii, labels, attention = _labelled_cloud()
    votes = truth[labels] + 0.001  # every point votes (almost) exactly
    joints, _ = extract_joints(points + 0.03, radii, labels, attention, votes)
    assert np.linalg.norm(joints - truth, axis=1).max() < 0.002
    paper, _ = extract_joints(points + 0.03, radii, labels, attention, votes,
                              JointOptions(use_votes=False))
    assert np.linalg.norm(paper - truth, axis=1).min() > 0.02


def test_missing_labels_are_filled_with_low_confidence():
    truth, points, radii, labels, attention = _labelled_cloud()
    gone = [JOINT_INDEX["l_elbow"], JOINT_INDEX["r_toe"], JOINT_INDEX["l_hand"]]
    keep = ~np.isin(labels, gone)
    joints, confidence = extract_joints(points[keep], radii[keep], labels[keep], attention[keep])
    assert np.isfinite(joints).all() and joints.shape == (21, 3)
    assert (confidence[gone] < 0.1).all() and (np.delete(confidence, gone) > 0.5).all()
    # a joint whose parent and child were found lies between them
    elbow, shoulder, hand = JOINT_INDEX["l_elbow"], JOINT_INDEX["l_shoulder"], JOINT_INDEX["l_hand"]
    keep = labels != elbow
    joints, _ = extract_joints(points[keep], radii[keep], labels[keep], attention[keep])
    assert np.linalg.norm(joints[elbow] - (truth[shoulder] + truth[hand]) / 2) < 0.02


def test_a_missing_toe_is_placed_off_its_own_ankle_as_the_other_foot_is():
    """In a stride the feet are far apart: a missing right toe goes where the left foot
    (mirrored) says it is from the right ankle, not onto the other foot."""
    truth, points, radii, labels, attention = _labelled_cloud()
    j = JOINT_INDEX
    truth[[j["l_ankle"], j["l_toe"]]] = [[0.1, 0.1, -0.3], [0.1, 0.05, -0.17]]  # left foot back
    truth[[j["r_ankle"], j["r_toe"]]] = [[-0.1, 0.1, 0.3], [-0.1, 0.05, 0.43]]  # right foot forward
    points = truth[labels] + np.random.default_rng(1).normal(0, 0.02, (len(labels), 3))
    keep = labels != j["r_toe"]
    joints, confidence = extract_joints(points[keep], radii[keep], labels[keep], attention[keep])
    assert confidence[j["r_toe"]] < 0.1
    assert np.linalg.norm(joints[j["r_toe"]] - truth[j["r_toe"]]) < 0.03


def test_a_hand_goes_to_the_cluster_its_bone_reaches_through_the_body():
    """A hand's label in two clusters: most of its weight on the belly, 30 cm in front
    of the elbow through the air, and less at the end of the forearm. The hand goes to
    the forearm's end; weighed alone (bone_inside off), to the belly."""
    truth, points, radii, labels, attention = _labelled_cloud()
    hand, elbow = JOINT_INDEX["l_hand"], JOINT_INDEX["l_elbow"]
    keep = labels != hand
    points, radii, labels, attention = points[keep], radii[keep], labels[keep], attention[keep]
    at_hand = truth[elbow] + [0.25, 0, 0]
    belly = truth[elbow] + [0, 0, 0.3]
    rng = np.random.default_rng(2)
    forearm = truth[elbow] + np.linspace(0, 1, 26)[:, None] * (at_hand - truth[elbow])
    added = [(forearm, 0.02, 0.1),                                   # the forearm's inside, unscored
             (at_hand + rng.normal(0, 0.005, (10, 3)), 0.01, 0.9),  # the hand
             (belly + rng.normal(0, 0.005, (40, 3)), 0.01, 0.9)]    # the belly, four times its weight
    for where, radius, score in added:
        points = np.vstack([points, where])
        radii = np.append(radii, np.full(len(where), radius))
        labels = np.append(labels, np.full(len(where), hand))
        attention = np.append(attention, np.full(len(where), score))
    joints, _ = extract_joints(points, radii, labels, attention)
    assert np.linalg.norm(joints[hand] - at_hand) < 0.02
    weighed, _ = extract_joints(points, radii, labels, attention, options=JointOptions(bone_inside=False))
    assert np.linalg.norm(weighed[hand] - belly) < 0.02


def test_dbscan_matches_scikit_learn_with_one_sample():
    pytest = __import__("pytest")
    cluster = pytest.importorskip("sklearn.cluster")
    from scanrig.joints import dbscan

    points = np.random.default_rng(1).uniform(0, 1, (300, 3))
    ours = dbscan(points, 0.08)
    theirs = cluster.DBSCAN(eps=0.08, min_samples=1).fit_predict(points)
    # the same partition, up to the cluster numbering
    assert len(set(zip(ours, theirs))) == len(set(ours)) == len(set(theirs))
