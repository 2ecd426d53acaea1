"""The frame search: what tells a wrong frame, and how the search spends its readings."""
import numpy as np
import pytest

from scanrig import frames
from scanrig.frames import SIGNS, Plausibility, Reading, legs_signs
from scanrig.orient import CanonicalFrame
from scanrig.skeleton import JOINT_INDEX


@pytest.fixture(scope="module")
def rigged_joints(body):
    """The test body's rigged joints in the rig's canonical frame (a fresh copy each time)."""
    import scanrig

    rig = scanrig.rig(body, skin=False)
    joints = rig.frame.to_canonical(rig.joints)
    return lambda: joints.copy()


def test_the_legs_tell_a_skeleton_seen_from_behind(rigged_joints):
    """The test body's toes point forwards and its knees, bent a little (each ankle
    10 cm back), bend backwards; the skeleton turned half round about up says the
    opposite of both."""
    joints = rigged_joints()
    for side in "lr":
        joints[JOINT_INDEX[f"{side}_ankle"], 2] -= 0.10
    toes, knees = legs_signs(joints)
    assert toes > 0.5 and knees > 0.1
    turned_toes, turned_knees = legs_signs(joints * [-1, 1, -1])
    assert turned_toes == pytest.approx(-toes) and turned_knees == pytest.approx(-knees)


def test_the_search_reads_each_frame_once_and_stops_when_sure(monkeypatch):
    """The first reading is unsure: the search reads the candidates in the model's
    order, skips a frame it has read, moves to a more plausible reading and reads the
    frames around it, and stops once one is sure or its budget is spent."""
    from scanrig.pipeline import RigOptions

    weights = np.zeros(len(SIGNS))
    weights[SIGNS.index("confidence")] = 10.0
    model = Plausibility(np.zeros(len(SIGNS)), np.ones(len(SIGNS)), weights, -5.0, sure=0.9,
                         order=frames.KINDS)

    def frame(degrees):
        turn = np.radians(degrees)
        return CanonicalFrame.from_orientation([0, 1, 0], [np.sin(turn), 0, np.cos(turn)], np.zeros(3))

    confidence = {0: 0.3, 180: 0.2, 90: 0.45, 45: 0.8}  # plausibility 0.12, 0.05, 0.38, 0.95

    def fake_read(cloud, at, options, clock, *, refine_facing, given_up):
        degrees = int(round(np.degrees(np.arctan2(at.rotation[2, 0], at.rotation[2, 2])))) % 360
        calls.append(degrees)
        signs = np.zeros(len(SIGNS))
        signs[SIGNS.index("confidence")] = confidence[degrees]
        return Reading(at, None, None, None, None, signs=signs)

    # around 0: 180 (first in order), then 180 again (already read), then 90; around 90: 45
    around = {0: {"turned round": frame(180), "turned left": frame(180), "turned right": frame(90)},
              90: {"turned round": frame(0), "turned left": frame(45)}}

    def fake_candidates(cloud, reading, options, given_up):
        degrees = int(round(np.degrees(np.arctan2(reading.frame.rotation[2, 0], reading.frame.rotation[2, 2])))) % 360
        return {kind: (f, False) for kind, f in around.get(degrees, {}).items()}

    monkeypatch.setattr(frames, "read", fake_read)
    monkeypatch.setattr(frames, "candidates", fake_candidates)
    calls = []
    first = fake_read(None, frame(0), None, None, refine_facing=False, given_up=False)
    calls.clear()
    best = frames.settle_frame(None, first, RigOptions(), None, given_up=False, plausibility=model)
    assert calls == [180, 90, 45]  # 180 once; around 90, 0 is already read
    assert np.allclose(best.frame.rotation, frame(45).rotation)
    calls.clear()
    short = RigOptions(search=frames.FrameSearchOptions(budget=3))
    best = frames.settle_frame(None, first, short, None, given_up=False, plausibility=model)
    assert calls == [180, 90] and np.allclose(best.frame.rotation, frame(90).rotation)
    sure_first = Reading(frame(0), None, None, None, None, signs=np.eye(len(SIGNS))[SIGNS.index("confidence")])
    calls.clear()
    assert frames.settle_frame(None, sure_first, RigOptions(), None, given_up=False, plausibility=model) is sure_first
    assert calls == []


def test_the_model_file_round_trips(tmp_path):
    model = Plausibility(np.arange(len(SIGNS), dtype=float), np.ones(len(SIGNS)), np.linspace(-1, 1, len(SIGNS)),
                         0.5, sure=0.97, switch=0.8, order=tuple(reversed(frames.KINDS)), meta={"seed": 0})
    again = Plausibility.from_json(model.to_json())
    signs = np.random.default_rng(0).normal(size=(5, len(SIGNS)))
    assert np.allclose(again(signs), model(signs)) and again.order == model.order
    assert (again.sure, again.switch) == (0.97, 0.8)
    with pytest.raises(ValueError, match="not a scanrig.frame_search"):
        Plausibility.from_json({**model.to_json(), "signs": ["confidence"]})


def _orientation_says(monkeypatch, up, facing):
    """The orientation stage answers (up, facing), whatever the cloud."""
    from scanrig import pipeline
    from scanrig.orient import Orientation

    answer = Orientation(np.asarray(up, float), np.asarray(facing, float))
    monkeypatch.setattr(pipeline, "estimate_orientation", lambda cloud, up=None: answer)


@pytest.mark.parametrize("up, facing", [((0, 1, 0), (0, 0, -1)), ((0, -1, 0), (0, 0, 1)), ((0, -1, 0), (0, 0, -1))])
def test_the_search_puts_a_wrong_frame_right(body, monkeypatch, up, facing):
    """The orientation stage answers a frame half turned from the truth for the test
    body (standing up +Y, facing +Z): seen from behind, upside down about its facing,
    upside down about its left. The search finds the body's own frame, with its left
    on +X; without the search the rig stays in the wrong frame."""
    import scanrig
    from scanrig.metrics import angle_deg

    _orientation_says(monkeypatch, up, facing)
    searched = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False)
    assert angle_deg(searched.up, [0, 1, 0]) < 15 and angle_deg(searched.facing, [0, 0, 1]) < 30
    assert searched.joints[JOINT_INDEX["l_shoulder"], 0] > 0
    unsearched = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False, frame_search=False)
    assert angle_deg(unsearched.up, up) < 1 and angle_deg(unsearched.facing, facing) < 1


def test_the_search_leaves_a_right_frame_alone(body, monkeypatch):
    import scanrig
    from scanrig.metrics import angle_deg

    _orientation_says(monkeypatch, (0, 1, 0), (0, 0, 1))
    right = scanrig.rig(body, skin=False, refine_facing=False, skeleton_frame=False)
    assert angle_deg(right.up, [0, 1, 0]) < 1 and angle_deg(right.facing, [0, 0, 1]) < 1


def test_a_frame_tilted_off_is_set_upright_by_the_skeleton(body, monkeypatch):
    """The orientation stage answers an up 15 degrees off about the facing axis: the
    skeleton found there gives the frame (the search's skeleton frame candidate, or
    the skeleton frame after it), nearer the truth. With the up given it may only turn
    about it, so the tilt stays."""
    import scanrig
    from scanrig.metrics import angle_deg

    off = np.radians(15)
    wrong_up = np.array([np.sin(off), np.cos(off), 0.0])
    _orientation_says(monkeypatch, wrong_up, (0, 0, 1))
    options = dict(skin=False, refine_facing=False, limb_ends=False)
    searched = scanrig.rig(body, **options)
    assert angle_deg(searched.up, [0, 1, 0]) < 7 and angle_deg(searched.facing, [0, 0, 1]) < 10
    given = scanrig.rig(body, up=wrong_up, **options)
    assert angle_deg(given.up, wrong_up) < 1e-6
