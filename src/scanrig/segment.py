"""Segmentation: the paper's PointMLP network on the canonical interior cloud.

Each point gets one of the 21 body-part labels and an attention score (how close it
lies to its joint). The grouping is SDF-aware: a sampled point's k = 12 neighbours are
chosen only among points whose spheres overlap it, so an arm resting on the torso
never shares a group with it.

The sampling and grouping indices (`Graph`) depend only on distances and radii, so they
are computed once per cloud, in numpy, before the network runs: training precomputes
them for every sample, and rotating or mirroring a cloud leaves them valid.

The network is defined in torch (`nets.PointMLPSegmenter`); rigging runs its ONNX
export.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import softmax

from .geometry import volume_centroid
from .skeleton import MIRROR

WEIGHTS = Path(__file__).parent / "weights" / "segment.pt"
# Our packing keeps sphere centres at least 0.85 x (r_i + r_j) apart, so strict overlap
# (the paper's rule) leaves most points with no neighbour at all; spheres grown by 2x
# give a median of 6 of the 12 (the rest repeat the centre) and still never reach
# across a skin-to-skin contact wider than about the two radii.
OVERLAP = 2.0


@dataclasses.dataclass
class SegmentConfig:
    """Hyper-parameters, saved with the weights."""
    points: int = 2048          # training clouds are cut or padded to this many points
    stage_points: tuple = (512, 128)
    k: int = 12
    embed: int = 32
    widths: tuple = (64, 128)
    blocks: int = 3             # residual blocks before and after each aggregation
    head: int = 64
    dropout: float = 0.3

    @classmethod
    def from_dict(cls, saved: dict) -> "SegmentConfig":
        """The config as saved with the weights (JSON: its tuples came back as lists)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()})


# ---------------------------------------------------------------- the graph (numpy)

@dataclasses.dataclass
class Graph:
    """Sampling, grouping and interpolation indices of one cloud.

    sample : per stage, (s,) int, indices into the previous level's points
    neighbours : per stage, (s, k) int, indices into the previous level's points
    up_index, up_weight : per stage, (n_prev, 3) int / float32: the 3 nearest points
        of this stage for each point of the previous level, inverse-distance weighted
    """
    sample: list
    neighbours: list
    up_index: list
    up_weight: list

    def arrays(self) -> dict:
        out = {}
        for s in range(len(self.sample)):
            out[f"sample{s}"], out[f"neighbours{s}"] = self.sample[s], self.neighbours[s]
            out[f"up_index{s}"], out[f"up_weight{s}"] = self.up_index[s], self.up_weight[s]
        return out

    @classmethod
    def from_arrays(cls, arrays: dict, stages: int) -> "Graph":
        return cls(*[[arrays[f"{name}{s}"] for s in range(stages)]
                     for name in ("sample", "neighbours", "up_index", "up_weight")])


def farthest_points(points, count: int) -> np.ndarray:
    """(count,) int: farthest-point sampling, from the point farthest from the mean."""
    count = min(count, len(points))
    chosen = np.empty(count, np.int64)
    chosen[0] = np.argmax(((points - points.mean(0)) ** 2).sum(1))
    distance = ((points - points[chosen[0]]) ** 2).sum(1)
    for i in range(1, count):
        chosen[i] = np.argmax(distance)
        np.minimum(distance, ((points - points[chosen[i]]) ** 2).sum(1), out=distance)
    return chosen


def overlap_neighbours(points, radii, centres, centre_radii, k: int, slack: float = 0.0) -> np.ndarray:
    """(s, k) int: for each centre, its k nearest points whose dilated spheres overlap
    the centre's (distance < OVERLAP x (r_i + r_j) + slack), nearest first; a centre
    with fewer such points repeats its nearest (itself, when it is one of the points)."""
    tree = cKDTree(points)
    distance, index = tree.query(centres, k=min(4 * k, len(points)), workers=1)
    overlap = distance < OVERLAP * (centre_radii[:, None] + radii[index]) + slack
    overlap[:, 0] = True  # the nearest point always counts (the centre itself)
    # stable sort keeps the distance order among the overlapping ones
    order = np.argsort(~overlap, axis=1, kind="stable")[:, :k]
    kept = np.take_along_axis(index, order, axis=1)
    valid = np.take_along_axis(overlap, order, axis=1)
    return np.where(valid, kept, kept[:, :1])


def interpolation(coarse, fine):
    """(n_fine, 3) int and (n_fine, 3) float32: the 3 nearest coarse points of each fine
    point and their normalised inverse-distance weights."""
    distance, index = cKDTree(coarse).query(fine, k=3, workers=1)
    weight = 1.0 / np.maximum(distance, 1e-8)
    return index.astype(np.int64), (weight / weight.sum(1, keepdims=True)).astype(np.float32)


def build_graph(points, radii, config: SegmentConfig) -> Graph:
    """The graph of a cloud: points (n, 3) in any frame (metres), radii (n,)."""
    graph = Graph([], [], [], [])
    level_points, level_radii = points, radii
    for stage, count in enumerate(config.stage_points):
        sample = farthest_points(level_points, count)
        centres, centre_radii = level_points[sample], level_radii[sample]
        # past the first stage the sampled points lie farther apart than their spheres
        # reach; dilate them by the level's spacing so that a limb still forms groups
        slack = 0.0 if stage == 0 else float(np.median(
            cKDTree(level_points).query(level_points, k=2, workers=1)[0][:, 1]))
        graph.sample.append(sample)
        graph.neighbours.append(overlap_neighbours(level_points, level_radii, centres, centre_radii,
                                                   config.k, slack))
        index, weight = interpolation(centres, level_points)
        graph.up_index.append(index)
        graph.up_weight.append(weight)
        level_points, level_radii = centres, centre_radii
    return graph


def normalise(canonical, radii, return_height: bool = False):
    """(n, 4) float32 network input: canonical points (metres) centred on their volume
    centroid and divided by the body's height along up, with the radii likewise (and
    that height, metres, when asked)."""
    centre = volume_centroid(canonical, radii)
    height = float(np.ptp(canonical[:, 1]) + 2 * np.median(radii))
    x = np.column_stack([(canonical - centre) / height, radii / height]).astype(np.float32)
    return (x, height) if return_height else x


# ---------------------------------------------------------------- the network (torch, for training)

def segment_loss(logits, attention, offset, labels, attention_target, offset_target,
                 attention_weight: float = 1.0, offset_weight: float = 1.0):
    """The paper's loss, multi-margin on the labels + w x MSE on the attention, plus
    ours: L1 on the offsets to the joints, weighted by the attention target (the points
    near a joint are the ones that vote for it).

    The attention target is 1 / (1 + d / 5 cm), d the distance to the nearest true
    joint: 1 at a joint, 0.5 at 5 cm, in [0, 1] like the sigmoid it fits. The paper's
    target is the raw inverse distance, some 8x larger, so its 0.015 weighs its MSE
    about as w = 1 weighs ours (0.015 x 8^2); with w = 0.015 on our scale the attention
    head barely learns (after 3 epochs no point passes 0.6).
    Offsets are in the network's input units (the body's height is 1).
    """
    import torch

    margin = torch.nn.functional.multi_margin_loss(
        logits.transpose(1, 2).reshape(-1, logits.shape[1]), labels.reshape(-1))
    mse = torch.nn.functional.mse_loss(attention, attention_target)
    l1 = ((offset - offset_target).abs().sum(dim=1) * attention_target).sum() / attention_target.sum()
    return margin + attention_weight * mse + offset_weight * l1


def graph_tensors(graphs: list) -> dict:
    """Stack the graphs of clouds of equal size into batched index tensors."""
    import torch

    keys = graphs[0].arrays().keys()
    return {key: torch.from_numpy(np.stack([g.arrays()[key] for g in graphs])) for key in keys}


# ---------------------------------------------------------------- inference

@dataclasses.dataclass
class Segmentation:
    """labels (n,) int, probabilities (n, 21) float, attention (n,) float in [0, 1],
    votes (n, 3) float: each point plus its predicted offset to its joint (metres)."""
    labels: np.ndarray
    probabilities: np.ndarray
    attention: np.ndarray
    votes: np.ndarray


class SegmentModel:
    """The trained network, loaded once, as a function of numpy arrays
    (`runtime.Network` for the shipped ONNX file, `nets.as_function` while training).

    config: its hyper-parameters; net: as nets.PointMLPSegmenter; template: (21, 3) the
    mean training skeleton (`template`), or None."""

    def __init__(self, config: SegmentConfig, net, template=None):
        self.config, self.net = config, net
        self.template = None if template is None else np.array(template)

    @classmethod
    def load(cls, checkpoint=WEIGHTS) -> "SegmentModel":
        """The network exported from `checkpoint` (nets.export_checkpoint)."""
        from .runtime import Network, exported

        net = Network(exported(checkpoint))
        config = SegmentConfig.from_dict(net.meta["config"])
        return cls(config, net, net.meta.get("template"))

    def predict(self, canonical, radii, mirror: bool = True, graph: Graph | None = None) -> Segmentation:
        """Labels and attention for a canonical cloud (n, 3) metres, radii (n,); graph:
        its build_graph (the same in any frame), built here if not given.

        With `mirror`, the cloud's mirror image (x -> -x) goes through the network in
        the same batch, and its answers, mirrored back (left and right labels
        swapped), are averaged in: the mirror is a body too, and has the same graph."""
        if graph is None:
            graph = build_graph(canonical, radii, self.config)
        x, height = normalise(canonical, radii, return_height=True)
        flip = np.array([-1.0, 1.0, 1.0, 1.0], np.float32)
        batch = np.stack([x, x * flip]) if mirror else x[None]
        graphs = {key: np.stack([value] * len(batch)) for key, value in graph.arrays().items()}
        logits, attention, offset = self.net(batch, graphs)   # (b, 21, n), (b, n), (b, 3, n)
        probabilities = softmax(logits.astype(np.float64), axis=1).transpose(0, 2, 1)  # (b, n, 21)
        offset = offset.astype(np.float64).transpose(0, 2, 1)                          # (b, n, 3)
        if mirror:
            probabilities = 0.5 * (probabilities[0] + probabilities[1][:, list(MIRROR)])
            offset = 0.5 * (offset[0] + offset[1] * flip[:3])
            attention = 0.5 * (attention[0] + attention[1])
        else:
            probabilities, offset, attention = probabilities[0], offset[0], attention[0]
        # no part reaches further than a quarter of the body from its joint
        length = np.linalg.norm(offset, axis=1, keepdims=True)
        votes = canonical + offset * np.minimum(1.0, 0.25 / np.maximum(length, 1e-9)) * height
        return Segmentation(probabilities.argmax(1), probabilities, attention, votes)


_MODEL = None


def shipped_model() -> SegmentModel:
    """The shipped network, loaded on first use."""
    global _MODEL
    if _MODEL is None:
        _MODEL = SegmentModel.load()
    return _MODEL


def segment(canonical, radii, model: SegmentModel | None = None, graph: Graph | None = None) -> Segmentation:
    """Labels and attention of a canonical cloud with the shipped weights (loaded once);
    graph: as SegmentModel.predict's."""
    return (model or shipped_model()).predict(canonical, radii, graph=graph)


def template() -> np.ndarray:
    """(21, 3): the mean training skeleton stored with the shipped weights, in units of
    the canonical cloud's extent along each axis (the template baseline's)."""
    return shipped_model().template
