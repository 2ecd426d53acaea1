"""The segmentation network and its SDF-aware graph, on hand-made clouds."""
import numpy as np
import pytest

from scanrig.segment import (OVERLAP, SegmentConfig, build_graph, farthest_points,
                             graph_tensors, normalise, overlap_neighbours, segment_loss)

torch = pytest.importorskip("torch")


def test_overlap_grouping_never_joins_touching_limbs():
    # an "arm" and a "torso": two rows of 1 cm spheres, 4 cm apart along a line, and the
    # rows 2 * OVERLAP * 2 cm + 1 cm apart: the spheres of one row never reach the other
    spacing, radius = 0.03, 0.01
    gap = OVERLAP * 2 * radius + 0.01
    arm = np.column_stack([np.arange(10) * spacing, np.zeros(10), np.zeros(10)])
    torso = arm + [0.0, gap, 0.0]
    points = np.vstack([arm, torso])
    radii = np.full(20, radius)
    neighbours = overlap_neighbours(points, radii, points, radii, k=4)
    side = np.arange(20) >= 10
    assert (side[neighbours] == side[:, None]).all()
    # each point groups with itself first, then its row neighbours (3 cm < 2 x 2 x 1 cm)
    assert (neighbours[:, 0] == np.arange(20)).all()
    assert set(neighbours[3, 1:3]) == {2, 4}


def test_lonely_point_repeats_itself():
    points = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.01, 0, 0]])
    radii = np.full(3, 0.01)
    neighbours = overlap_neighbours(points, radii, points[:1], radii[:1], k=3)
    assert neighbours.tolist() == [[0, 0, 0]]


def test_farthest_points_spread_and_distinct():
    rng = np.random.default_rng(0)
    points = rng.uniform(size=(500, 3))
    chosen = farthest_points(points, 50)
    assert len(set(chosen.tolist())) == 50
    d = np.linalg.norm(points[chosen][:, None] - points[chosen][None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.05  # well spread: random picks would come much closer


def _cloud(n=700, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3)) * [0.15, 0.5, 0.1]
    return points, rng.uniform(0.01, 0.04, n)


def test_network_shapes_and_loss():
    config = SegmentConfig(points=700, stage_points=(128, 32), widths=(16, 32), embed=8, head=16, blocks=1)
    points, radii = _cloud()
    graph = build_graph(points, radii, config)
    assert graph.sample[0].shape == (128,) and graph.neighbours[0].shape == (128, 12)
    assert graph.sample[1].max() < 128 and graph.neighbours[1].max() < 128
    assert np.allclose(graph.up_weight[0].sum(1), 1)
    import dataclasses

    from scanrig.nets import PointMLPSegmenter

    net = PointMLPSegmenter(**dataclasses.asdict(config))
    x = torch.from_numpy(np.stack([normalise(points, radii)] * 2))
    logits, attention, offset = net(x, graph_tensors([graph, graph]))
    assert logits.shape == (2, 21, 700) and attention.shape == (2, 700) and offset.shape == (2, 3, 700)
    assert float(attention.detach().min()) >= 0 and float(attention.detach().max()) <= 1
    labels = torch.randint(0, 21, (2, 700))
    loss = segment_loss(logits, attention, offset, labels, torch.rand(2, 700), torch.zeros(2, 3, 700))
    loss.backward()
    assert np.isfinite(loss.item())


def test_graph_is_invariant_to_rotation_and_scale():
    from scipy.spatial.transform import Rotation

    config = SegmentConfig()
    points, radii = _cloud(2048, seed=1)
    rotation = Rotation.from_euler("xyz", [30, 70, -20], degrees=True).as_matrix()
    a = build_graph(points, radii, config)
    b = build_graph(points @ rotation.T + 5.0, radii, config)
    for x, y in zip(a.arrays().values(), b.arrays().values()):
        assert np.allclose(x, y, atol=1e-5)


def test_mirror_averaging_makes_the_prediction_mirror_equivariant():
    from scanrig.segment import shipped_model
    from scanrig.skeleton import MIRROR

    points, radii = _cloud(1500, seed=3)
    model = shipped_model()
    flip = np.array([-1.0, 1.0, 1.0])
    a, b = model.predict(points, radii), model.predict(points * flip, radii)
    assert np.allclose(b.probabilities, a.probabilities[:, list(MIRROR)], atol=1e-5)
    assert np.allclose(b.attention, a.attention, atol=1e-5)
    assert np.allclose(b.votes, a.votes * flip, atol=1e-5)
    plain = model.predict(points, radii, mirror=False)
    assert not np.allclose(plain.probabilities, a.probabilities, atol=1e-3)


def test_a_rig_builds_its_clouds_graph_once(body, monkeypatch):
    """Every frame the pipeline segments in (the first, the turned-round one, ...) shares
    the cloud's one graph: it depends on distances and radii only. (The orientation
    stage answers 'seen from behind', so that the frame search reads other frames.)"""
    import scanrig
    from scanrig import pipeline, segment
    from scanrig.orient import Orientation

    behind = Orientation(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0]))
    monkeypatch.setattr(pipeline, "estimate_orientation", lambda cloud, up=None: behind)

    built, segmented = [], []
    real_build, real_predict = segment.build_graph, segment.SegmentModel.predict
    monkeypatch.setattr(segment, "build_graph", lambda *a, **k: built.append(1) or real_build(*a, **k))
    monkeypatch.setattr(segment.SegmentModel, "predict",
                        lambda self, *a, **k: segmented.append(1) or real_predict(self, *a, **k))
    scanrig.rig(body, skin=False)
    assert len(segmented) >= 2 and len(built) == 1
