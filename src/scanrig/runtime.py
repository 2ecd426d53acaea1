"""The shipped networks at inference, on onnxruntime: rigging never imports torch.

`nets` defines each network once, in torch, and exports it (`nets.export`) to an ONNX
file that holds its graph, its weights and its hyper-parameters (`Network.meta`).
tests/test_runtime.py checks every shipped file against its torch checkpoint.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

META_KEY = "scanrig"   # the ONNX metadata entry that holds a network's hyper-parameters


def exported(checkpoint, name: str | None = None) -> Path:
    """The ONNX file that nets.export_checkpoint writes beside a training checkpoint
    (.pt) for its network `name`: ("orient.pt", "up") -> orient.up.onnx; a checkpoint
    of one network: segment.pt -> segment.onnx."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(f"{checkpoint.stem}.{name}.onnx") if name else checkpoint.with_suffix(".onnx")


def threads() -> int:
    """The threads a network may use: as many as BLAS may now (so `cluster.limit_threads`
    in a batch worker limits the networks loaded after it too)."""
    import os

    from threadpoolctl import ThreadpoolController

    limits = [lib.num_threads for lib in ThreadpoolController().lib_controllers]
    return max(1, min(limits, default=os.cpu_count() or 1))


class Network:
    """One exported network: `net(*arrays)` -> its output, or a tuple of its outputs,
    numpy arrays as the torch network's (`nets.as_function` runs that one alike).

    path: an .onnx file written by nets.export. The arrays go in the torch forward's
    order; a dict stands for a dict argument (its entries are inputs by their keys).
    Float inputs are passed as float32, index inputs as int64."""

    def __init__(self, path):
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads()
        options.inter_op_num_threads = 1
        # idle pool threads that spin would take the core numpy's next step needs
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.path = Path(path)
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.inputs = {i.name: np.int64 if "int64" in i.type else np.float32 for i in self.session.get_inputs()}
        self.meta = json.loads(self.session.get_modelmeta().custom_metadata_map.get(META_KEY, "{}"))

    def __call__(self, *arrays):
        feeds = {key: value for a in arrays if isinstance(a, dict) for key, value in a.items()}
        positional = [a for a in arrays if not isinstance(a, dict)]
        feeds.update(zip((name for name in self.inputs if name not in feeds), positional))
        outputs = self.session.run(None, {name: np.ascontiguousarray(value, dtype=self.inputs[name])
                                          for name, value in feeds.items()})
        return outputs[0] if len(outputs) == 1 else tuple(outputs)
