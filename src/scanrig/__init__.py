"""scanrig: rig raw 3D human scans automatically.

The names below are imported on first use: the libraries behind them (trimesh, scipy,
onnxruntime) take most of a second to import, which `scanrig --help`, a batch client
or a script that reads JOINT_NAMES need not wait for.
"""
import importlib

_HOMES = {"CleanOptions": "io", "ExportOptions": "export", "InteriorCloud": "interior", "InteriorOptions": "interior",
          "interior_cloud": "interior", "Scan": "io", "ScanError": "io", "load_scan": "io",
          "JOINT_NAMES": "skeleton", "PARENTS": "skeleton", "Rig": "pipeline", "RigOptions": "pipeline",
          "rig": "pipeline", "SkinOptions": "skin"}

__all__ = list(_HOMES)
__version__ = "0.1.0"


def __getattr__(name):
    if name in _HOMES:
        value = getattr(importlib.import_module(f".{_HOMES[name]}", __name__), name)
    else:
        try:  # a submodule, as `import scanrig; scanrig.pipeline` found it when everything was imported
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
