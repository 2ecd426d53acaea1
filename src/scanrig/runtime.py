"""The shipped networks at inference, in numpy: rigging a scan never imports torch.

Training defines the networks in torch (`orient.build_models`, `segment.build_model`);
importing torch alone takes 1.0-1.5 s on 2 cores, a third of the `scanrig rig`
command's budget, for forward passes that take 0.1 s. So the functions here compute
the same forward passes (eval mode: batch norm folded into the layer before it,
dropout off) from the torch state dicts, and `read_checkpoint` reads the `.pt` files
without torch. tests/test_runtime.py checks every network against torch.

Features are channels-last here, (batch, points, channels), so every 1x1 convolution
is one matrix product. Each network splits its batch over the cores (`in_parallel`).
"""
from __future__ import annotations

import collections
import functools
import os
import pickle
import zipfile
from concurrent.futures import ThreadPoolExecutor

import numpy as np

BN_EPS = 1e-5   # torch's BatchNorm and LayerNorm default
_STORAGE_DTYPES = {"FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
                   "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
                   "ByteStorage": np.uint8, "CharStorage": np.int8, "BoolStorage": np.bool_}


# ---------------------------------------------------------------- reading .pt files

def read_checkpoint(path) -> dict:
    """A `torch.save` file (zip format) as plain Python, every tensor a numpy array.

    Only dicts, lists, numbers, strings and tensors are allowed in: unlike
    `torch.load(weights_only=False)` nothing in the file can run code."""
    with zipfile.ZipFile(path) as archive:
        pickled = next((name for name in archive.namelist() if name.rsplit("/", 1)[-1] == "data.pkl"), None)
        if pickled is None:
            raise ValueError(f"{path}: not a torch checkpoint (no data.pkl)")
        root = pickled[: -len("data.pkl")]
        if archive.read(root + "byteorder").decode().strip() != "little":
            raise ValueError(f"{path}: a big-endian checkpoint")
        with archive.open(pickled) as file:
            return _Unpickler(file, archive, root).load()


def _rebuild_tensor(storage, offset, size, stride, requires_grad=False, hooks=None, metadata=None):
    itemsize = storage.dtype.itemsize
    return np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size),
                                           strides=tuple(s * itemsize for s in stride)).copy()


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, archive, root):
        super().__init__(file)
        self.archive, self.root = archive, root

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if module == "torch" and name in _STORAGE_DTYPES:
            return np.dtype(_STORAGE_DTYPES[name])
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        raise pickle.UnpicklingError(f"a weights file may not hold {module}.{name}")

    def persistent_load(self, pid):
        kind, dtype, key, _location, numel = pid  # ('storage', dtype, key, 'cpu', numel)
        data = self.archive.read(f"{self.root}data/{key}")
        return np.frombuffer(data, dtype=dtype, count=numel)


def as_numpy(state_dict) -> dict:
    """A torch state dict (tensors) as numpy arrays, for the networks here."""
    return {key: value.detach().cpu().numpy() for key, value in state_dict.items()}


# ---------------------------------------------------------------- parallelism

@functools.lru_cache(maxsize=1)
def _threads():
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController(), ThreadPoolExecutor(os.cpu_count() or 1)


def in_parallel(function, *arrays):
    """function(*arrays), the arrays' leading (batch) axis split over as many threads
    as BLAS may use, each part with BLAS on one thread; the outputs (an array or a
    tuple of arrays) joined back along the batch.

    numpy multiplies a stack of small matrices (the attention's) and applies its
    element-wise steps on one core; split by batch, the whole forward pass uses all of
    them (the ViT on 2 cores: 28 -> 14 ms). BLAS stays on one thread even for a batch
    of one: its idle threads spin for a while after each call, and took a core from
    ours (the facing stage after the up network: 25 -> 43 ms). A batch worker that
    limits BLAS to one thread (`cluster.limit_threads`) gets no split."""
    controller, pool = _threads()
    threads = min(len(arrays[0]), max((lib.num_threads for lib in controller.lib_controllers), default=1))
    with controller.limit(limits=1):
        if threads <= 1:
            return function(*arrays)
        parts = [np.array_split(a, threads) for a in arrays]
        results = list(pool.map(function, *parts))
    if isinstance(results[0], tuple):
        return tuple(np.concatenate(r) for r in zip(*results))
    return np.concatenate(results)


# ---------------------------------------------------------------- layers

def dense(state, prefix, norm=None):
    """(W (in, out), b (out,)) float32 of a Linear or 1x1 Conv1d `prefix`, with the
    BatchNorm `norm` that follows it (if any) folded in."""
    weight = state[f"{prefix}.weight"]
    weight = weight.reshape(weight.shape[0], -1).astype(np.float64)
    bias = state.get(f"{prefix}.bias", np.zeros(len(weight))).astype(np.float64)
    if norm is not None:
        scale = state[f"{norm}.weight"] / np.sqrt(state[f"{norm}.running_var"] + BN_EPS)
        weight = weight * scale[:, None]
        bias = (bias - state[f"{norm}.running_mean"]) * scale + state[f"{norm}.bias"]
    return weight.T.astype(np.float32), bias.astype(np.float32)


def apply(layer, x, relu: bool = False):
    """x (..., in) -> (..., out): the layer, then a ReLU if asked (in place: the
    arrays are large and fresh)."""
    weight, bias = layer
    # one matrix product over all rows (numpy would loop over the leading axes)
    y = (x.reshape(-1, x.shape[-1]) @ weight).reshape(*x.shape[:-1], -1)
    y += bias
    return np.maximum(y, 0.0, out=y) if relu else y


def standardise(x):
    """LayerNorm without its affine part (folded into the next layer: `after_norm`)."""
    centred = x - x.mean(-1, keepdims=True)
    centred /= np.sqrt((centred * centred).mean(-1, keepdims=True) + BN_EPS)
    return centred


def after_norm(state, norm, layer, scale: float = 1.0):
    """A layer (W, b) fed by the LayerNorm `norm`, with the norm's affine part (and a
    factor `scale`) folded in, to take `standardise`d input."""
    weight, bias = layer
    gain, shift = state[f"{norm}.weight"].astype(np.float64), state[f"{norm}.bias"].astype(np.float64)
    return ((weight * gain[:, None] * scale).astype(np.float32),
            ((bias + shift @ weight) * scale).astype(np.float32))


def softmax(x, axis=-1):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def gather(features, index):
    """features (b, n, c), index (b, ...) int -> (b, ..., c)."""
    batch = np.arange(len(features)).reshape(-1, *([1] * (index.ndim - 1)))
    return features[batch, index]


# ---------------------------------------------------------------- orientation networks

def mlp(arrays: dict, features: np.ndarray) -> np.ndarray:
    """A ReLU MLP over standardised features, as saved by train._save_mlp: arrays
    `mean`, `std` and per layer `w<i>` (in, out) and `b<i>`."""
    h = (features - arrays["mean"]) / arrays["std"]
    layers = sorted((k[1:] for k in arrays if k.startswith("w")), key=int)
    for i, name in enumerate(layers):
        h = h @ arrays["w" + name] + arrays["b" + name]
        if i < len(layers) - 1:
            np.maximum(h, 0.0, out=h)
    return h


class PointNet:
    """`orient.build_models`' UpNet: a shared MLP per point, max pooling, an MLP head."""

    def __init__(self, state):
        self.points = [dense(state, f"points.{i}", f"points.{i + 1}") for i in (0, 3, 6)]
        self.hidden = dense(state, "head.0", "head.1")
        self.out = dense(state, "head.3")

    def __call__(self, x):
        """x (b, n, 4) float32 -> (b, outputs)."""
        return in_parallel(self._forward, x)

    def _forward(self, x):
        for layer in self.points:
            x = apply(layer, x, relu=True)
        return apply(self.out, apply(self.hidden, x.max(axis=1), relu=True))


class JointRefiner:
    """`refine.build_net`: a shared MLP per point, max pooling, the joint's context
    appended, an MLP to the joint's offset."""

    def __init__(self, state):
        self.points = [dense(state, f"points.{i}", f"points.{i + 1}") for i in (0, 3, 6)]
        self.head = [dense(state, "head.0", "head.1"), dense(state, "head.3", "head.4")]
        self.out = dense(state, "head.6")

    def __call__(self, points, context):
        """points (b, m, f), context (b, c) float32 -> (b, 3)."""
        return in_parallel(self._forward, points, context)

    def _forward(self, x, context):
        for layer in self.points:
            x = apply(layer, x, relu=True)
        x = np.concatenate([x.max(axis=1), context], axis=1)
        for layer in self.head:
            x = apply(layer, x, relu=True)
        return apply(self.out, x)


class FacingViT:
    """`orient.build_models`' FacingViT: per slice, patches -> tokens -> a pre-norm
    Transformer encoder -> a facing vector (x, z); an MLP merges the slices'."""

    def __init__(self, state, config):
        self.config, self.state = config, state
        self.embed = dense(state, "embed")
        self.layers = []
        d = config.dim
        for i in range(config.depth):
            name = f"encoder.layers.{i}"
            # the in-projection stacks the query's, key's and value's weights; the
            # attention's 1 / sqrt(d_head) goes into the query's
            weight = state[f"{name}.self_attn.in_proj_weight"].T.astype(np.float64)
            bias = state[f"{name}.self_attn.in_proj_bias"].astype(np.float64)
            q = after_norm(state, f"{name}.norm1", (weight[:, :d], bias[:d]), 1 / np.sqrt(d // config.heads))
            kv = after_norm(state, f"{name}.norm1", (weight[:, d:], bias[d:]))
            self.layers.append({
                "q": q, "kv": kv, "qkv": (np.hstack([q[0], kv[0]]), np.concatenate([q[1], kv[1]])),
                "out": dense(state, f"{name}.self_attn.out_proj"),
                "linear1": after_norm(state, f"{name}.norm2", dense(state, f"{name}.linear1")),
                "linear2": dense(state, f"{name}.linear2")})
        self.norm = (state["norm.weight"], state["norm.bias"])
        self.slice_head = dense(state, "slice_head")
        self.merge = [dense(state, "merge.0"), dense(state, "merge.2")]

    def _attention(self, layer, x, queries):
        """Multi-head self-attention of standardised tokens x (b, t, d), for the first
        `queries` of them (all but in the last layer, where only the class token's row
        is used)."""
        b, t, d = x.shape
        heads = self.config.heads
        if queries == t:  # one product for the three
            q, k, v = np.split(apply(layer["qkv"], x), 3, axis=-1)
        else:
            q, (k, v) = apply(layer["q"], x[:, :queries]), np.split(apply(layer["kv"], x), 2, axis=-1)
        # (b, t, (heads d_head)) -> (b, heads, t, d_head)
        q, k, v = (a.reshape(b, -1, heads, d // heads).transpose(0, 2, 1, 3) for a in (q, k, v))
        scores = q @ k.transpose(0, 1, 3, 2)
        # softmax in place (these are the network's largest arrays), normalised after
        # the product with the values, on the smaller array
        scores -= scores.max(-1, keepdims=True)
        np.exp(scores, out=scores)
        out = (scores @ v) / scores.sum(-1, keepdims=True)
        return apply(layer["out"], out.transpose(0, 2, 1, 3).reshape(b, queries, d))

    def __call__(self, images):
        """images (b, k, h, w) float32 -> merged (b, 2), per slice (b, k, 2)."""
        return in_parallel(self._forward, images)

    def _forward(self, images):
        c, s = self.config, self.state
        b, k, h, w = images.shape
        p = c.patch
        # (b k) (h/p w/p) (p p): non-overlapping patches as tokens
        patches = images.reshape(b * k, h // p, p, w // p, p).transpose(0, 1, 3, 2, 4).reshape(b * k, -1, p * p)
        tokens = apply(self.embed, patches)
        x = np.concatenate([np.broadcast_to(s["cls"], (b * k, 1, c.dim)), tokens], axis=1) + s["position"]
        for i, layer in enumerate(self.layers):
            # the output is the class token's: the last layer need not update the others
            queries = 1 if i == len(self.layers) - 1 else x.shape[1]
            x = x[:, :queries] + self._attention(layer, standardise(x), queries)
            x = x + apply(layer["linear2"], apply(layer["linear1"], standardise(x), relu=True))
        gain, shift = self.norm
        encoded = (standardise(x[:, 0]) * gain + shift).reshape(b, k, c.dim) + s["slice_position"]
        per_slice = apply(self.slice_head, encoded)
        merged = np.concatenate([per_slice, encoded], axis=2).reshape(b, -1)
        return apply(self.merge[1], apply(self.merge[0], merged, relu=True)), per_slice


# ---------------------------------------------------------------- segmentation network

class _Residual:
    def __init__(self, state, prefix):
        self.first = dense(state, f"{prefix}.body.0.0", f"{prefix}.body.0.1")
        self.second = dense(state, f"{prefix}.body.1.0", f"{prefix}.body.1.1")

    def __call__(self, x):
        y = apply(self.second, apply(self.first, x, relu=True))
        y += x
        return np.maximum(y, 0.0, out=y)


class PointMLP:
    """`segment.build_model`'s PointMLPSegmenter: embedding, stages (overlap-restricted
    groups, geometric affine, residual blocks, max pool, residual blocks), feature
    propagation back to the points, the head, and three outputs."""

    def __init__(self, state, config):
        conv = lambda prefix: dense(state, f"{prefix}.0", f"{prefix}.1")  # noqa: E731
        self.embed = conv("embed")
        self.stages = [{"alpha": state[f"stages.{i}.alpha"].reshape(-1),
                        "beta": state[f"stages.{i}.beta"].reshape(-1),
                        "transfer": conv(f"stages.{i}.transfer"),
                        "pre": [_Residual(state, f"stages.{i}.pre.{j}") for j in range(config.blocks)],
                        "post": [_Residual(state, f"stages.{i}.post.{j}") for j in range(config.blocks)]}
                       for i in range(len(config.widths))]
        self.propagate = [(conv(f"propagate.{i}.fuse"), _Residual(state, f"propagate.{i}.refine"))
                          for i in range(len(config.widths))]
        self.head = [conv("head.0"), conv("head.2")]
        self.outputs = [dense(state, name) for name in ("labels", "attention", "offset")]

    @staticmethod
    def _stage(stage, features, sample, neighbours):
        b = len(features)
        centre = gather(features, sample)                       # (b, s, c)
        offset = gather(features, neighbours) - centre[:, :, None]  # (b, s, k, c)
        # geometric affine module: offsets normalised by their spread per cloud (torch's
        # std is the unbiased one)
        std = offset.reshape(b, -1).std(axis=1, ddof=1).reshape(b, 1, 1, 1)
        offset = stage["alpha"] * offset / (std + 1e-5) + stage["beta"]
        x = apply(stage["transfer"], np.concatenate([offset, np.broadcast_to(centre[:, :, None], offset.shape)],
                                                    axis=-1), relu=True)
        for block in stage["pre"]:
            x = block(x)
        x = x.max(axis=2)
        for block in stage["post"]:
            x = block(x)
        return x

    def __call__(self, x, graph):
        """x (b, n, 4) float32; graph: dict of (b, ...) index arrays (Graph.arrays,
        stacked) -> logits (b, n, 21), attention (b, n), offset (b, n, 3)."""
        keys = list(graph)
        return in_parallel(lambda x, *arrays: self._forward(x, dict(zip(keys, arrays))), x,
                           *(graph[key] for key in keys))

    def _forward(self, x, graph):
        levels = [apply(self.embed, x, relu=True)]
        for s, stage in enumerate(self.stages):
            levels.append(self._stage(stage, levels[-1], graph[f"sample{s}"], graph[f"neighbours{s}"]))
        features = levels[-1]
        for (fuse, refine), s in zip(self.propagate, reversed(range(len(self.stages)))):
            interpolated = (gather(features, graph[f"up_index{s}"]) * graph[f"up_weight{s}"][..., None]).sum(axis=2)
            features = refine(apply(fuse, np.concatenate([interpolated, levels[s]], axis=-1), relu=True))
        for layer in self.head:
            features = apply(layer, features, relu=True)
        logits, attention, offset = (apply(layer, features) for layer in self.outputs)
        return logits, 1.0 / (1.0 + np.exp(-attention[..., 0])), offset
