"""The networks, defined once, in torch: training fits them and `export` writes each as
an ONNX file, which is what rigging runs (`runtime.Network`, on onnxruntime). Only
training and export import this module, so rigging never needs torch.

Point features are channels-first inside the networks, (batch, channels, points), as
torch's 1x1 convolutions take them; inputs and outputs are as each forward says.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from .runtime import META_KEY, exported
from .skeleton import N_JOINTS




def point_mlp(widths) -> nn.Sequential:
    """A shared MLP over points: per step a 1x1 convolution, batch norm and ReLU."""
    layers = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Conv1d(a, b, 1), nn.BatchNorm1d(b), nn.ReLU()]
    return nn.Sequential(*layers)


# ---------------------------------------------------------------- orientation

class UpNet(nn.Module):
    """PointNet: a shared MLP per point, max pooling, an MLP to the up vector (or, as
    the half-turn network, to the scores of the four half turns)."""

    def __init__(self, outputs: int = 3):
        super().__init__()
        self.points = point_mlp([4, 64, 128, 256])
        self.head = nn.Sequential(nn.Linear(256, 128), nn.BatchNorm1d(128), nn.ReLU(), nn.Linear(128, outputs))

    def forward(self, x):
        """x (b, n, 4) -> (b, outputs)."""
        return self.head(self.points(x.transpose(1, 2)).max(dim=2).values)


class EncoderLayer(nn.Module):
    """A pre-norm Transformer encoder layer (ReLU, no dropout; the parameter names of
    nn.TransformerEncoderLayer's)."""

    def __init__(self, dim: int, heads: int, mlp_dim: int):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(dim, mlp_dim), nn.Linear(mlp_dim, dim)

    def forward(self, x, queries: int | None = None):
        """x (b, t, d) -> (b, queries or t, d): only the first `queries` tokens updated."""
        h = self.norm1(x)
        q = h if queries is None else h[:, :queries]
        x = x[:, :q.shape[1]] + self.self_attn(q, h, h, need_weights=False)[0]
        return x + self.linear2(torch.relu(self.linear1(self.norm2(x))))


class Encoder(nn.Module):
    def __init__(self, *, dim: int, depth: int, heads: int, mlp_dim: int):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(dim, heads, mlp_dim) for _ in range(depth))

    def forward(self, x):
        """x (b, t, d) -> the class token (b, d): the last layer updates it alone."""
        for i, layer in enumerate(self.layers):
            x = layer(x, queries=1 if i == len(self.layers) - 1 else None)
        return x[:, 0]


class FacingViT(nn.Module):
    """The paper's facing network: per slice, patches -> tokens -> a Transformer -> a
    facing vector (x, z); an MLP merges the slices' vectors into one. Takes the
    fields of an orient.OrientConfig; those that only inference reads are ignored."""

    def __init__(self, *, slices: int, image: int, patch: int, dim: int, depth: int, heads: int, mlp_dim: int,
                 **_other):
        super().__init__()
        self.patch = patch
        tokens = (image // patch) ** 2
        self.embed = nn.Linear(patch * patch, dim)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.position = nn.Parameter(torch.randn(1, tokens + 1, dim) * 0.02)
        self.slice_position = nn.Parameter(torch.randn(1, slices, dim) * 0.02)
        self.encoder = Encoder(dim=dim, depth=depth, heads=heads, mlp_dim=mlp_dim)
        self.norm = nn.LayerNorm(dim)
        self.slice_head = nn.Linear(dim, 2)
        self.merge = nn.Sequential(nn.Linear(slices * (2 + dim), 128), nn.ReLU(), nn.Linear(128, 2))

    def forward(self, images):
        """images (b, k, h, w) -> merged (b, 2), per slice (b, k, 2)."""
        b, k, h, w = images.shape
        p = self.patch
        # (b k) (h/p w/p) (p p): non-overlapping patches as tokens
        patches = images.reshape(b * k, h // p, p, w // p, p).permute(0, 1, 3, 2, 4)
        tokens = self.embed(patches.reshape(b * k, -1, p * p))
        tokens = torch.cat([self.cls.expand(b * k, -1, -1), tokens], dim=1) + self.position
        encoded = self.norm(self.encoder(tokens)).reshape(b, k, -1) + self.slice_position
        per_slice = self.slice_head(encoded)
        merged = self.merge(torch.cat([per_slice, encoded], dim=2).reshape(b, -1))
        return merged, per_slice


# ---------------------------------------------------------------- segmentation

def conv(a: int, b: int, act: bool = True) -> nn.Sequential:
    layers = [nn.Conv1d(a, b, 1, bias=False), nn.BatchNorm1d(b)]
    return nn.Sequential(*layers, nn.ReLU()) if act else nn.Sequential(*layers)


def gather(features, index):
    """features (b, c, n), index (b, s, ...) -> (b, c, s, ...)."""
    b, c, _ = features.shape
    flat = index.reshape(b, 1, -1).expand(-1, c, -1)
    return features.gather(2, flat).reshape(b, c, *index.shape[1:])


class Residual(nn.Module):
    """PointMLP's residual point block: two 1x1 convolutions and a skip."""

    def __init__(self, width: int):
        super().__init__()
        self.body = nn.Sequential(conv(width, width), conv(width, width, act=False))

    def forward(self, x):
        return torch.relu(x + self.body(x))


class Stage(nn.Module):
    """Group (overlap-restricted kNN), geometric affine, residual blocks, max pool,
    residual blocks."""

    def __init__(self, width_in: int, width: int, blocks: int):
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(1, width_in, 1, 1))
        self.beta = nn.Parameter(torch.zeros(1, width_in, 1, 1))
        self.transfer = conv(2 * width_in, width)
        self.pre = nn.Sequential(*[Residual(width) for _ in range(blocks)])
        self.post = nn.Sequential(*[Residual(width) for _ in range(blocks)])

    def forward(self, features, sample, neighbours):
        """features (b, c, n); sample (b, s), neighbours (b, s, k) -> (b, width, s)."""
        b, c, _ = features.shape
        centre = gather(features, sample)                       # (b, c, s)
        offset = gather(features, neighbours) - centre[..., None]  # (b, c, s, k)
        # geometric affine module: offsets normalised by their spread per cloud
        std = offset.reshape(b, -1).std(dim=1).reshape(b, 1, 1, 1)
        offset = self.alpha * offset / (std + 1e-5) + self.beta
        x = torch.cat([offset, centre[..., None].expand_as(offset)], dim=1)
        s, k = neighbours.shape[1:]
        x = self.pre(self.transfer(x.reshape(b, 2 * c, s * k)))
        return self.post(x.reshape(b, -1, s, k).max(dim=3).values)


class Propagate(nn.Module):
    """Feature propagation: inverse-distance interpolation from the coarse points,
    concatenation with the fine level's features, FC + BN + ReLU, a residual block."""

    def __init__(self, coarse: int, fine: int, width: int):
        super().__init__()
        self.fuse = conv(coarse + fine, width)
        self.refine = Residual(width)

    def forward(self, coarse, fine, index, weight):
        """coarse (b, c, s), fine (b, f, n); index, weight (b, n, 3) -> (b, width, n)."""
        interpolated = (gather(coarse, index) * weight[:, None]).sum(dim=3)
        return self.refine(self.fuse(torch.cat([interpolated, fine], dim=1)))


class PointMLPSegmenter(nn.Module):
    """The paper's PointMLP: embedding, stages, feature propagation back to the points,
    the head, and three outputs (labels, attention, ours: the offset to the joint).
    Takes the fields of a segment.SegmentConfig; those of the graph are ignored."""

    def __init__(self, *, embed: int, widths, blocks: int, head: int, dropout: float, **_other):
        super().__init__()
        self.embed = conv(4, embed)
        levels = (embed, *widths)
        self.stages = nn.ModuleList(Stage(a, b, blocks) for a, b in zip(levels[:-1], levels[1:]))
        # propagate from the coarsest stage back to the input points
        self.propagate = nn.ModuleList()
        coarse = levels[-1]
        for s in reversed(range(len(widths))):
            out = head if s == 0 else levels[s]
            self.propagate.append(Propagate(coarse, levels[s], out))
            coarse = out
        self.head = nn.Sequential(conv(head, head), nn.Dropout(dropout), conv(head, head), nn.Dropout(dropout))
        self.labels = nn.Conv1d(head, N_JOINTS, 1)
        self.attention = nn.Conv1d(head, 1, 1)
        self.offset = nn.Conv1d(head, 3, 1)

    def forward(self, x, graph: dict):
        """x (b, n, 4); graph: the index tensors of segment.Graph.arrays, batched ->
        logits (b, 21, n), attention (b, n), offset (b, 3, n): from each point to its
        part's joint, input units."""
        levels = [self.embed(x.transpose(1, 2))]
        for s, stage in enumerate(self.stages):
            levels.append(stage(levels[-1], graph[f"sample{s}"], graph[f"neighbours{s}"]))
        features = levels[-1]
        for step, s in enumerate(reversed(range(len(self.stages)))):
            features = self.propagate[step](features, levels[s], graph[f"up_index{s}"], graph[f"up_weight{s}"])
        features = self.head(features)
        return self.labels(features), torch.sigmoid(self.attention(features))[:, 0], self.offset(features)


# ---------------------------------------------------------------- joint refinement

class RefineNet(nn.Module):
    """A shared MLP over the spheres near a joint, max pooling, the joint's context
    appended, an MLP to the joint's offset."""

    def __init__(self, *, point_features: int, context_features: int):
        super().__init__()
        self.points = point_mlp([point_features, 64, 128, 256])
        self.head = nn.Sequential(nn.Linear(256 + context_features, 256), nn.BatchNorm1d(256), nn.ReLU(),
                                  nn.Linear(256, 128), nn.BatchNorm1d(128), nn.ReLU(),
                                  nn.Linear(128, 3))

    def forward(self, points, context):
        """points (b, m, f), context (b, c) -> (b, 3) offsets, refine.UNIT_M."""
        pooled = self.points(points.transpose(1, 2)).max(dim=2).values
        return self.head(torch.cat([pooled, context], dim=1))


# ---------------------------------------------------------------- small models

class Standardised(nn.Module):
    """`net` (the skin model, the skeleton-frame model: a small MLP) over features
    standardised by its training set's mean and std, kept as buffers, so that its
    export takes the raw features."""

    def __init__(self, net: nn.Module, mean, std):
        super().__init__()
        self.net = net
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, features):
        """features (b, f) -> (b, outputs)."""
        return self.net((features - self.mean) / self.std)


# ---------------------------------------------------------------- export

def as_function(net: nn.Module):
    """`net` in eval mode as runtime.Network runs its export: numpy arrays in (a dict
    for a dict argument), numpy arrays out; for evaluating a network while it trains."""
    import numpy as np

    def tensor(a):
        a = np.asarray(a)
        return torch.from_numpy(np.ascontiguousarray(a, np.int64 if a.dtype.kind in "iu" else np.float32))

    def run(*arrays):
        net.eval()
        with torch.no_grad():
            out = net(*({k: tensor(v) for k, v in a.items()} if isinstance(a, dict) else tensor(a) for a in arrays))
        return tuple(o.numpy() for o in out) if isinstance(out, tuple) else out.numpy()

    return run


def export(net: nn.Module, path, inputs: dict, outputs: list, *, dynamic: dict, meta: dict | None = None) -> Path:
    """Write `net` (eval mode) as a self-contained ONNX file at `path` (atomically).

    inputs: name -> an example array (the example's shapes, but for the `dynamic`
    axes, are fixed in the file); outputs: their names; dynamic: input name -> {axis:
    name} of the axes that may vary (e.g. the batch); meta: JSON-able facts kept in the
    file's metadata under META_KEY (`runtime.Network.meta` reads them back). Axes
    given the same name are the same size. An input may be a dict of arrays (a
    keyword argument); its entries become inputs by their keys, their `dynamic` axes
    left to the exporter to relate."""
    import logging
    import warnings

    import onnx

    from .io import atomic_write

    # the exporter's own notes (ops it skips, deprecations inside torch) are not ours
    for logger in ("torch.onnx", "onnxscript", "onnx_ir"):
        logging.getLogger(logger).setLevel(logging.ERROR)
    net.eval()
    args, kwargs, names, shapes, dims = (), {}, [], {}, {}
    for name, value in inputs.items():
        if isinstance(value, dict):  # a dict argument: one input per entry
            kwargs[name] = {key: torch.as_tensor(v) for key, v in value.items()}
            names += list(value)
            shapes[name] = {key: {a: torch.export.Dim.AUTO for a in dynamic.get(key, {})} for key in value}
        else:
            args += (torch.as_tensor(value),)
            names.append(name)
            shapes[name] = {a: dims.setdefault(label, torch.export.Dim(label)) for a, label in dynamic.get(name, {}).items()}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(net, args, kwargs=kwargs or None, input_names=names, output_names=outputs,
                                    dynamic_shapes=shapes, dynamo=True, optimize=True, verbose=False)
    model = program.model_proto
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta or {})
    onnx.checker.check_model(model)
    path = Path(path)
    with atomic_write(path, "wb") as file:
        file.write(model.SerializeToString())
    return path


def export_checkpoint(checkpoint) -> list:
    """Write the ONNX files of a `scanrig train` checkpoint (orient, segment or refine)
    beside it; each file's metadata holds the hyper-parameters and the checkpoint's
    SHA-256 (the test that the shipped files match the shipped checkpoints reads it).
    Returns the paths written."""
    import dataclasses
    import hashlib

    import numpy as np

    from .orient import HALF_TURNS, OrientConfig
    from .refine import CONTEXT_FEATURES, NEIGHBOURS, POINT_FEATURES
    from .segment import SegmentConfig, build_graph, normalise

    checkpoint = Path(checkpoint)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    written = []
    rng = np.random.default_rng(0)
    if "facing" in state:
        config = OrientConfig(**state["config"])
        meta = {"config": dataclasses.asdict(config), "checkpoint_sha256": digest}
        for name in ("up", "facing", "refine", "flip"):
            if name not in state:  # (weights from before the half-turn check lack it)
                continue
            path = exported(checkpoint, name)
            if name == "facing":
                net = FacingViT(**dataclasses.asdict(config))
                images = np.zeros((config.facing_turns, config.slices, config.image, config.image), np.float32)
                example, dynamic, outputs = {"images": images}, {"images": {0: "batch"}}, ["merged", "per_slice"]
            else:
                net = UpNet(len(HALF_TURNS) if name == "flip" else 3)  # the half turns' scores, or a vector
                example = {"x": rng.normal(size=(2, config.up_points, 4)).astype(np.float32)}
                dynamic, outputs = {"x": {0: "batch", 1: "points"}}, ["y"]
            net.load_state_dict(state[name])
            written.append(export(net, path, example, outputs, dynamic=dynamic, meta=meta))
    elif "config" in state:
        config = SegmentConfig.from_dict(state["config"])
        net = PointMLPSegmenter(**dataclasses.asdict(config))
        net.load_state_dict(state["net"])
        points = rng.normal(size=(3000, 3)) * [0.2, 0.8, 0.1]
        radii = rng.uniform(0.01, 0.05, len(points))
        graph = {key: np.stack([value] * 2) for key, value in build_graph(points, radii, config).arrays().items()}
        x = np.stack([normalise(points, radii)] * 2)
        meta = {"config": dataclasses.asdict(config), "template": state.get("template"), "checkpoint_sha256": digest}
        written.append(export(net, exported(checkpoint), {"x": x, "graph": graph}, ["logits", "attention", "offset"],
                              dynamic={"x": {0: "batch", 1: "points"}, **{key: {0: "batch", 1: "size"} for key in graph}},
                              meta=meta))
    else:
        net = RefineNet(point_features=POINT_FEATURES, context_features=CONTEXT_FEATURES)
        net.load_state_dict(state["net"])
        example = {"points": rng.normal(size=(42, NEIGHBOURS, POINT_FEATURES)).astype(np.float32),
                   "context": rng.normal(size=(42, CONTEXT_FEATURES)).astype(np.float32)}
        written.append(export(net, exported(checkpoint), example, ["offset"],
                              dynamic={"points": {0: "batch", 1: "neighbours"}, "context": {0: "batch"}},
                              meta={"checkpoint_sha256": digest}))
    return written


if __name__ == "__main__":
    import sys

    for argument in sys.argv[1:]:
        for written in export_checkpoint(argument):
            print(written)
