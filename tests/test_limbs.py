"""End joints at the far ends of their limbs (limbs.py): a hand folded onto the belly
goes back to the end of its arm, and the refinement takes it to the wrist; a right
skeleton is left alone."""
import numpy as np
import pytest

import scanrig
from scanrig.limbs import limb_ends, sphere_graph
from scanrig.skeleton import JOINT_INDEX


@pytest.fixture(scope="module")
def rigged(body):
    rig = scanrig.rig(body, skin=False)
    return rig, rig.frame.to_canonical(rig.joints)


def test_the_body_is_one_piece_inside(rigged):
    from scipy.sparse.csgraph import connected_components

    rig, _ = rigged
    _, piece = connected_components(sphere_graph(rig.centers, rig.radii), directed=False)
    assert np.bincount(piece).max() > 0.97 * len(rig.centers)


def test_a_right_skeleton_is_left_alone(rigged):
    rig, joints = rigged
    ended, moved = limb_ends(rig.centers, rig.radii, joints)
    assert not moved.any() and np.array_equal(ended, joints)


@pytest.mark.parametrize("side", ["l", "r"])
def test_a_hand_on_the_belly_goes_back_to_the_end_of_its_arm(rigged, side):
    rig, joints = rigged
    j = JOINT_INDEX
    hand = j[f"{side}_hand"]
    folded = joints.copy()
    # folded back from the elbow onto the belly, where a wrong segmentation puts it
    folded[hand] = (joints[j["spine"]] + joints[j["hips"]]) / 2 + [0.0, 0.0, 0.08]
    ended, moved = limb_ends(rig.centers, rig.radii, folded)
    assert moved.tolist() == [k == hand for k in range(21)]
    # the arm's far end: past the wrist, at most a hand's length beyond it
    assert np.linalg.norm(ended[hand] - joints[hand]) < 0.2
    beyond = (ended[hand] - joints[j[f"{side}_elbow"]]) @ (joints[hand] - joints[j[f"{side}_elbow"]])
    assert beyond > 0


def test_a_hand_on_a_piece_of_its_own_goes_back_too(rigged):
    """The cloud in pieces where the hand was put (the spheres there joined to nothing
    else, as at a layered sleeve): the shoulder does not reach it at all, which says
    as much as a way that misses the elbow."""
    rig, joints = rigged
    j = JOINT_INDEX
    folded = joints.copy()
    folded[j["l_hand"]] = (joints[j["spine"]] + joints[j["hips"]]) / 2 + [0.0, 0.0, 0.08]
    graph = sphere_graph(rig.centers, rig.radii).tolil()
    island = np.flatnonzero(np.linalg.norm(rig.centers - folded[j["l_hand"]], axis=1) < 0.08)
    for i in island:
        graph.rows[i], graph.data[i] = [], []
    graph = graph.tocsr()
    graph = graph.minimum(graph.T)  # cut both ways
    ended, moved = limb_ends(rig.centers, rig.radii, folded, graph)
    assert moved.tolist() == [k == j["l_hand"] for k in range(21)]
    assert np.linalg.norm(ended[j["l_hand"]] - joints[j["l_hand"]]) < 0.2


def test_the_refinement_takes_the_moved_hand_to_the_wrist(body):
    from conftest import segmented_upright
    from scanrig.refine import refine_joints

    centers, radii, parts, _, _, right = segmented_upright(body)
    j = JOINT_INDEX
    folded = right.copy()
    folded[j["l_hand"]] = (right[j["spine"]] + right[j["hips"]]) / 2 + [0.0, 0.0, 0.08]
    ended, moved = limb_ends(centers, radii, folded)
    assert moved[j["l_hand"]]
    again = refine_joints(centers, radii, parts, ended)
    assert np.linalg.norm(again[j["l_hand"]] - right[j["l_hand"]]) < 0.05
