"""The joints' confidence (confidence.py): the evidence it reads, the calibration's fit,
its file, and the shipped model in the rig."""
import json

import numpy as np
import pytest

import scanrig
from scanrig.confidence import (FEATURES, Calibration, calibration_error, evidence, fit_calibration,
                                shipped_calibration)
from scanrig.skeleton import JOINT_INDEX, N_JOINTS


def planted(seed, n=3000):
    """Evidence of n scans whose joints are near with a known logistic probability."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, N_JOINTS, len(FEATURES)))
    x[..., 7] = rng.normal(-3.0, 0.2, size=(n, N_JOINTS))  # log bone lengths
    truth = 1.0 / (1.0 + np.exp(-(0.5 + 2.0 * x[..., 0] - 1.5 * x[..., 4])))
    return x, rng.random(truth.shape) < truth, truth


def test_the_fit_recovers_a_planted_probability():
    x, near, _ = planted(0)
    calibration = fit_calibration(x, near)
    held_x, held_near, truth = planted(1, n=1000)
    p = calibration.probability(held_x)
    assert np.abs(p - truth).mean() < 0.03
    assert calibration_error(p, held_near) < 0.02
    # the attention and the refinement's move carry it; the others hardly
    slopes = calibration.slopes.mean(axis=0)
    assert slopes[0] > 1.5 and slopes[4] < -1.0
    assert np.abs(np.delete(slopes, [0, 4])).max() < 0.2


def test_a_calibration_file_round_trips_and_a_wrong_one_is_refused(tmp_path):
    x, near, _ = planted(2, n=300)
    calibration = fit_calibration(x, near, meta={"seed": 2})
    again = Calibration.from_json(json.loads(json.dumps(calibration.to_json())))
    assert np.allclose(again.probability(x), calibration.probability(x), atol=1e-4)
    assert again.meta == {"seed": 2}
    with pytest.raises(ValueError, match="scanrig.confidence/1"):
        Calibration.from_json({**calibration.to_json(), "features": ["attention"]})


def test_the_calibration_error_of_a_perfect_and_a_wrong_forecast():
    near = np.array([True] * 80 + [False] * 20)
    assert calibration_error(np.full(100, 0.8), near) == pytest.approx(0.0)
    assert calibration_error(np.full(100, 0.3), near) == pytest.approx(0.5)


@pytest.fixture(scope="module")
def rigged(body):
    return scanrig.rig(body, skin=False)


def test_the_rig_reports_the_shipped_calibrations_probability(rigged):
    assert rigged.evidence.shape == (N_JOINTS, len(FEATURES)) and np.isfinite(rigged.evidence).all()
    assert np.allclose(rigged.confidence, shipped_calibration().probability(rigged.evidence))
    assert ((rigged.confidence > 0) & (rigged.confidence < 1)).all()


def test_a_hand_folded_onto_the_belly_reads_as_unsure(body):
    """The evidence of a hand moved from the end of its arm onto the belly (where a
    wrong segmentation puts it): its bone runs outside the body, away from its points'
    votes and longer than its mirror's, and its confidence falls well below the right
    hand's. (The fitting scans hold few such hands, since limbs.limb_ends now moves
    them back, so the fall is learnt from the other joints: 0.99 to 0.24 as shipped.)"""
    from conftest import segmented_upright

    centers, radii, parts, joints, attention, refined = segmented_upright(body)
    j = JOINT_INDEX
    folded = refined.copy()
    folded[j["l_hand"]] = (refined[j["spine"]] + refined[j["hips"]]) / 2 + [0.0, 0.0, 0.08]
    right = evidence(centers, radii, parts, joints, attention, refined)
    wrong = evidence(centers, radii, parts, joints, attention, folded)
    hand, outside, moved = j["l_hand"], FEATURES.index("bone_outside"), FEATURES.index("refine_move")
    assert wrong[hand, outside] > right[hand, outside] + 0.3 and wrong[hand, moved] > right[hand, moved] + 4
    p_right, p_wrong = shipped_calibration().probability(right), shipped_calibration().probability(wrong)
    assert p_right[hand] > 0.9 and p_wrong[hand] < p_right[hand] - 0.2
    # the others barely change (the right hand is no longer its mirror's length)
    assert np.abs(np.delete(p_wrong - p_right, [hand, j["r_hand"]])).max() < 0.05


def test_a_joint_placed_from_its_neighbours_reads_as_a_guess(rigged):
    """A joint no sphere was labelled with (joints.extract_joints places it from its
    neighbours): no points, no votes, the attention's MISSING_CONFIDENCE."""
    from scanrig.joints import MISSING_CONFIDENCE

    guessed = rigged.evidence.copy()
    for hand in (JOINT_INDEX["l_hand"], JOINT_INDEX["r_knee"]):
        guessed[hand, [FEATURES.index(f) for f in ("attention", "points", "certainty", "votes_near")]] = (
            MISSING_CONFIDENCE, 0.0, 0.0, 0.0)
        guessed[hand, FEATURES.index("vote_spread")] = 2.0
    p = shipped_calibration().probability(guessed)
    assert p[JOINT_INDEX["l_hand"]] < 0.5 and p[JOINT_INDEX["r_knee"]] < 0.5


def test_train_confidence_fits_on_rigged_meshes(tmp_path, body, capsys):
    """`scanrig train confidence` on a folder shaped like realval: two subjects, four
    turns each, whose truth puts the knees 8 cm from scanrig's: the knees come out the
    least likely, by far, the hip joints (whose bones end at the knees) next (8 scans
    move the joints' shared prior only so much; with 4, the knees' and hips'
    probabilities moved by up to 0.08 between two versions of the pipeline whose joints
    differ by millimetres)."""
    from conftest import write_rigged_subjects
    from scanrig.cli import main

    found = scanrig.rig(body, skin=False)
    truth = found.joints.copy()
    knees = [JOINT_INDEX["l_knee"], JOINT_INDEX["r_knee"]]
    truth[knees] += 0.08 * found.facing
    write_rigged_subjects(tmp_path / "data", body, truth)
    out = tmp_path / "fit" / "confidence.json"
    out.parent.mkdir()
    assert main(["train", "confidence", "--data", str(tmp_path / "data"), "--turns", "4", "--out", str(out),
                 "--quiet"]) == 0
    assert "8 scans" in capsys.readouterr().out
    calibration = Calibration.from_json(json.loads(out.read_text()))
    assert calibration.meta["scans"] == [8]
    p = calibration.probability(found.evidence)
    assert p[knees].max() < 0.6 and np.delete(p, knees).min() > p[knees].max() + 0.25


def test_train_confidence_fits_on_the_meshes_posed_too(tmp_path, body, capsys):
    """--posed-turns: each mesh of a folder shaped like realval rigged in the data
    engine's poses as well, a set of its own in the fit and in the report."""
    from conftest import write_rigged_subjects
    from scanrig.cli import main

    write_rigged_subjects(tmp_path / "data", body, scanrig.rig(body, skin=False).joints)
    out = tmp_path / "fit" / "confidence.json"
    out.parent.mkdir()
    assert main(["train", "confidence", "--data", str(tmp_path / "data"), "--turns", "1", "--posed-turns", "1",
                 "--out", str(out), "--quiet"]) == 0
    report = capsys.readouterr().out
    assert "data: 2 scans" in report and "data (posed): 2 scans" in report
    meta = Calibration.from_json(json.loads(out.read_text())).meta
    assert meta["scans"] == [2, 2] and meta["posed_turns"] == 1
    assert len(list((tmp_path / "fit" / "confidence.json.cases" / "data-posed").glob("*.npz"))) == 2
    assert main(["train", "confidence", "--data", str(tmp_path / "data"), "--posed-turns", "1", "--posed-kinds",
                 "mesh,photo", "--out", str(tmp_path / "x.json"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--posed-kinds" in err[0] and not (tmp_path / "x.json").exists()


def test_train_confidence_without_scans_fails_in_one_line(tmp_path, capsys):
    from scanrig.cli import main

    (tmp_path / "empty").mkdir()
    assert main(["train", "confidence", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "x.json"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "empty" in err[0]
    assert not (tmp_path / "x.json").exists()
