import numpy as np
import pytest

from scanrig.metrics import angle_deg, body_height, cd_j2j, hungarian_iou, joint_errors, pck, precision_recall
from scanrig.skeleton import JOINT_INDEX, MIRROR, N_JOINTS


@pytest.fixture
def skeleton():
    """21 joints on a 10 cm grid: every pair at least 10 cm apart."""
    i = np.arange(N_JOINTS)
    return np.stack([(i % 3) * 0.1, (i // 3) * 0.1, np.zeros(N_JOINTS)], axis=1)


def test_perfect_prediction(skeleton):
    assert cd_j2j(skeleton, skeleton, 1.7) == 0
    assert precision_recall(skeleton, skeleton) == (1.0, 1.0)
    assert hungarian_iou(skeleton, skeleton) == 1.0
    assert pck(skeleton, skeleton) == 1.0


def test_shifted_prediction(skeleton):
    shifted = skeleton + [0.03, 0.0, 0.04]  # 5 cm off, every joint
    assert cd_j2j(shifted, skeleton, 2.0) == pytest.approx(100 * 0.05 / 2.0)
    assert pck(shifted, skeleton) == 1.0        # 5 cm counts as within 5 cm
    far = skeleton + [0.0, 0.0, 0.06]
    assert cd_j2j(far, skeleton, 1.0) == pytest.approx(6.0)
    assert pck(far, skeleton) == 0.0
    assert precision_recall(far, skeleton) == (0.0, 0.0)
    assert np.allclose(joint_errors(far, skeleton), 0.06)


def test_left_right_swap_fools_set_metrics_not_pck(skeleton):
    swapped = skeleton[list(MIRROR)]
    assert cd_j2j(swapped, skeleton, 1.7) == 0     # the same set of points
    assert hungarian_iou(swapped, skeleton) == 1.0
    assert pck(swapped, skeleton) == pytest.approx(5 / 21)  # only the midline joints


def test_missing_joint(skeleton):
    pred = skeleton.copy()
    pred[JOINT_INDEX["l_hand"]] = np.nan
    precision, recall = precision_recall(pred, skeleton)
    assert precision == 1.0 and recall == pytest.approx(20 / 21)
    assert hungarian_iou(pred, skeleton) == pytest.approx(20 / 21)
    assert pck(pred, skeleton) == pytest.approx(20 / 21)
    assert joint_errors(pred, skeleton)[JOINT_INDEX["l_hand"]] == np.inf
    # the true hand's nearest prediction is its 10 cm neighbour: (0 + 0.1 / 21) / 2
    assert cd_j2j(pred, skeleton, 1.0) == pytest.approx(100 * 0.5 * 0.1 / 21)


def test_angles_and_height():
    assert angle_deg([0, 1, 0], [0, 1, 0]) == 0
    assert angle_deg([0, 1, 0], [1, 0, 0]) == pytest.approx(90)
    assert angle_deg([0, 0, 1], [0, 0, -2]) == pytest.approx(180)
    points = np.array([[0, 0, 0], [0, 1.8, 0.3], [0.5, 0.9, 0]])
    assert body_height(points, [0, 1, 0]) == pytest.approx(1.8)
    with pytest.raises(ValueError):
        cd_j2j(points, points, 0.0)
