"""`rig()`: the whole chain, scan -> interior cloud -> canonical frame -> labels and
attention -> joints, with the paper's ablation switches on it (not copies of it).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .confidence import shipped_calibration
from .conventions import DEFAULT, Convention, resolve
from .frames import FrameSearchOptions, read, settle_frame, skeleton_reading
from .geometry import unit, volume_centroid
from .interior import InteriorOptions, interior_cloud
from .io import CleanOptions, Scan, ScanError, atomic_write, load_scan
from .joints import JointOptions
from .limits import ScanLimits
from .orient import (MAX_SKELETON_TILT_DEG, MAX_SKELETON_TURN_DEG, CanonicalFrame, Orientation, SoleOptions, level_up,
                     estimate_orientation, soles_up)
from .skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, part_labels
from .skin import SkinOptions, skin_weights

AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1),
        "-x": (-1, 0, 0), "-y": (0, -1, 0), "-z": (0, 0, -1)}
# below this mean joint confidence the cloud is not taken for a human body (bodies in
# the synthetic and real validation data: 0.59 and more)
MIN_CONFIDENCE = 0.3
# a joint below this confidence (the probability that it is within 5 cm) is reported,
# drawn and shown in the web app as one a person should check
LOW_CONFIDENCE = 0.5
# the spheres' volume over their convex hull's: up to 0.36 for synthetic bodies and
# 0.27 for the real ones (limbs leave the hull mostly empty), 0.74 for a ball; a
# cylinder (0.40) or a capsule (0.49) passes this test, a limitation
MAX_SOLIDITY = 0.55
# InteriorCloud.coverage: at least 0.98 for every closed mesh and point cloud and for a
# virtual scanner of 4 or 8 views, about 0.78 for a single view (the robustness matrix)
MIN_COVERAGE = 0.9


@dataclasses.dataclass
class RigOptions:
    """How to rig: the user's options and the ablation switches."""
    units: str = "auto"
    up: str | np.ndarray | None = None   # 'auto'/None, an axis name ('y', '-z', ...) or a vector
    orient: bool = True                  # False: the input frame is taken as canonical
    level_up: bool = True                # a floor or a scanner's pole the loader dropped gives the up
    refine_facing: bool = True           # re-run segmentation facing the joints' own front
    refine_joints: bool = True           # the refinement network's second look at each joint
    frame_search: bool = True            # read the cloud in other frames too, keep the most plausible (needs refine_joints)
    skeleton_frame: bool = True          # last, up and facing from the refined joints (needs refine_joints)
    soles: SoleOptions = dataclasses.field(default_factory=SoleOptions)  # then the floor the feet stand on
    limb_ends: bool = True               # end joints off their limbs go to the limbs' ends (needs refine_joints)
    method: str = "network"              # or "template": the baseline of eval
    skin: bool = True                    # compute skinning weights (eval skips them)
    skeleton: str | Convention = DEFAULT  # where the joints go: a convention's name, its .json or itself
    joints: JointOptions = dataclasses.field(default_factory=JointOptions)
    cleaning: CleanOptions = dataclasses.field(default_factory=CleanOptions)
    interior: InteriorOptions = dataclasses.field(default_factory=InteriorOptions)
    skinning: SkinOptions = dataclasses.field(default_factory=SkinOptions)
    search: FrameSearchOptions = dataclasses.field(default_factory=FrameSearchOptions)
    limits: ScanLimits = ScanLimits()    # sizes checked on loading; batch and serve enforce time and memory


@dataclasses.dataclass
class Rig:
    """A rigged scan. Positions are in the input's own frame and units."""
    joints: np.ndarray          # (21, 3)
    confidence: np.ndarray      # (21,)
    up: np.ndarray              # (3,) unit, input frame
    facing: np.ndarray          # (3,) unit, input frame
    units: str
    scan: Scan
    frame: CanonicalFrame       # input frame (input units) <-> canonical metres
    timings: dict
    weights: np.ndarray | None = None   # (V, 21) skin weights of scan.vertices
    original_weights: np.ndarray | None = None  # of scan.original's vertices, when kept
    source: str = "<array>"
    centers: np.ndarray | None = None   # (n, 3) the interior spheres, canonical metres
    radii: np.ndarray | None = None     # (n,) their radii, metres
    labels: np.ndarray | None = None    # (n,) their body parts (the skin follows them)
    probabilities: np.ndarray | None = None  # (n, 21) the segmentation's for them (None: the template's)
    up_from: str = "networks"           # or "soles", "given", "floor", "pole", "input axes" (no orientation)
    skeleton: str = DEFAULT             # the convention the joints follow
    evidence: np.ndarray | None = None  # (21, F) what the confidence was read from (confidence.evidence)
    skinning: SkinOptions = dataclasses.field(default_factory=SkinOptions)  # how its weights were made (and remade)
    names: tuple = JOINT_NAMES
    parents: tuple = PARENTS

    @property
    def low_confidence(self) -> list[str]:
        """The joints placed with a confidence below LOW_CONFIDENCE."""
        return [n for n, c in zip(self.names, self.confidence) if c < LOW_CONFIDENCE]

    def with_joints(self, moved: dict) -> "Rig":
        """A copy with some joints moved ({name: position}, input frame and units) and
        its skin weights recomputed; moved joints get confidence 1 (a person placed them)."""
        unknown = sorted(set(moved) - set(self.names))
        if unknown:
            raise ValueError(f"unknown joint {unknown[0]!r}")
        if self.radii is None:  # pickled by an earlier version, which kept no radii
            raise ValueError("this rig was saved by an older scanrig; rig the scan again to move its joints")
        joints, confidence = self.joints.copy(), self.confidence.copy()
        low, high = self.scan.vertices.min(axis=0), self.scan.vertices.max(axis=0)
        margin = 0.5 * np.linalg.norm(high - low)  # a correction stays near the body
        for name, position in moved.items():
            position = np.asarray(position, float).reshape(3)
            if not np.isfinite(position).all():
                raise ValueError(f"joint {name!r}: the position must be 3 finite numbers")
            if np.any(position < low - margin) or np.any(position > high + margin):
                raise ValueError(f"joint {name!r}: the position is far outside the scan "
                                 f"(its box spans {_rounded(low, 3)} to {_rounded(high, 3)})")
            joints[JOINT_INDEX[name]] = position
            confidence[JOINT_INDEX[name]] = 1.0
        weights, original_weights = skin_scan(self.scan, self.frame, self.centers, self.radii, self.labels,
                                              self.frame.to_canonical(joints), self.probabilities, self.skinning)
        return dataclasses.replace(self, joints=joints, confidence=confidence, weights=weights,
                                   original_weights=original_weights)

    def to_json(self) -> dict:
        return {
            "format": "scanrig.rig/1",
            "input": Path(self.source).name if self.source != "<array>" else self.source,
            "units": self.units,
            "up": _rounded(self.up, 6),
            "facing": _rounded(self.facing, 6),
            "joints": {n: _rounded(p, 6) for n, p in zip(self.names, self.joints)},
            "parents": {n: (None if p < 0 else self.names[p]) for n, p in zip(self.names, self.parents)},
            "confidence": {n: round(float(c), 3) for n, c in zip(self.names, self.confidence)},
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            **({"skeleton": self.skeleton} if self.skeleton != DEFAULT else {}),
        }

    def save(self, path, export=None) -> Path:
        """Write the rig: `.json` (the skeleton, the input's frame and units), `.glb`
        (the skinned scan), `.bvh` (the skeleton in rest pose) or `.png` (the
        preview); the GLB and BVH as `export` (an ExportOptions) says."""
        from .export import ExportOptions

        export = export or ExportOptions()
        path = Path(path)
        if path.suffix == ".json":
            with atomic_write(path, "w") as f:
                json.dump(self.to_json(), f, indent=1)
        elif path.suffix == ".png":
            from .export.preview import write_preview
            write_preview(self, path)
        elif path.suffix == ".glb":
            from .export.glb import write_glb
            write_glb(self, path, export)
        elif path.suffix == ".bvh":
            from .export.bvh import write_bvh
            write_bvh(self, path, export)
        else:
            raise ValueError(f"cannot save a rig as {path.suffix!r}; use .json, .glb, .bvh or .png")
        return path


def _rounded(vector, digits):
    return [round(float(x), digits) for x in vector]


def parse_up(up) -> np.ndarray | None:
    """None for 'auto'/None, else a unit vector from an axis name or a 3-vector."""
    if up is None or (isinstance(up, str) and up == "auto"):
        return None
    if isinstance(up, str):
        if up.lower() not in AXES:
            raise ScanError(f"unknown up axis {up!r}; use auto, x, y, z, -x, -y or -z")
        return np.array(AXES[up.lower()], float)
    vector = np.asarray(up, float).reshape(3)
    if not np.isfinite(vector).all() or np.linalg.norm(vector) == 0:
        raise ScanError("the up vector must be finite and non-zero")
    return unit(vector)


class _Clock:
    """Seconds per stage, summed when a stage runs twice; `progress(stage)` is told as
    each stage ends."""

    def __init__(self, timings=None, progress=None):
        self.timings = dict(timings or {})
        self.progress = progress
        self.last = time.perf_counter()

    def lap(self, stage):
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
        self.last = now
        if self.progress is not None:
            self.progress(stage)


def rig(source, options: RigOptions | None = None, *, progress=None, **overrides) -> Rig:
    """Rig a scan: a path, a trimesh geometry, (V, F) arrays or an (n, 3|6) point array.

    Options come as a RigOptions or as keyword overrides of its fields
    (`rig("scan.ply", units="mm", up="z")`); `progress(stage)` is called as each stage
    ends ("load", "interior", "orient", ...). Raises ScanError for scans that cannot
    be rigged.
    """
    options = dataclasses.replace(options or RigOptions(), **overrides)
    parse_up(options.up)  # bad options fail before any work
    options = dataclasses.replace(options, skeleton=resolve(options.skeleton))
    clock = _Clock(progress=progress)
    scan = load_scan(source, units=options.units, limits=options.limits, cleaning=options.cleaning)
    clock.lap("load")
    cloud = interior_cloud(scan, options.interior)
    check_cloud(cloud)
    clock.lap("interior")
    return rig_cloud(scan, cloud, options, clock.timings, progress=progress)


def check_cloud(cloud) -> None:
    """Raise ScanError for an interior cloud that no body gives: too small, a solid blob,
    or seen from one side only. The blob goes first: coverage's rays reach only a body's
    width, so a closed blob wider than that would read as a partial scan (a single view
    of realval fills at most 30 % of its hull)."""
    if len(cloud) < 50:
        raise ScanError(f"only {len(cloud)} interior points: the scan has no usable volume")
    solid = solidity(cloud)
    if solid > MAX_SOLIDITY:
        raise ScanError(f"does not look like a human body (a solid blob: it fills {solid:.0%} of its hull "
                        "with no room for limbs)")
    if cloud.coverage < MIN_COVERAGE:
        raise ScanError(f"the scan covers too little of the body (its surface closes {cloud.coverage:.0%} of the "
                        "directions around the inside): a single view or a partial scan; scan it from all sides")


def solidity(cloud) -> float:
    """The interior spheres' total volume over the volume of their centres' hull."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(cloud.centers).volume
    except QhullError:
        return 1.0  # flat: no body
    return float((4 / 3 * np.pi * cloud.radii ** 3).sum() / max(hull, 1e-12))


def rig_cloud(scan: Scan, cloud, options: RigOptions, timings=None, progress=None) -> Rig:
    """The stages after the interior cloud: orientation, segmentation, joints. (Eval
    calls it once per ablation on the same cloud.)"""
    clock = _Clock(timings, progress)
    frame, up, up_from = first_frame(scan, cloud, options, clock)
    joint_evidence = None
    if options.method == "template":
        joints, confidence = template_joints(frame.to_canonical(cloud.centers), cloud.radii)
        labels, probabilities = part_labels(frame.to_canonical(cloud.centers), joints), None
        clock.lap("joints")
    else:
        given_up = up is not None  # the user's or a floor's
        found = read(cloud, frame, options, clock, refine_facing=options.orient and options.refine_facing,
                     given_up=given_up)
        if options.refine_joints:
            if options.orient and options.frame_search:
                found = settle_frame(cloud, found, options, clock, given_up=given_up)
            if options.orient and options.skeleton_frame:
                # also where a joint was placed from its neighbours (no sphere had its
                # label): the skeleton frame was trained on such skeletons too (stop 16)
                frame, joints = _skeleton_frame(found.frame, found.refined, given_up=given_up)
            else:
                frame, joints = found.frame, found.refined
            if options.orient and options.soles.enabled and not given_up:
                frame, joints, standing = _soles_frame(scan, cloud, frame, joints, options.soles)
                up_from = "soles" if standing else up_from
            # the evidence in the frame the joints were found in (the skeleton frame only turns them)
            attention, parts, joint_evidence = found.confidence, found.parts, found.evidence
            confidence = shipped_calibration().probability(joint_evidence)
            clock.lap("joints")
        else:
            frame, joints, attention, parts = found.frame, found.joints, found.confidence, found.parts
            confidence = attention
        labels, probabilities = parts.labels, parts.probabilities
        if float(np.mean(attention)) < MIN_CONFIDENCE:
            raise ScanError(f"does not look like a human body (joint confidence {np.mean(attention):.2f})")
    convention = resolve(options.skeleton)
    joints = convention.apply(joints)
    # so far the frame took metres in the scan's axes; the rig's frame takes input units
    input_frame = CanonicalFrame(frame.rotation, frame.origin, scan.scale)
    centers = frame.to_canonical(cloud.centers)
    weights = original_weights = None
    if options.skin:
        weights, original_weights = skin_scan(scan, input_frame, centers, cloud.radii, labels, joints,
                                              probabilities, options.skinning)
        clock.lap("skin")
    return Rig(joints=input_frame.to_input(joints), confidence=confidence, up=frame.rotation[1],
               facing=frame.rotation[2], units=scan.units, scan=scan, frame=input_frame,
               timings=clock.timings, weights=weights, original_weights=original_weights,
               source=scan.source, centers=centers, radii=cloud.radii, labels=labels,
               probabilities=probabilities, up_from=up_from, skeleton=convention.name, evidence=joint_evidence,
               skinning=options.skinning)


def first_frame(scan: Scan, cloud, options: RigOptions, clock):
    """The frame the orientation stage gives (canonical origin at the spheres' volume
    centroid), the up known before it (the user's or a floor's or a pole's, else None)
    and where the up came from."""
    up = parse_up(options.up)
    up_from = "given" if up is not None else "networks" if options.orient else "input axes"
    if up is None and options.orient and options.level_up:
        up, level = level_up(scan, cloud)
        up_from = level or up_from
    if options.orient:
        orientation = estimate_orientation(cloud, up=up)
    else:  # the paper's ablation: the input axes are the body's (up +Y unless given)
        up = np.array(AXES["y"], float) if up is None else up
        facing = np.array(AXES["z"], float) if abs(up[2]) < 0.9 else np.array(AXES["x"], float)
        orientation = Orientation(up=up, facing=unit(facing - (facing @ up) * up), confidence=0.0)
    clock.lap("orient")
    frame = CanonicalFrame.from_orientation(orientation.up, orientation.facing,
                                            volume_centroid(cloud.centers, cloud.radii))
    return frame, up, up_from


def skin_scan(scan: Scan, frame: CanonicalFrame, centers, radii, labels, joints, probabilities=None,
              options: SkinOptions | None = None):
    """Skin weights of the cleaned scan's vertices and of the mesh as given (None
    unless kept for its UVs or colours). frame: input units <-> canonical; centers,
    radii, joints: canonical metres; probabilities: the segmentation's for the labels.

    Each vertex of the mesh as given takes the weights of the cleaned scan's vertex
    nearest it (its own, welded, where cleaning kept it): the copies of a vertex along
    a UV seam then move as one, where skinned apart on the cut mesh they tore open."""
    weights = skin_weights(frame.to_canonical(scan.vertices), scan.faces, centers, radii, labels, joints,
                           probabilities=probabilities, options=options)
    original_weights = None
    if scan.original is not None:
        _, nearest = cKDTree(scan.vertices).query(np.asarray(scan.original.vertices, float), workers=-1)
        original_weights = weights[nearest]
    return weights, original_weights


def load_models() -> None:
    """Load the shipped networks now rather than on the first scan (a batch worker or
    a server process does it once, at start: onnxruntime and eight sessions, about 0.2 s)."""
    from . import orient, refine, segment as segment_module, skin

    orient.shipped_model()
    orient.skeleton_model()
    segment_module.shipped_model()
    refine.shipped_model()
    skin.shipped_model()


def _skeleton_frame(frame, joints, given_up: bool):
    """The frame turned to the up and facing that the refined joints (canonical) give
    (orient.skeleton_frame), unless that tilts it by more than MAX_SKELETON_TILT_DEG or
    turns its facing by more than MAX_SKELETON_TURN_DEG; a given up stands. Returns
    (frame, the joints in it)."""
    turned, tilt, turn = skeleton_reading(frame, joints, given_up)
    if tilt > MAX_SKELETON_TILT_DEG or turn > MAX_SKELETON_TURN_DEG:
        return frame, joints
    return turned, turned.to_canonical(frame.to_input(joints))


def _soles_frame(scan: Scan, cloud, frame, joints, options: SoleOptions):
    """The frame turned to the up of the floor the body stands on (orient.soles_up),
    its facing kept as near as it can be; the joints (canonical) in it; and whether it
    turned. frame: metres in the scan's axes."""
    points = frame.to_canonical(scan.vertices * scan.scale)
    centroid = frame.to_canonical(volume_centroid(cloud.centers, cloud.radii)[None])[0]
    up = soles_up(points, joints, centroid, options)
    if up is None:
        return frame, joints, False
    turned = CanonicalFrame.from_orientation(frame.rotation.T @ up, frame.rotation[2], frame.origin)
    return turned, turned.to_canonical(frame.to_input(joints)), True


def template_joints(canonical, radii):
    """The template baseline: the mean training skeleton (stored with the segmentation
    weights, in units of the cloud's extent along each canonical axis) scaled to this
    cloud's extents. Confidence 0.5 everywhere."""
    from .segment import template

    low, high = canonical.min(0), canonical.max(0)
    return low + template() * (high - low), np.full(len(JOINT_NAMES), 0.5)
