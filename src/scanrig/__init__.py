"""scanrig: rig raw 3D human scans automatically."""
from .export import ExportOptions
from .interior import InteriorCloud, interior_cloud
from .io import CleanOptions, Scan, ScanError, load_scan
from .pipeline import Rig, RigOptions, rig
from .skeleton import JOINT_NAMES, PARENTS
from .skin import SkinOptions

__all__ = ["CleanOptions", "ExportOptions", "InteriorCloud", "interior_cloud", "Scan", "ScanError", "load_scan",
           "JOINT_NAMES", "PARENTS", "Rig", "RigOptions", "rig", "SkinOptions"]
__version__ = "0.1.0"
