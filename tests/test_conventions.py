"""Skeleton conventions: the map follows the bones, scales with the body, is fitted
exactly and symmetrically, round-trips through its file, and reaches rig.json and the
CLI; bad names and files fail in one line."""
import json

import numpy as np
import pytest

import scanrig
from conftest import write_rigged_subjects
from scanrig.cli import main
from scanrig.conventions import DEFAULT, fit, resolve, shipped
from scanrig.io import ScanError
from scanrig.skeleton import JOINT_INDEX, JOINT_NAMES, MIRROR, mirror_joints

# a hand-made A-pose (canonical: x left, y up, z front; metres, hips at the origin)
_A_POSE = {"hips": (0, 0, 0), "spine": (0, 0.12, -0.01), "chest": (0, 0.3, 0), "neck": (0, 0.5, 0),
           "head": (0, 0.62, 0.02)}
for _s, _x in (("l", 1.0), ("r", -1.0)):
    _A_POSE.update({f"{_s}_clavicle": (0.03 * _x, 0.46, 0.02), f"{_s}_shoulder": (0.18 * _x, 0.45, 0),
                    f"{_s}_elbow": (0.33 * _x, 0.22, -0.02), f"{_s}_hand": (0.45 * _x, 0.0, 0.02),
                    f"{_s}_hip": (0.09 * _x, -0.05, 0), f"{_s}_knee": (0.1 * _x, -0.5, 0.01),
                    f"{_s}_ankle": (0.1 * _x, -0.92, -0.03), f"{_s}_toe": (0.11 * _x, -0.98, 0.12)})
SKELETON = np.array([_A_POSE[n] for n in JOINT_NAMES], float)


def _rotation(axis, degrees):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float)).as_matrix()


def _posed(joints, seed):
    """The skeleton with its forearms bent, scaled and turned about its up axis."""
    rng = np.random.default_rng(seed)
    joints = joints.copy()
    for side in "lr":
        elbow, hand = JOINT_INDEX[f"{side}_elbow"], JOINT_INDEX[f"{side}_hand"]
        bend = _rotation((0, 0, 1), rng.uniform(-60, 60))
        joints[hand] = joints[elbow] + (joints[hand] - joints[elbow]) @ bend.T
    return rng.uniform(0.6, 1.4) * joints


def _a_convention(seed=0):
    """A symmetric convention: one asymmetric example's fit (mean with its mirror)."""
    moved = SKELETON + np.random.default_rng(seed).normal(0, 0.03, SKELETON.shape)
    return fit([(SKELETON, moved)], "house")


def test_the_default_convention_moves_nothing():
    convention = resolve(DEFAULT)
    assert convention.is_default and convention.name == "scanrig"
    assert np.array_equal(convention.apply(SKELETON), SKELETON)
    assert DEFAULT in shipped() and resolve(None).is_default


def test_a_fitted_convention_is_recovered_on_posed_and_scaled_bodies():
    convention = _a_convention()
    examples = [(p, convention.apply(p)) for p in (_posed(SKELETON, seed) for seed in range(6))]
    again = fit(examples, "again")
    assert again.examples == 6
    np.testing.assert_allclose(again.offsets, convention.offsets, atol=1e-9)


def test_one_rig_gone_wrong_does_not_pull_the_fit():
    convention = _a_convention(seed=2)
    examples = [(p, convention.apply(p)) for p in (_posed(SKELETON, seed) for seed in range(20))]
    predicted, true = examples[7]
    examples[7] = (predicted[list(MIRROR)], true)  # its left and right joints exchanged
    np.testing.assert_allclose(fit(examples, "again").offsets, convention.offsets, atol=1e-9)
    assert np.abs(fit(examples, "untrimmed", trim=0.0).offsets - convention.offsets).max() > 1e-3


def test_a_fitted_convention_is_left_right_symmetric():
    convention = _a_convention(seed=3)
    posed = _posed(SKELETON, 5)
    np.testing.assert_allclose(mirror_joints(convention.apply(mirror_joints(posed))), convention.apply(posed),
                               atol=1e-12)


def test_the_moves_follow_the_bone_and_the_body_size():
    convention = _a_convention(seed=1)
    moves = convention.apply(SKELETON) - SKELETON
    np.testing.assert_allclose(convention.apply(2.0 * SKELETON) - 2.0 * SKELETON, 2.0 * moves, atol=1e-12)
    # the left forearm bent 70 degrees about the front axis: the hand's move turns with it
    bent = SKELETON.copy()
    elbow, hand = JOINT_INDEX["l_elbow"], JOINT_INDEX["l_hand"]
    turn = _rotation((0, 0, 1), 70)
    bent[hand] = bent[elbow] + (bent[hand] - bent[elbow]) @ turn.T
    np.testing.assert_allclose(convention.apply(bent)[hand] - bent[hand], moves[hand] @ turn.T, atol=1e-12)


def test_a_convention_round_trips_through_its_file(tmp_path):
    convention = _a_convention()
    path = convention.save(tmp_path / "house.json")
    data = json.loads(path.read_text())
    assert data["format"] == "scanrig.skeleton/1" and data["name"] == "house"
    loaded = resolve(str(path))
    assert loaded.name == "house" and loaded.examples == 1
    np.testing.assert_allclose(loaded.offsets, convention.offsets, atol=1e-5)  # written to 5 decimals


@pytest.mark.parametrize("content, words", [
    ("{", "cannot read"),
    ('{"name": "x"}', "not a skeleton convention"),
    ('{"format": "scanrig.skeleton/1", "offsets": {"hips": [0, 0, 0]}}', "each of the 21 joints"),
    ('{"format": "scanrig.skeleton/1", "offsets": {%s}}' % ", ".join(f'"{n}": [0, 0]' for n in JOINT_NAMES),
     "3 finite numbers"),
])
def test_a_bad_convention_file_is_refused(tmp_path, content, words):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ScanError, match=words):
        resolve(str(path))


def test_an_unknown_skeleton_names_the_ones_there_are():
    with pytest.raises(ScanError, match="unknown skeleton 'mixamoo'; use one of scanrig"):
        resolve("mixamoo")


def test_the_shipped_conventions_are_fitted_and_load():
    assert {"biped", "makehuman"} <= set(shipped())
    for name in ("biped", "makehuman"):
        convention = resolve(name)
        assert convention.name == name and convention.examples >= 50 and not convention.is_default
        # a convention is a correction, not a new skeleton: no joint moves a fifth of the body
        assert np.abs(convention.offsets).max() < 0.2


def test_rig_writes_its_convention(body):
    convention = _a_convention()
    plain = scanrig.rig(body, skin=False)
    moved = scanrig.rig(body, skin=False, skeleton=convention)
    assert "skeleton" not in plain.to_json()
    assert moved.to_json()["skeleton"] == "house"
    canonical = plain.frame.to_canonical(plain.joints)
    np.testing.assert_allclose(moved.frame.to_canonical(moved.joints), convention.apply(canonical), atol=1e-9)


def test_the_cli_refuses_an_unknown_skeleton_in_one_line(tmp_path, body, capsys):
    scan = tmp_path / "person.ply"
    body.export(scan)
    assert main(["rig", str(scan), "--skeleton", "nonsense", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("scanrig: error: --skeleton nonsense: unknown skeleton")
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_the_cli_rigs_in_a_shipped_convention(tmp_path, body):
    scan = tmp_path / "person.ply"
    body.export(scan)
    assert main(["rig", str(scan), "--skeleton", "biped", "--format", "json", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "person.rig.json").read_text())["skeleton"] == "biped"


def test_fit_skeleton_learns_a_convention_from_rigged_meshes(tmp_path, body, capsys):
    """Two subjects (the body and a smaller copy) whose rigs put the chest 3 cm up and
    the hands 2 cm forward of scanrig's: the fitted convention moves rigs there."""
    found = scanrig.rig(body, skin=False)
    canonical = found.frame.to_canonical(found.joints)
    moved = canonical.copy()
    moved[JOINT_INDEX["chest"], 1] += 0.03
    moved[[JOINT_INDEX["l_hand"], JOINT_INDEX["r_hand"]], 2] += 0.02
    write_rigged_subjects(tmp_path / "data", body, found.frame.to_input(moved))
    out = tmp_path / "house.json"
    assert main(["fit-skeleton", "--data", str(tmp_path / "data"), "--out", str(out), "--repeats", "1",
                 "--rotate", "none", "--damage", "none", "--quiet"]) == 0
    assert "fitted on 2 rigged scans of 2 subjects" in capsys.readouterr().out
    again = scanrig.rig(body, skin=False, skeleton=str(out))
    assert again.to_json()["skeleton"] == "house"
    error = np.linalg.norm(again.frame.to_canonical(again.joints) - moved, axis=1)
    assert error.max() < 0.01  # the two subjects' rigs differ a little; the median sits between


def test_fit_skeleton_without_rigged_meshes_fails_in_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["fit-skeleton", "--data", str(tmp_path / "empty"), "--out", str(tmp_path / "x.json"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no rigged examples" in err[0]
    assert not (tmp_path / "x.json").exists()
