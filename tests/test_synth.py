"""The data engine. These tests build anny's cache on first use (about a minute)."""
import json
import os

import numpy as np
import pytest
import trimesh

pytest.importorskip("anny")

from scanrig.skeleton import JOINT_INDEX, N_JOINTS, PARENTS, bone_distances, part_labels  # noqa: E402
from scanrig.synth import damage  # noqa: E402
from scanrig.skin import plausible_labels, skin_weights  # noqa: E402
from scanrig.synth.body import rest_body, rig_joints, sample_phenotype  # noqa: E402
from scanrig.synth.dataset import DatasetError, load_sample, sample_path, synthesize  # noqa: E402
from scanrig.synth.pose import (DRIVEN, NAMED_POSES, Pose, _directions, _flatten, blend_skin,  # noqa: E402
                                limbs_collide, pose_body, pose_joints)
from scanrig.synth.sample import DEFAULTS, MOTIONS, clean_body, dense_weights, make_sample  # noqa: E402
from scanrig.units import UNIT_SCALE  # noqa: E402

from conftest import winding  # noqa: E402


pytestmark = pytest.mark.slow  # the data engine (anny)


@pytest.fixture(scope="module")
def posed():
    """An average body in the A-pose: (rest body, vertices, joints)."""
    body = rest_body({})
    vertices, heads, _ = pose_body(body, Pose("a_pose", _directions(_flatten(NAMED_POSES["a_pose"]))))
    return body, vertices, body.joints(heads)


@pytest.fixture(scope="module")
def sample():
    return make_sample(seed=3, index=5)


@pytest.fixture
def without_step_6(monkeypatch):
    """The skin without step 6 (skin.limb_islands), which gives fingers, holding no
    spheres, their arm's weights past the reach that the arm's spheres give."""
    from scanrig import skin

    monkeypatch.setattr(skin, "limb_islands", lambda vertices, faces, weights, joints, *_, **__: weights)


def _skin_inputs(sample):
    """A sample's skin inputs in metres: vertices, sphere centres and radii, labels, joints."""
    scale = UNIT_SCALE[str(sample["units"])]
    return (sample["vertices"].astype(float) * scale, sample["interior_centers_m"].astype(float),
            sample["interior_radii_m"].astype(float), sample["labels"].astype(int),
            sample["joints"].astype(float) * scale)


# ---------------------------------------------------------------- bodies and poses

def test_phenotypes_span_people():
    rng = np.random.default_rng(0)
    heights = [np.ptp(rest_body(sample_phenotype(rng)).vertices[:, 1]) for _ in range(12)]
    assert 1.1 < min(heights) and max(heights) < 2.2 and np.ptp(heights) > 0.2


def test_body_frame_and_weights(posed):
    body, vertices, joints = posed
    left = joints[JOINT_INDEX["l_shoulder"]] - joints[JOINT_INDEX["r_shoulder"]]
    assert left[0] > 0.2  # the character's left is +x
    assert joints[JOINT_INDEX["head"], 1] > joints[JOINT_INDEX["hips"], 1] > joints[JOINT_INDEX["l_ankle"], 1]
    weights = body.joint_weights()
    assert weights.shape == (len(body.vertices), N_JOINTS)
    assert np.allclose(weights.sum(axis=1), 1) and (weights >= 0).all()


@pytest.mark.parametrize("name", sorted(NAMED_POSES))
def test_named_poses_keep_bone_lengths_and_limbs_apart(name, posed):
    body = posed[0]
    _, heads, _ = pose_body(body, Pose(name, _directions(_flatten(NAMED_POSES[name]))))
    joints, rest = body.joints(heads), body.joints()
    for child, parent in enumerate(PARENTS):
        if parent >= 0:
            assert np.linalg.norm(joints[child] - joints[parent]) == pytest.approx(
                np.linalg.norm(rest[child] - rest[parent]), abs=1e-9)
    assert not limbs_collide(joints)


def test_a_skeleton_and_a_mesh_skinned_to_it_take_a_pose(posed):
    """pose_joints (what posed realval meshes are made with) points every driven bone of
    the 21-joint skeleton at its target, as pose_body does anny's; blend_skin moves a
    vertex that follows one joint rigidly with it and one split between two by the mean."""
    rest = posed[0].joints()
    pose = Pose("reaching", _directions(_flatten(NAMED_POSES["reaching"])))
    joints, rotation = pose_joints(rest, pose)
    for joint, direction in pose.directions.items():
        child = JOINT_INDEX[DRIVEN[joint]]
        bone = joints[child] - joints[JOINT_INDEX[joint]]
        assert bone / np.linalg.norm(bone) == pytest.approx(direction, abs=1e-9)
        assert np.linalg.norm(bone) == pytest.approx(np.linalg.norm(rest[child] - rest[JOINT_INDEX[joint]]), abs=1e-9)
    hand, elbow = JOINT_INDEX["l_hand"], JOINT_INDEX["l_elbow"]
    vertices = rest[[hand, elbow]] + [[0.0, -0.05, 0.02], [0.03, 0.0, 0.0]]
    index, weight = np.array([[hand, elbow], [elbow, hand]]), np.array([[1.0, 0.0], [0.5, 0.5]])
    moved = blend_skin(vertices, index, weight, rest, joints, rotation)
    assert moved[0] == pytest.approx(joints[hand] + rotation[hand] @ [0.0, -0.05, 0.02], abs=1e-12)
    halves = [joints[k] + rotation[k] @ (vertices[1] - rest[k]) for k in (elbow, hand)]
    assert moved[1] == pytest.approx(np.mean(halves, axis=0), abs=1e-12)


def test_knees_and_elbows_bend_one_way(posed):
    body = posed[0]
    spec = _flatten(NAMED_POSES["sitting"])
    _, heads, _ = pose_body(body, Pose("sit", _directions(spec)))
    j = body.joints(heads)
    # sitting: thighs forward (+z), shins down from the knees
    assert j[JOINT_INDEX["l_knee"], 2] - j[JOINT_INDEX["l_hip"], 2] > 0.2
    assert j[JOINT_INDEX["l_ankle"], 1] < j[JOINT_INDEX["l_knee"], 1] - 0.2
    # elbows flex forwards
    assert j[JOINT_INDEX["l_hand"], 2] > j[JOINT_INDEX["l_elbow"], 2]


def test_part_labels_follow_the_skeleton(posed):
    _, vertices, joints = posed
    labels = part_labels(vertices, joints)
    assert set(labels) == set(range(N_JOINTS))
    # points right at a joint get its label
    assert (part_labels(joints + 1e-4, joints) == np.arange(N_JOINTS)).mean() > 0.9


# ---------------------------------------------------------------- damage operations

def test_clothing_remesh_is_closed_and_bigger(posed):
    body, vertices, joints = posed
    v, f, record = damage.clothe_and_remesh(vertices, body.faces, joints, np.random.default_rng(4), voxel=0.01)
    mesh = trimesh.Trimesh(v, f)
    clean = trimesh.Trimesh(vertices, body.faces)
    assert mesh.is_watertight and mesh.volume > 0
    assert mesh.volume >= 0.95 * clean.volume
    assert record["voxel_m"] == 0.01


def test_decimate_holes_chunk_remove_faces(posed):
    body, vertices, joints = posed
    rng = np.random.default_rng(1)
    v, f = damage.decimate(vertices, body.faces, 0.5)
    assert 0.4 * len(body.faces) < len(f) < 0.6 * len(body.faces)
    _, holed, record = damage.holes(vertices, body.faces, joints, np.random.default_rng(7))
    assert len(holed) < len(body.faces) and record["sites"]
    assert not trimesh.Trimesh(vertices, holed).is_watertight
    chunked, _ = damage.missing_chunk(vertices, body.faces, rng)
    assert len(chunked) < len(body.faces)


def test_decimating_a_mesh_split_at_its_seams_keeps_the_seams_shut(posed):
    body, vertices, _ = posed
    faces = np.asarray(body.faces)
    # a UV seam: the faces left of the body's midplane get copies of their vertices
    left = vertices[faces].mean(axis=1)[:, 0] > 0
    split_faces = faces.copy()
    split_faces[left] += len(vertices)
    split = np.vstack([vertices, vertices])
    v, f = damage.decimate(split, split_faces, 0.3)
    assert 0.25 * len(faces) < len(f) < 0.35 * len(faces)
    _, uses = np.unique(trimesh.Trimesh(v, f).edges_sorted, axis=0, return_counts=True)
    assert (uses != 1).all()  # welded as it is decimated: no seam opens (unwelded, 3 m of it did)


@pytest.mark.parametrize("operation", [damage.floor, damage.debris, damage.prop])
def test_extras_are_separate_pieces_the_loader_drops(operation, posed):
    from scanrig.io import load_scan

    body, vertices, _ = posed
    extra_v, extra_f, _ = operation(vertices, np.random.default_rng(2))
    all_v = np.vstack([vertices, extra_v])
    all_f = np.vstack([body.faces, extra_f + len(vertices)])
    scan = load_scan((all_v, all_f))
    assert len(scan.faces) == len(body.faces)


# ---------------------------------------------------------------- samples

def test_sample_is_deterministic(sample):
    again = make_sample(seed=3, index=5)
    for key, value in sample.items():
        assert np.array_equal(value, again[key]), key


def test_sample_ground_truth(sample):
    meta = json.loads(str(sample["meta"]))
    scale = UNIT_SCALE[str(sample["units"])]
    rng = np.random.default_rng([3, 5])
    body, vertices, _, _ = clean_body(rng, DEFAULTS)
    rotation, shift = sample["rotation"].astype(float), sample["translation_m"].astype(float)
    joints = (sample["joints"].astype(float) * scale - shift) @ rotation
    inside = winding(trimesh.Trimesh(vertices, body.faces, process=False), joints) > 0.5
    surface = np.isin(np.arange(N_JOINTS), [JOINT_INDEX[n] for n in ("head", "l_toe", "r_toe")])
    assert (inside | surface).all()
    assert np.allclose(np.linalg.det(rotation), 1, atol=1e-5)
    assert np.allclose(sample["up"], rotation[:, 1], atol=1e-6)
    left = np.cross(sample["up"], sample["facing"])
    assert (sample["joints"][JOINT_INDEX["l_hip"]] - sample["joints"][JOINT_INDEX["r_hip"]]) @ left > 0
    # interior cloud: labelled, with attention in (0, 1], inside the scan's bounds
    n = len(sample["interior_radii_m"])
    assert 1500 < n < 3000 and len(sample["labels"]) == n and sample["labels"].max() < N_JOINTS
    assert (0 < sample["attention"]).all() and (sample["attention"] <= 1).all()
    weights = dense_weights(sample)
    assert weights.shape == (len(sample["vertices"]), N_JOINTS)
    assert np.allclose(weights.sum(axis=1), 1, atol=1e-2)
    assert meta["index"] == 5 and meta["seed"] == 3


def test_spine_and_chest_sit_where_rigs_put_them(posed):
    body, _, heads = posed
    joints = rig_joints(heads)
    j = JOINT_INDEX
    hips, neck = joints[j["hips"]], joints[j["neck"]]
    along = (joints - hips) @ (neck - hips) / np.sum((neck - hips) ** 2)
    # top spine bone at 65-75 % of pelvis -> neck, the lowest at 15-25 % (Biped, Mixamo, UE)
    assert 0.65 < along[j["chest"]] < 0.75 and 0.15 < along[j["spine"]] < 0.25
    others = [i for i in range(N_JOINTS) if i not in (j["spine"], j["chest"])]
    assert np.array_equal(joints[others], heads[others])


def test_shipped_skin_model_matches_true_weights(sample):
    """A floor on one fixed sample with its true joints and labels (the benchmark,
    benchmarks/skin.py, measures the whole pipeline on the test split)."""
    scale = UNIT_SCALE[str(sample["units"])]
    truth = dense_weights(sample)
    weights = skin_weights(sample["vertices"].astype(float) * scale, sample["faces"],
                           sample["interior_centers_m"].astype(float), sample["interior_radii_m"].astype(float),
                           sample["labels"].astype(int),
                           sample["joints"].astype(float) * scale)
    body = sample["is_body"]
    l1 = np.abs(weights - truth).sum(axis=1)[body].mean()
    assert l1 < 0.35, l1


def test_trunk_spheres_labelled_as_a_forearm_are_given_back_to_the_trunk(sample):
    """The segmentation's typical contact error: the belly under a forearm held across
    it labelled as the forearm. The skin's labels give those spheres back to the trunk
    and leave most of the forearm's own spheres alone; those it moves go to the trunk
    or the arm next to it. (Where the pose lays the forearm against the body, the true
    labels, which follow the nearest bone, already give it some trunk spheres: the
    fixed sample's pose depends on whether ../shared's mocap clips are there.)"""
    _, centers, radii, labels, joints = _skin_inputs(sample)
    j = JOINT_INDEX
    forearm = labels == j["l_elbow"]
    trunk = np.flatnonzero(np.isin(labels, [j["spine"], j["chest"]]))
    belly = trunk[np.argsort(np.linalg.norm(centers[trunk] - centers[trunk].mean(0), axis=1))[:15]]
    wrong = labels.copy()
    wrong[belly] = j["l_elbow"]
    fixed = plausible_labels(centers, radii, wrong, joints)
    assert np.isin(fixed[belly], [j["hips"], j["spine"], j["chest"]]).all(), fixed[belly]
    assert np.mean(fixed[forearm] == j["l_elbow"]) > 0.75
    near = [j[name] for name in ("hips", "spine", "chest", "l_shoulder", "l_elbow", "l_hand")]
    assert np.isin(fixed[forearm], near).all()


def test_no_vertex_follows_a_part_that_does_not_reach_it(sample, without_step_6):
    """The skin's reach rule on a fixed sample whose right ankle is placed on the left
    foot (a misplaced joint, as in a crouch): weights on a joint or any joint below it
    only within its part's reach (+ the margin), on every vertex, after the smoothing
    too. Without the rule 14 of the 20 joints break it here, 2 to 389 vertices each.
    (Skin nearest the end bone of a hand, a foot or the head may lie protrusion_limits
    farther out; step 6 is left out: it gives fingers, which hold no spheres, their
    arm's weights past the reach that the arm's spheres give.)"""
    from scanrig.skeleton import bone_distances, bone_segments
    from scanrig.skin import (SUBTREE, SkinOptions, _part_distances, nearest_ends, part_reach, protrusion_limits,
                              sphere_deformers)

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    j = JOINT_INDEX
    joints[j["r_ankle"]] = joints[j["l_ankle"]] + [0.02, 0.0, 0.0]
    weights = skin_weights(vertices, sample["faces"], centers, radii, labels, joints)
    fixed = plausible_labels(centers, radii, labels, joints)
    reach = part_reach(centers, radii, fixed, sphere_deformers(centers, fixed, joints), joints)
    _, first, last = bone_segments(joints)
    gap, t = bone_distances(vertices, joints)
    near = _part_distances(gap, first, last)
    options = SkinOptions()
    margin = options.reach_margin_m + protrusion_limits(nearest_ends(gap, t, joints), options)  # a protrusion's
    for k in range(1, N_JOINTS):
        beyond = near[:, k] > reach[k] + margin
        assert weights[beyond][:, SUBTREE[k]].sum() == 0, k
    assert np.isfinite(reach).sum() == N_JOINTS - 1
    assert np.allclose(weights.sum(axis=1), 1.0, atol=1e-5)


def test_a_joints_weight_fades_out_at_the_edge_of_its_reach(sample, without_step_6):
    """Within reach_fade_m of the edge of a part's reach (+ the margin) the vertices
    carry less of the part than with a hard edge, and beyond it none (but skin nearest
    an end bone up to its protrusion_limits past it; step 6, for fingers, left out as above)."""
    from scanrig import skin
    from scanrig.skeleton import bone_distances, bone_segments

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    args = (vertices, sample["faces"], centers, radii, labels, joints)
    fixed = skin.plausible_labels(centers, radii, labels, joints)
    reach = skin.part_reach(centers, radii, fixed, skin.sphere_deformers(centers, fixed, joints), joints)
    _, first, last = bone_segments(joints)
    gap, t = bone_distances(vertices, joints)
    options = skin.SkinOptions()
    slack = reach + options.reach_margin_m - skin._part_distances(gap, first, last)
    # protrusions: farther
    out = slack + skin.protrusion_limits(skin.nearest_ends(gap, t, joints), options)[:, None] < 0
    faded, fade = skin_weights(*args), options.reach_fade_m
    hard = skin_weights(*args, options=skin.SkinOptions(reach_fade_m=1e-9))
    edge, beyond = 0, 0
    for k in range(1, N_JOINTS):
        band = (slack[:, k] > 0) & (slack[:, k] < 0.5 * fade)
        edge += hard[band][:, skin.SUBTREE[k]].sum() - faded[band][:, skin.SUBTREE[k]].sum()
        beyond += faded[out[:, k]][:, skin.SUBTREE[k]].sum()
    assert edge > 1.0 and beyond == 0


def test_spheres_out_of_their_part_do_not_stretch_its_reach(sample):
    """Spheres labelled as the left thigh that lie well out of it (a hand resting on
    it, a web of clothing, which the relabelling leaves when their neighbours share
    the label) would let the thigh drag skin that does not follow it: the thigh's
    reach counts only the spheres that fit it."""
    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    thigh = JOINT_INDEX["l_hip"]
    options = skin.SkinOptions(reach_size_cap=np.full(N_JOINTS, np.inf))  # a cap of its own, tested below

    def reach(centers, radii, labels):
        deformer = skin.sphere_deformers(centers, labels, joints)
        return skin.part_reach(centers, radii, labels, deformer, joints, options)[thigh]

    truth = reach(centers, radii, labels)
    hip, knee = joints[thigh], joints[JOINT_INDEX["l_knee"]]
    bone = (knee - hip) / np.linalg.norm(knee - hip)
    side = np.cross(bone, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    along = hip + np.linspace(0.3, 0.7, 10)[:, None] * (knee - hip)
    out = along + (truth + 0.04) * side  # 2 cm spheres, 6 cm beyond the thigh's reach
    more = (np.vstack([centers, out]), np.append(radii, np.full(10, 0.02)), np.append(labels, np.full(10, thigh)))
    assert reach(*more) <= truth + 1e-6
    options.reach_fit_factor = np.inf  # without the rule
    assert reach(*more) > truth + 0.05



def test_a_part_reaches_no_farther_than_on_the_training_bodies(sample):
    """Spheres labelled as the right hand that lie farther out than any hand on the
    training bodies reaches (the hips under a resting hand, which the size limit may
    let through) would let the hand drag them: a part reaches at most reach_cap mean
    bone lengths from its bones."""
    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    hand = JOINT_INDEX["r_hand"]
    options = skin.SkinOptions(reach_size_cap=np.full(N_JOINTS, np.inf))  # the other cap, tested below
    most = options.reach_cap[hand] * skin._mean_bone_length(joints)

    def reach(centers, radii, labels):
        deformer = skin.sphere_deformers(centers, labels, joints)
        return skin.part_reach(centers, radii, labels, deformer, joints, options)[hand]

    forearm = joints[hand] - joints[JOINT_INDEX["r_elbow"]]
    side = np.cross(forearm, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    out = joints[hand] + (most + 0.03) * side  # a 2 cm sphere whose far side lies 5 cm past the cap
    more = (np.vstack([centers, out]), np.append(radii, 0.02), np.append(labels, hand))
    options.reach_fit_factor = np.inf  # the size limit lets it through
    assert reach(*more) <= most + 1e-9
    options.reach_cap = np.full(N_JOINTS, np.inf)  # without the cap
    assert reach(*more) >= most + 0.04


def test_a_part_reaches_no_farther_than_its_thickness_allows(sample):
    """A thin forearm whose label spread over the hips under it reaches less far than
    reach_cap (a skeleton's size) allows: a part reaches at most reach_size_cap times
    the median size of its own spheres."""
    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    j = JOINT_INDEX
    elbow, hand = joints[j["r_elbow"]], joints[j["r_hand"]]
    fixed = skin.plausible_labels(centers, radii, labels, joints)
    sizes, _ = skin.part_sizes(bone_distances(centers, joints)[0], radii, fixed, joints)
    median = skin.part_medians(sizes[np.arange(len(fixed)), fixed], fixed)[j["r_elbow"]]
    options = skin.SkinOptions()
    most = options.reach_size_cap[j["r_elbow"]] * median
    assert most + 0.03 < options.reach_cap[j["r_elbow"]] * skin._mean_bone_length(joints)  # the tighter cap here

    def reach(centers, radii, labels):
        deformer = skin.sphere_deformers(centers, labels, joints)
        return skin.part_reach(centers, radii, labels, deformer, joints, options)[j["r_elbow"]]

    side = np.cross(hand - elbow, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    out = (elbow + hand) / 2 + (most + 0.01) * side  # a 1 cm sphere whose far side lies 2 cm past the cap
    more = (np.vstack([centers, out]), np.append(radii, 0.01), np.append(fixed, j["r_elbow"]))
    options.reach_fit_factor = np.inf  # the size limit lets it through
    assert reach(*more) <= most + 1e-3  # (the sphere moves the median a little)
    options.reach_size_cap = np.full(N_JOINTS, np.inf)  # without the cap
    assert reach(*more) >= most + 0.015


def test_a_sphere_just_out_of_its_part_keeps_the_label_the_segmentation_is_sure_of(sample):
    """A thigh pressed into the belly in a deep crouch lies just past the thigh's size
    limit among the trunk's spheres: within NEAR_FACTOR of its limit, its neighbours'
    votes are weighed by the segmentation's probabilities, so it stays the thigh's. Far
    more out, or with no probabilities, the neighbours' majority decides."""
    from scipy.spatial import cKDTree

    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    thigh, hips = JOINT_INDEX["l_hip"], JOINT_INDEX["hips"]
    labels = skin.plausible_labels(centers, radii, labels, joints)

    def with_sphere(excess):
        """The cloud plus one thigh sphere whose size is `excess` times the thigh's
        limit, beside a thigh sphere, three of its five nearest kept spheres the hips'."""
        inside = np.flatnonzero(labels == thigh)[0]
        sizes, limit = skin.part_sizes(bone_distances(centers, joints)[0], radii, labels, joints)
        centre = centers[inside] + 0.002
        gap = sizes[inside, thigh] - radii[inside]  # its distance to the thigh's bones, about
        more_c, more_r = np.vstack([centers, centre]), np.append(radii, excess * limit[thigh] - gap)
        more_l = np.append(labels, thigh)
        sizes, limit = skin.part_sizes(bone_distances(more_c, joints)[0], more_r, more_l, joints)
        size = sizes[np.arange(len(more_l)), more_l]
        kept = np.flatnonzero(size <= limit[more_l])
        _, near = cKDTree(more_c[kept]).query(centre, k=skin.SkinOptions().relabel_neighbours)
        more_l[kept[near[:3]]] = hips
        return more_c, more_r, more_l

    probabilities = np.full((len(labels) + 1, N_JOINTS), 0.01)
    probabilities[:, thigh] = 0.6
    for excess, expected in ((1.02, thigh), (1.3, hips)):
        more = with_sphere(excess)
        sizes, limit = skin.part_sizes(bone_distances(more[0], joints)[0], more[1], more[2], joints)
        ratio = sizes[-1, thigh] / limit[thigh]
        near_factor = skin.SkinOptions().near_factor
        assert 1.0 < ratio <= near_factor if expected == thigh else ratio > near_factor
        assert skin.plausible_labels(*more, joints, probabilities)[-1] == expected
        assert skin.plausible_labels(*more, joints)[-1] == hips  # without the segmentation's view


def test_thigh_spheres_labelled_as_the_spine_are_given_back_to_the_thigh(sample):
    """In a deep sit the segmentation gives the thigh pressed into the belly to the
    spine. The spine's labels are held to the size of the spine on the training bodies
    (its cap), so spheres that far out take their neighbours' label, the thigh's (or
    the shin's, next to it); without a limit, as for the hips and chest, they would stay the spine's."""
    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    j = JOINT_INDEX
    hip, knee = joints[j["l_hip"]], joints[j["l_knee"]]
    t = np.clip((centers - hip) @ (knee - hip) / np.sum((knee - hip) ** 2), 0, 1)
    thigh = np.flatnonzero((labels == j["l_hip"]) & (t > 0.4) & (t < 0.8))[::3]
    assert len(thigh) >= 5
    wrong = labels.copy()
    wrong[thigh] = j["spine"]
    fixed = skin.plausible_labels(centers, radii, wrong, joints)[thigh]
    assert np.isin(fixed, [j["l_hip"], j["l_knee"]]).all() and np.mean(fixed == j["l_hip"]) > 0.5, fixed
    unlimited = skin.SkinOptions(unlimited=("hips", "spine", "chest"))
    assert np.mean(skin.plausible_labels(centers, radii, wrong, joints, options=unlimited)[thigh] == j["spine"]) == 1.0



def test_a_few_spheres_left_of_a_part_cut_away_are_not_the_part(sample):
    """Where the damage cut a forearm and hand away, the few spheres left at the stump
    that keep the forearm's label are not a forearm: they take their neighbours'
    labels, so the elbow reaches nothing and the stump follows the upper arm."""
    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    j = JOINT_INDEX
    arm = np.isin(labels, [j["r_elbow"], j["r_hand"]])
    stump = np.flatnonzero(labels == j["r_elbow"])
    options = skin.SkinOptions()
    stump = stump[np.argsort(np.linalg.norm(centers[stump] - joints[j["r_elbow"]], axis=1))[:options.min_part_spheres - 1]]
    keep = ~arm
    keep[stump] = True
    centers, radii, labels = centers[keep], radii[keep], labels[keep]

    def elbow_reach():
        fixed = skin.plausible_labels(centers, radii, labels, joints, options=options)
        deformer = skin.sphere_deformers(centers, fixed, joints)
        return fixed, skin.part_reach(centers, radii, fixed, deformer, joints, options)[j["r_elbow"]]

    fixed, reach = elbow_reach()
    assert not np.isin(fixed, [j["r_elbow"], j["r_hand"]]).any() and reach == 0.0
    options.min_part_spheres = 1  # without the rule
    fixed, reach = elbow_reach()
    assert (fixed == j["r_elbow"]).sum() == len(stump) and reach > 0.02


# ---------------------------------------------------------------- datasets

def test_dataset_resume_and_manifest(tmp_path):
    out = tmp_path / "ds"
    first = synthesize(out, 2, seed=9, workers=0, progress=False)
    assert first["made"] == 2 and not first["failed"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 9 and manifest["generator"] and manifest["splits"]["counts"]["test"] == 1
    # an interrupted run: one sample gone, one half-written temp file left behind
    kept = sample_path(out, 0).read_bytes()
    sample_path(out, 1).unlink()
    (out / "samples" / ".000001.npz.abc.tmp").write_bytes(b"half")
    second = synthesize(out, 3, seed=9, workers=0, progress=False)
    assert second == {"made": 2, "skipped": 1, "failed": {}}
    assert sample_path(out, 0).read_bytes() == kept
    assert load_sample(sample_path(out, 2))["meta"]["index"] == 2
    with pytest.raises(DatasetError, match="another seed"):
        synthesize(out, 3, seed=10, workers=0, progress=False)


def test_dask_path_on_a_local_cluster(tmp_path):
    from dask.distributed import LocalCluster

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        summary = synthesize(tmp_path / "ds", 2, seed=9, scheduler=cluster.scheduler_address, progress=False)
    assert summary["made"] == 2 and not summary["failed"]
    local = make_sample(9, 1)
    remote = load_sample(sample_path(tmp_path / "ds", 1))
    # the same sample; another process may run its products with other BLAS threads
    assert np.allclose(local["joints"], remote["joints"], rtol=0, atol=1e-6)


@pytest.mark.skipif(not MOTIONS.is_dir(), reason="needs ../shared/data/motions")
def test_a_dataset_posed_from_chosen_clips(tmp_path):
    from scanrig.cli import main

    params = {**DEFAULTS, "clips": ["cmu_mb_05_06_dance_pirouettes"], "mocap_share": 1.0}
    for index in range(3):
        assert clean_body(np.random.default_rng([4, index]), params)[3].name == "mocap:cmu_mb_05_06_dance_pirouettes"
    assert main(["synth", "--n", "1", "--out", str(tmp_path / "ds"), "--workers", "0", "--quiet",
                 "--clips", "cmu_mb_05_06_dance_pirouettes", "--mocap-share", "1"]) == 0
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["params"]["clips"] == ["cmu_mb_05_06_dance_pirouettes"]
    assert "--clips cmu_mb_05_06_dance_pirouettes --mocap-share 1.0" in manifest["command"]
    assert main(["synth", "--n", "1", "--out", str(tmp_path / "other"), "--clips", "no_such_clip"]) == 2


def test_a_dataset_given_as_other_kinds_of_input(tmp_path):
    """--input-kinds: a sample made as a point cloud has points, no faces, its normals and
    ground truth per point, and reads back as the point cloud it is (eval's cases)."""
    from scanrig.cli import main
    from scanrig.eval import load_cases

    out = tmp_path / "ds"
    assert main(["synth", "--n", "1", "--out", str(out), "--workers", "0", "--quiet",
                 "--input-kinds", "points_normals:1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["params"]["input_kinds"] == {"points_normals": 1.0}
    assert "--input-kinds points_normals:1.0" in manifest["command"]
    sample = load_sample(sample_path(out, 0))
    assert sample["meta"]["input"] == "points_normals" and sample["faces"].shape == (0, 3)
    n = len(sample["vertices"])
    assert n == 60_000 and sample["normals"].shape == (n, 3) and len(sample["is_body"]) == n
    assert np.allclose(np.linalg.norm(sample["normals"], axis=1), 1, atol=1e-3)
    assert dense_weights(sample).shape == (n, N_JOINTS) and 1500 < len(sample["labels"]) < 3000
    case = next(load_cases(out, rotate_mode="so3", split="test"))
    assert case.source.shape == (n, 6)  # points with their normals, turned with them
    turn = np.linalg.lstsq(sample["vertices"].astype(float), case.source[:, :3], rcond=None)[0]
    assert np.allclose(sample["normals"] @ turn, case.source[:, 3:], atol=1e-4)
    again = make_sample(seed=0, index=0, params={"input_kinds": {"points_normals": 1.0}})
    assert np.array_equal(again["vertices"], sample["vertices"])
    for bad in ("bogus:0.1", "points:2", "points:0.6,soup:0.6", "points"):
        assert main(["synth", "--n", "1", "--out", str(tmp_path / "bad"), "--input-kinds", bad]) == 2


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A 3-scan dataset: 0 test, 1 val, 2 train."""
    data = tmp_path_factory.mktemp("tiny") / "ds"
    synthesize(data, 3, seed=9, workers=0, progress=False)
    return data


def _two_seeded_runs(model, tmp_path, data, epochs) -> list:
    """`scanrig train MODEL` run twice with the same seed: both .onnx outputs, loaded
    (runtime.Network), which must hold the same weights."""
    import onnx
    from onnx import numpy_helper

    from scanrig.cli import main
    from scanrig.runtime import Network

    runs, weights = [], []
    for name in ("a.onnx", "b.onnx"):
        assert main(["train", model, "--data", str(data), "--out", str(tmp_path / name),
                     "--epochs", str(epochs), "--quiet"]) == 0
        runs.append(Network(tmp_path / name))
        weights.append({i.name: numpy_helper.to_array(i) for i in onnx.load(tmp_path / name).graph.initializer})
    assert weights[0] and all(np.array_equal(w, weights[1][k]) for k, w in weights[0].items())
    return runs


def test_train_segment_on_two_folders_writes_a_usable_model(tmp_path, tiny_data):
    import torch

    from scanrig.cli import main
    from scanrig.segment import SegmentModel, segment

    other = tmp_path / "other"
    synthesize(other, 3, seed=8, workers=0, progress=False)
    out = tmp_path / "s.pt"
    assert main(["train", "segment", "--data", str(tiny_data), str(other), "--out", str(out),
                 "--epochs", "1", "--quiet"]) == 0
    meta = torch.load(out, map_location="cpu", weights_only=False)["meta"]
    assert meta["train"] == 2 and meta["data"] == f"{tiny_data} {other}"
    s = load_sample(sample_path(tiny_data, 1))
    parts = segment(s["interior_centers_m"].astype(np.float64), s["interior_radii_m"].astype(np.float64),
                    model=SegmentModel.load(out))
    assert len(parts.labels) == len(s["interior_radii_m"])
    assert main(["train", "skin", "--data", str(tiny_data), str(other), "--out", str(tmp_path / "k.onnx")]) == 2


def test_train_orient_on_two_folders_is_seeded_and_writes_a_usable_model(tmp_path, tiny_data):
    """One epoch of each stage on two folders' train splits, twice with one seed: the
    same weights; the shipped runtime loads them and finds an up for a scan."""
    import torch

    from scanrig.cli import main
    from scanrig.orient import OrientationModel

    other = tmp_path / "other"
    synthesize(other, 3, seed=8, workers=0, progress=False)
    runs = []
    for name in ("a.pt", "b.pt"):
        assert main(["train", "orient", "--data", str(tiny_data), str(other), "--out", str(tmp_path / name),
                     "--epochs-up", "1", "--epochs-facing", "1", "--epochs-refine", "1", "--epochs-flip", "1",
                     "--seed", "3", "--quiet"]) == 0
        runs.append(torch.load(tmp_path / name, map_location="cpu", weights_only=False))
    assert runs[0]["meta"]["train"] == 2 and runs[0]["meta"]["data"] == f"{tiny_data} {other}"
    for net in ("up", "facing", "refine", "flip"):
        assert all(torch.equal(v, runs[1][net][k]) for k, v in runs[0][net].items())
    s = load_sample(sample_path(tiny_data, 1))
    up = OrientationModel.load(tmp_path / "a.pt").predict_up(s["interior_centers_m"].astype(np.float64),
                                                             s["interior_radii_m"].astype(np.float64))
    assert np.isclose(np.linalg.norm(up), 1.0)


def test_train_skin_is_seeded_and_writes_a_usable_model(tmp_path, tiny_data):
    from scanrig.cli import main
    from scanrig.runtime import Network

    data = tiny_data
    runs = _two_seeded_runs("skin", tmp_path, data, 2)
    meta = runs[0].meta
    assert meta["epochs"] == 2 and 0 < meta["history"][-1]["l1"] < 2
    sample = load_sample(sample_path(data, 0))
    scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}[sample["units"]]
    weights = skin_weights(sample["vertices"].astype(float) * scale, sample["faces"],
                           sample["interior_centers_m"].astype(float), sample["interior_radii_m"].astype(float),
                           sample["labels"].astype(int),
                           sample["joints"].astype(float) * scale, model=runs[0])
    assert np.allclose(weights.sum(1), 1, atol=1e-5) and ((weights > 0).sum(1) <= 4).all()
    assert runs[0](np.zeros((1, 71), np.float32)).shape == (1, 21)
    # --predicted: rows from the pipeline's own labels and joints, in its canonical frame
    assert main(["train", "skin", "--data", str(data), "--out", str(tmp_path / "p.onnx"),
                 "--epochs", "1", "--quiet", "--predicted"]) == 0
    meta = Network(tmp_path / "p.onnx").meta
    assert meta["predicted"] and meta["train_rows"] == 600
    from scanrig.train import load_skin_rows

    features, allowed, truth = load_skin_rows(data, "train", np.random.default_rng(0), per_scan=300,
                                              predicted=True)
    assert features.shape == (300, 71) and np.isfinite(features).all()
    assert (truth * allowed).sum() / truth.sum() > 0.8  # the rigged labels let most true weight through


def test_train_refine_is_seeded_resumable_and_usable(tmp_path, tiny_data):
    from scanrig.cli import main
    import torch

    from scanrig.refine import RefineModel
    from scanrig.train import evaluate_refine, load_refine_samples

    def read_checkpoint(path):
        return torch.load(path, map_location="cpu", weights_only=False)

    for name in ("a.pt", "b.pt"):
        assert main(["train", "refine", "--data", str(tiny_data), "--out", str(tmp_path / name),
                     "--epochs", "1", "--quiet"]) == 0
    a, b = (read_checkpoint(tmp_path / name) for name in ("a.pt", "b.pt"))
    assert all(torch.equal(a["net"][k], b["net"][k]) for k in a["net"])
    # a second run to 2 epochs picks up the first's checkpoint
    assert main(["train", "refine", "--data", str(tiny_data), "--out", str(tmp_path / "a.pt"),
                 "--epochs", "2", "--quiet"]) == 0
    resumed = read_checkpoint(tmp_path / "a.pt")
    assert resumed["meta"]["epochs"] == 2 and len(resumed["meta"]["history"]) == 2
    assert not torch.equal(resumed["net"]["head.6.weight"], a["net"]["head.6.weight"])
    samples = load_refine_samples(tiny_data, "val")
    assert len(samples) == 1 and samples[0]["probabilities"].shape[1] == 21
    metrics = evaluate_refine(RefineModel.load(tmp_path / "a.pt"), samples)  # its ONNX export
    assert 0 <= metrics["pck5"] <= 1 and np.isfinite(metrics["joint_error_cm"])


def test_train_frame_is_seeded_and_writes_a_usable_model(tmp_path, tiny_data):
    from scanrig.orient import skeleton_frame
    from scanrig.train import load_frame_samples

    runs = _two_seeded_runs("frame", tmp_path, tiny_data, 3)
    assert runs[0].meta["train"] == 1
    samples = load_frame_samples(tiny_data, "train", turns=2)
    assert len(samples) == 2 and not np.allclose(samples[0]["joints"], samples[1]["joints"])
    for s in samples:  # the true up and facing, in the pipeline's frame, are near its axes
        assert s["up"] @ [0, 1, 0] > 0.5 and abs(s["up"] @ s["facing"]) < 1e-6
    up, facing = skeleton_frame(samples[0]["joints"], runs[0])
    assert np.isclose(np.linalg.norm(up), 1) and abs(up @ facing) < 1e-6


def test_train_frame_on_two_folders_turns_the_train_scans(tmp_path, tiny_data):
    from scanrig.cli import main

    other = tmp_path / "other"
    synthesize(other, 3, seed=8, workers=0, progress=False)
    from scanrig.runtime import Network

    out = tmp_path / "f.onnx"
    assert main(["train", "frame", "--data", str(tiny_data), str(other), "--out", str(out), "--turns", "2",
                 "--epochs", "2", "--quiet"]) == 0
    meta = Network(out).meta
    assert meta["train"] == 4 and meta["val"] == 1 and meta["data"] == f"{tiny_data} {other}"
    assert len(list(tmp_path.glob("f.*.samples.npz"))) == 3  # train of each folder, val of the first


def test_load_frame_samples_goes_on_from_its_file(tmp_path, tiny_data, monkeypatch):
    """The samples kept so far are read back, not found again; a file made with other
    arguments is ignored."""
    from scanrig import pipeline, train

    kept = tmp_path / "kept.npz"
    first = train.load_frame_samples(tiny_data, "train", turns=2, resume=kept)
    key = str(np.load(kept)["key"])
    train._write_frame_samples(kept, key, first[:1], 1)  # as if stopped after the first scan
    calls = []
    real = pipeline.rig_cloud
    monkeypatch.setattr(pipeline, "rig_cloud", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = train.load_frame_samples(tiny_data, "train", turns=2, resume=kept)
    assert len(calls) == 1 and len(again) == 2
    for a, b in zip(first, again):
        assert np.allclose(a["joints"], b["joints"]) and np.allclose(a["facing"], b["facing"])
    assert len(train.load_frame_samples(tiny_data, "train", turns=1, resume=kept)) == 1 and len(calls) == 2


def test_a_vertex_belongs_to_the_sphere_it_lies_on():
    """A vertex on a big sphere's surface is that sphere's, though a small sphere's centre
    lies nearer it (a hand's sphere against the hips)."""
    from scipy.spatial import cKDTree

    from scanrig.skin import own_spheres

    centers = np.array([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.0, 0.3, 0.0]])
    radii = np.array([0.1, 0.01, 0.1])
    vertices = np.array([[0.1, 0.0, 0.0], [0.0, 0.4, 0.0]])
    distance, index = cKDTree(centers).query(vertices, k=3)
    assert index[0, 0] == 1  # the small sphere's centre is the nearest
    assert own_spheres(distance, index, radii).tolist() == [0, 2]


def test_skin_at_the_edge_of_every_reach_is_not_pushed_onto_the_joints_that_barely_reach_it(sample):
    """A vertex that each joint it may follow reaches only faintly (a clasped hand's
    skin given the other hand's label, at the edge of that arm's reach) keeps its
    weights' fade; the rest goes to a joint above that fully reaches it, where the
    renormalisation would bind it wholly to the arm."""
    from scanrig import skin

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    _, follow, fade, edge_joint = skin.vertex_features(vertices, centers, radii, labels, joints)
    edge_fade = skin.SkinOptions().edge_fade
    edge = np.flatnonzero(follow.max(axis=1) < edge_fade)
    assert np.array_equal(np.flatnonzero(edge_joint >= 0), edge)  # given where it is used
    assert np.all(fade[edge, edge_joint[edge]] == 1.0)  # it fully reaches the vertex
    clavicle, chest = JOINT_INDEX["r_clavicle"], JOINT_INDEX["chest"]
    weights, reach = np.zeros((2, N_JOINTS)), np.zeros((2, N_JOINTS))
    weights[:, clavicle] = 1.0
    reach[:, clavicle] = [0.09, 0.6]  # at the edge of the arm's reach; well inside it
    faded = skin._faded(weights, reach, np.array([chest, chest]), edge_fade)
    assert np.allclose(faded.sum(axis=1), 1.0)
    assert np.isclose(faded[0, clavicle], 0.09) and np.isclose(faded[0, chest], 0.91)
    assert faded[1, clavicle] == 1.0
    assert skin._faded(weights, reach, np.array([chest, chest]), 0.0)[0, clavicle] == 1.0  # without the rule


def test_the_smoothing_does_not_carry_a_part_back_out_to_the_edge_of_its_reach(sample, without_step_6):
    """After the smoothing over the mesh the fade is applied again: in the outer half of
    each part's fade band the part carries less weight than with the fade's mask alone
    (which let the smoothing bring a hand's weight back onto the hips).
    (Step 6, which mends fingers, is left out here.)"""
    from scanrig import skin
    from scanrig.skeleton import bone_distances, bone_segments

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    faces = sample["faces"]
    features, fade, _, edge_joint = skin.vertex_features(vertices, centers, radii, labels, joints)
    options = skin.SkinOptions()
    masked = skin._faded(skin.masked_softmax(skin.shipped_model()(features), fade > 0), fade, edge_joint,
                         options.edge_fade)
    masked = skin._top(skin.smoothed(vertices, faces, masked, options.smoothing_m) * (fade > 0),
                       options.max_influences)
    weights = skin_weights(vertices, faces, centers, radii, labels, joints)
    assert np.allclose(weights.sum(axis=1), 1.0, atol=1e-5) and ((weights > 0).sum(axis=1) <= 4).all()
    fixed = skin.plausible_labels(centers, radii, labels, joints)
    reach = skin.part_reach(centers, radii, fixed, skin.sphere_deformers(centers, fixed, joints), joints)
    _, first, last = bone_segments(joints)
    slack = reach + options.reach_margin_m - skin._part_distances(bone_distances(vertices, joints)[0], first, last)
    body = ~skin.loose_vertices(vertices, faces, joints)
    less = more = 0.0
    for k in range(1, N_JOINTS):
        edge = body & (slack[:, k] > 0) & (slack[:, k] < 0.5 * options.reach_fade_m)
        change = weights[edge][:, skin.SUBTREE[k]].sum() - masked[edge][:, skin.SUBTREE[k]].sum()
        less, more = less + max(-change, 0), more + max(change, 0)
    assert less > 1.0 and more < 0.1 * less, (less, more)


def test_a_loose_piece_takes_the_weights_of_the_body_skin_nearest_it(sample):
    """A piece of the mesh that holds no bone's nearest skin (a scrap beside the right
    foot) follows the body's skin nearest it, and being small moves as one (the mean of
    those weights); the body's own weights do not change."""
    from scanrig.skin import _top, loose_vertices

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    faces = sample["faces"]
    foot = np.argmin(np.linalg.norm(vertices - joints[JOINT_INDEX["r_toe"]], axis=1))
    outward = vertices[foot] - joints[JOINT_INDEX["r_toe"]]
    scrap = vertices[foot] + 0.005 * outward / np.linalg.norm(outward) + 0.003 * np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tetrahedron = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]) + len(vertices)
    both = np.concatenate([vertices, scrap]), np.concatenate([faces, tetrahedron])
    loose = loose_vertices(vertices, faces, joints)  # the sample's floor fragments and scraps
    assert loose_vertices(*both, joints).tolist() == loose.tolist() + [True] * 4
    alone = skin_weights(vertices, faces, centers, radii, labels, joints)
    weights = skin_weights(*both, centers, radii, labels, joints)
    # equal up to float32 rounding: the skin model's matrix products run over the four
    # extra rows too, and BLAS blocks a product by its row count, so the last bits move
    assert np.allclose(weights[:len(vertices)], alone, rtol=0, atol=1e-5)
    body = np.flatnonzero(~loose)
    nearest = body[np.argmin(np.linalg.norm(vertices[body][:, None] - scrap[None], axis=2), axis=0)]
    assert np.allclose(weights[len(vertices):], _top(alone[nearest].mean(axis=0, keepdims=True), 4), atol=1e-6)
    assert alone[foot].argmax() in (JOINT_INDEX["r_toe"], JOINT_INDEX["r_ankle"])


def test_a_mesh_cut_at_its_uv_seams_has_no_loose_pieces(sample):
    """A mesh as given (kept for its UVs) repeats its vertices along the seams: its
    pieces are the welded mesh's, so a UV island is no loose piece."""
    from scanrig.skeleton import bone_distances
    from scanrig.skin import loose_vertices

    vertices, _, _, _, joints = _skin_inputs(sample)
    faces = sample["faces"]
    welded = loose_vertices(vertices, faces, joints)
    # an island: the faces within 3 cm of the body's vertex farthest from its bones
    body = np.flatnonzero(sample["is_body"] & ~welded)
    far = body[bone_distances(vertices[body], joints)[0].min(axis=1).argmax()]
    island = np.linalg.norm(vertices[faces].mean(axis=1) - vertices[far], axis=1) < 0.03
    copies = np.unique(faces[island])
    index = np.arange(len(vertices))
    index[copies] = len(vertices) + np.arange(len(copies))
    cut = faces.copy()
    cut[island] = index[faces[island]]
    loose = loose_vertices(np.concatenate([vertices, vertices[copies]]), cut, joints)
    assert island.sum() > 10
    assert loose.tolist() == welded.tolist() + welded[copies].tolist()


def test_a_part_whose_label_is_mostly_another_parts_is_held_to_the_size_of_bodies(sample):
    """Where the segmentation gives a hand most of the hips it rests on, the hand's own
    median would let those spheres keep the label; part_size_cap (what parts measure on
    the training bodies) gives them back and leaves the hand's own spheres alone."""
    from scanrig import skin

    _, centers, radii, labels, joints = _skin_inputs(sample)
    j = JOINT_INDEX
    hand = np.flatnonzero(labels == j["r_hand"])
    trunk = np.flatnonzero(np.isin(labels, [j["hips"], j["spine"]]))
    near = trunk[np.argsort(np.linalg.norm(centers[trunk] - joints[j["r_hand"]], axis=1))[:3 * len(hand)]]
    wrong = labels.copy()
    wrong[near] = j["r_hand"]
    fixed = skin.plausible_labels(centers, radii, wrong, joints)
    assert np.mean(fixed[near] != j["r_hand"]) > 0.8
    assert np.mean(fixed[hand] == j["r_hand"]) > 0.8
    uncapped = skin.SkinOptions(part_size_cap=np.full(N_JOINTS, np.inf))
    assert np.mean(skin.plausible_labels(centers, radii, wrong, joints, options=uncapped)[near] != j["r_hand"]) < 0.5


def test_skin_past_a_hands_or_the_heads_reach_follows_it(sample):
    """A thumb, fingers or a nose hold no spheres: the body's skin nearest the end bone
    of a hand, a foot or the head (or the upper half of the neck's bone: the jaw)
    follows that end or the joint above it with at least half its weight, up to the
    protrusion limit. Without the rule 807 of its vertices here follow the joint two
    above (the shoulder, the chest), and with it none; in the pose that the sample
    takes without ../shared's clips, 1,230 and 118 (spread fingers past the limit)."""
    from scanrig import skin
    from scanrig.skeleton import bone_distances

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    end, rows = skin.nearest_ends(*bone_distances(vertices, joints), joints), np.arange(len(vertices))
    at_end = (end >= 0) & sample["is_body"]

    def torn(options=None):
        weights = skin_weights(vertices, sample["faces"], centers, radii, labels, joints, options=options)
        return int((at_end & (weights[rows, end] + weights[rows, np.asarray(PARENTS)[end]] < 0.5)).sum())

    mended = torn()
    left_alone = torn(skin.SkinOptions(protrusion_m=-1.0, worn_protrusion_m=-1.0))
    assert left_alone > 500 and mended < 0.15 * left_alone, (mended, left_alone)


def _worn(sample, where, push_m):
    """The fixed sample's skin inputs with the skin nearest some bones (where(first,
    last, t): bool, per vertex) pushed push_m farther from them, what was pushed, and
    which of it lies within worn_protrusion_m of the reach of the joints given."""
    from scanrig import skin
    from scanrig.skeleton import bone_distances, bone_segments

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    gap, t = bone_distances(vertices, joints)
    ends, first, last = bone_segments(joints)
    nearest, rows = gap.argmin(axis=1), np.arange(len(vertices))
    pushed = sample["is_body"] & where(first[nearest], last[nearest], t[rows, nearest])
    on_bone = ends[nearest, 0] + np.clip(t[rows, nearest], 0, 1)[:, None] * (ends[nearest, 1] - ends[nearest, 0])
    worn = np.where(pushed[:, None], vertices + push_m * (vertices - on_bone) / gap[rows, nearest][:, None], vertices)
    fixed = skin.plausible_labels(centers, radii, labels, joints)
    reach = skin.part_reach(centers, radii, fixed, skin.sphere_deformers(centers, fixed, joints), joints)
    slack = skin.reach_slack(skin._part_distances(bone_distances(worn, joints)[0], first, last), reach)
    return (worn, centers, radii, labels, joints), pushed, slack >= -skin.SkinOptions().worn_protrusion_m


def _off(sample, inputs, within, kept, options=None) -> int:
    """How many vertices of `within` carry under half their weight on the joints `kept`."""
    weights = skin_weights(inputs[0], sample["faces"], *inputs[1:], options=options)
    return int((weights[within][:, kept].sum(axis=1) < 0.5).sum())


def test_a_shoes_sole_and_heel_follow_the_foot(sample):
    """A shoe's sole and heel stand out from the foot's bones farther than a bare foot's
    skin: the skin nearest the foot's bone or past the end of the shin's, pushed 1.5 cm
    farther from the bones, follows the shin and the foot with at least half its
    weight where it lies within worn_protrusion_m of the foot's reach. Without that
    protrusion 44 of its vertices here follow the thigh or the hips (55 in the pose the
    sample takes without ../shared's clips), and with it none."""
    from scanrig.skin import ANKLES, SkinOptions

    def under_and_behind_the_ankles(first, last, t):
        return np.isin(first, ANKLES) | (np.isin(last, ANKLES) & (t >= 1))

    inputs, sole, near = _worn(sample, under_and_behind_the_ankles, 0.015)
    within = sole & near[:, ANKLES].any(axis=1)
    below_knees = [JOINT_INDEX[f"{side}_{name}"] for side in "lr" for name in ("knee", "ankle", "toe")]
    assert within.sum() > 300
    assert _off(sample, inputs, within, below_knees) == 0
    assert _off(sample, inputs, within, below_knees, SkinOptions(worn_protrusion_m=-1.0)) > 30


def test_hair_standing_out_from_the_head_follows_it(sample):
    """A hair bun or a hat stands out from the head farther than the bare head: the
    skin nearest the head's bone, pushed 6 cm farther from it, follows the head and the
    neck with at least half its weight where it lies within worn_protrusion_m of the
    head's reach. Without that protrusion 3,153 of its vertices here follow the chest
    or below (3,155 in the pose the sample takes without ../shared's clips), and with
    it none."""
    from scanrig.skin import SkinOptions

    head = JOINT_INDEX["head"]
    inputs, hair, near = _worn(sample, lambda first, last, t: (first == head) & (last < 0), 0.06)
    within = hair & near[:, head]
    kept = [head, JOINT_INDEX["neck"]]
    assert within.sum() > 300
    assert _off(sample, inputs, within, kept) == 0
    assert _off(sample, inputs, within, kept, SkinOptions(worn_protrusion_m=-1.0)) > 1000


def test_a_small_separate_piece_moves_as_one(sample):
    """A pouch hung on the belt over the hip joint (a separate 6 cm box) takes one set
    of weights for all its vertices: blended across it, it stretched between the hips
    and the thigh. The body's own weights stay as they were."""
    import trimesh

    from scanrig.skin import SkinOptions

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    hip = joints[JOINT_INDEX["r_hip"]]
    nearest = vertices[np.argmin(np.linalg.norm(vertices - hip, axis=1))]
    box = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    pouch = np.asarray(box.vertices) + nearest + 0.03 * (nearest - hip) / np.linalg.norm(nearest - hip)
    both = np.concatenate([vertices, pouch])
    faces = np.concatenate([sample["faces"], np.asarray(box.faces) + len(vertices)])

    def weights(options=None):
        return skin_weights(both, faces, centers, radii, labels, joints, options=options)

    rigid, blended = weights(), weights(SkinOptions(rigid_piece_size=0.0))
    assert np.ptp(rigid[len(vertices):], axis=0).max() < 1e-6
    assert np.ptp(blended[len(vertices):], axis=0).max() > 0.1
    assert np.allclose(rigid[:len(vertices)], blended[:len(vertices)])


def _fingertip_island(sample):
    """The fixed sample's skin weights, and a patch of its right hand's fingertips (the
    vertices within 2 cm of the end of the hand's virtual bone) made to follow the hips."""
    from scanrig.skeleton import bone_segments

    vertices, centers, radii, labels, joints = _skin_inputs(sample)
    weights = skin_weights(vertices, sample["faces"], centers, radii, labels, joints)
    ends, first, last = bone_segments(joints)
    tip = ends[(first == JOINT_INDEX["r_hand"]) & (last < 0)][0, 1]
    nearest = np.argmin(np.linalg.norm(vertices - tip, axis=1))
    patch = np.flatnonzero(np.linalg.norm(vertices - vertices[nearest], axis=1) < 0.02)
    stuck = weights.copy()
    stuck[patch] = 0.0
    stuck[patch, JOINT_INDEX["hips"]] = 1.0
    return vertices, joints, weights, stuck, patch


def test_fingers_that_follow_the_hips_take_their_arms_weights_again(sample):
    """Fingers resting on the thigh hold no spheres of their own, so they may follow
    the hips: such an island of a hand's skin takes the weights of the nearest skin
    over the mesh that follows the arm; the rest of the weights do not change."""
    from scanrig.skin import SUBTREE, limb_islands

    vertices, joints, weights, stuck, patch = _fingertip_island(sample)
    arm = SUBTREE[JOINT_INDEX["r_shoulder"]]
    assert len(patch) > 3 and weights[patch][:, arm].sum(axis=1).min() > 0.5
    mended = limb_islands(vertices, sample["faces"], stuck, joints)
    assert mended[patch][:, arm].sum(axis=1).min() > 0.5
    rest = np.setdiff1d(np.arange(len(vertices)), patch)
    assert np.array_equal(mended[rest], stuck[rest])
    assert np.allclose(mended.sum(axis=1), 1.0, atol=1e-5)


def test_an_island_by_the_other_hand_is_left_as_it_is(sample):
    """Clasped hands: where skin of the other arm lies near the island, its labels
    cannot be told apart, and the island keeps its weights."""
    from scanrig.skin import limb_islands

    vertices, joints, _, stuck, patch = _fingertip_island(sample)
    centre = vertices[patch].mean(axis=0)
    around = np.linalg.norm(vertices - centre, axis=1)
    other_hand = np.flatnonzero((around > 0.04) & (around < 0.06))
    stuck[other_hand] = 0.0
    stuck[other_hand, JOINT_INDEX["l_shoulder"]] = 1.0
    mended = limb_islands(vertices, sample["faces"], stuck, joints)
    assert np.array_equal(mended[patch], stuck[patch])
