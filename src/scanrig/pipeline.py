"""`rig()`: the whole chain, scan -> interior cloud -> canonical frame -> labels and
attention -> joints, with the paper's ablation switches on it (not copies of it).
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .conventions import DEFAULT, Convention, resolve
from .geometry import unit, volume_centroid
from .interior import interior_cloud
from .io import CleanOptions, Scan, ScanError, atomic_write, load_scan
from .joints import JointOptions, extract_joints
from .limbs import limb_ends
from .limits import ScanLimits
from .confidence import evidence, shipped_calibration
from .metrics import angle_deg
from .orient import (MAX_SKELETON_TILT_DEG, MAX_SKELETON_TURN_DEG, CanonicalFrame, Orientation, level_up,
                     estimate_orientation, skeleton_frame, upside_down)
from .refine import refine_joints
from .segment import Segmentation, segment
from .skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS, limb_asymmetry, part_labels
from .skin import SkinOptions, skin_weights

AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1),
        "-x": (-1, 0, 0), "-y": (0, -1, 0), "-z": (0, 0, -1)}
# below this mean joint confidence the cloud is not taken for a human body (bodies in
# the synthetic and real validation data: 0.59 and more)
MIN_CONFIDENCE = 0.3
# the turn-round check's margin in mean joint confidence (see _turn_round_check)
TURN_MIN_GAIN = 0.02
# and its toes test: a foot whose toe lies this far behind its ankle (metres, along
# the facing) points backwards unless the toe also lies this far below the ankle (a
# kneeling body's feet)
TOE_BEHIND_M = 0.04
TOE_DOWN_M = 0.08
# and its knees test: a knee bends forwards when its shin turns from the thigh's line
# towards the front by more than this sine (about 6 degrees; see knees_bend)
KNEE_FORWARD_SINE = 0.1
# the upside-down check (see _upside_down_check) looks again at skeletons this lopsided
# or this unsure, and takes a frame turned upside down when its joints are this much
# more confident
UPSIDE_DOWN_ASYMMETRY = 0.2
UPSIDE_DOWN_CONFIDENCE = 0.7
UPSIDE_DOWN_MIN_GAIN = 0.05
# the lopsided check (see _lopsided_check) looks again at skeletons this lopsided, in
# the frame tilted by LOPSIDED_TILT_DEG four ways and turned by LOPSIDED_TURN_DEG both
# ways, and takes the most symmetric when it is under SYMMETRIC and no less confident
LOPSIDED_ASYMMETRY = 0.3
LOPSIDED_TILT_DEG = 20.0
LOPSIDED_TURN_DEG = 45.0
SYMMETRIC = 0.15
# the skeleton check (see _skeleton_check) segments again where the skeleton frame
# turns the facing by this much (degrees) up to SKELETON_RECHECK_MAX_DEG
SKELETON_RECHECK_DEG = 20.0
SKELETON_RECHECK_MAX_DEG = 90.0
# a joint below this confidence (the probability that it is within 5 cm) is reported,
# drawn and shown in the web app as one a person should check
LOW_CONFIDENCE = 0.5
# the spheres' volume over their convex hull's: up to 0.36 for synthetic bodies and
# 0.27 for the real ones (limbs leave the hull mostly empty), 0.74 for a ball; a
# cylinder (0.40) or a capsule (0.49) passes this test, a limitation
MAX_SOLIDITY = 0.55
# every frame is rounded to this (its up and facing, unitless; its origin, metres) before
# segmenting: the segmenter's point sampling magnifies a frame's last bits, which the
# BLAS's thread count changes (one thread or two swapped a realval scan's facing)
FRAME_STEP = 1e-4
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
    turn_round_check: bool = True        # try the frame turned round (needs refine_joints)
    upside_down_check: bool = True       # try the frame upside down when the skeleton is implausible
    lopsided_check: bool = True          # try frames tilted and turned when the skeleton is lopsided
    skeleton_frame: bool = True          # last, up and facing from the refined joints (needs refine_joints)
    limb_ends: bool = True               # end joints off their limbs go to the limbs' ends (needs refine_joints)
    method: str = "network"              # or "template": the baseline of eval
    skin: bool = True                    # compute skinning weights (eval skips them)
    skeleton: str | Convention = DEFAULT  # where the joints go: a convention's name, its .json or itself
    joints: JointOptions = dataclasses.field(default_factory=JointOptions)
    cleaning: CleanOptions = dataclasses.field(default_factory=CleanOptions)
    skinning: SkinOptions = dataclasses.field(default_factory=SkinOptions)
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
    up_from: str = "networks"           # or "given", "floor", "pole", "input axes" (no orientation)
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
    cloud = interior_cloud(scan)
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
    joint_evidence = None
    if options.method == "template":
        joints, confidence = template_joints(frame.to_canonical(cloud.centers), cloud.radii)
        labels, probabilities = part_labels(frame.to_canonical(cloud.centers), joints), None
        clock.lap("joints")
    else:
        if options.refine_joints:
            found = _segment_and_refine(cloud, frame, options, clock)
            if options.orient and options.turn_round_check:
                found = _turn_round_check(cloud, options, clock, found)
            if options.orient and options.upside_down_check and up is None:
                found = _upside_down_check(cloud, options, clock, found)
            if options.orient and options.lopsided_check:
                found = _lopsided_check(cloud, options, clock, found, given_up=up is not None)
            if options.orient and options.turn_round_check:
                found = _legs_check(cloud, options, clock, found)
            # also where a joint was placed from its neighbours (no sphere had its
            # label): the skeleton frame was trained on such skeletons too (stop 16)
            if options.orient and options.skeleton_frame:
                found = _skeleton_check(cloud, options, clock, found, given_up=up is not None)
                frame, joints = _skeleton_frame(found.frame, found.refined, given_up=up is not None)
            else:
                frame, joints = found.frame, found.refined
            # the evidence in the frame the joints were found in (the skeleton frame only turns them)
            attention, parts = found.confidence, found.parts
            joint_evidence = evidence(found.frame.to_canonical(cloud.centers), cloud.radii, parts, found.joints,
                                      attention, found.refined, options.joints.attention_threshold)
            confidence = shipped_calibration().probability(joint_evidence)
            clock.lap("joints")
        else:
            frame, joints, attention, parts = _segment_and_extract(cloud, frame, options, clock)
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


def skin_scan(scan: Scan, frame: CanonicalFrame, centers, radii, labels, joints, probabilities=None,
              options: SkinOptions | None = None):
    """Skin weights of the cleaned scan's vertices and of the mesh as given (None
    unless kept for its UVs or colours). frame: input units <-> canonical; centers,
    radii, joints: canonical metres; probabilities: the segmentation's for the labels."""
    weights = skin_weights(frame.to_canonical(scan.vertices), scan.faces, centers, radii, labels, joints,
                           probabilities=probabilities, options=options)
    original_weights = None
    if scan.original is not None:
        original = scan.original
        original_weights = skin_weights(frame.to_canonical(np.asarray(original.vertices)),
                                        np.asarray(original.faces), centers, radii, labels, joints,
                                        probabilities=probabilities, options=options)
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


@dataclasses.dataclass
class Reading:
    """What the cloud says in one frame: the frame it was segmented in (snapped, its
    facing corrected from the joints), the joints extracted there (21, 3, canonical)
    with their attention confidence (21,), the segmentation, and the joints refined
    (21, 3, canonical)."""
    frame: CanonicalFrame
    joints: np.ndarray
    confidence: np.ndarray
    parts: Segmentation
    refined: np.ndarray


def _segment_and_extract(cloud, frame, options, clock):
    """Segment in the frame, extract the joints, and once more facing the joints' own
    front when that differs."""
    frame = frame.snapped(FRAME_STEP, keep_up=parse_up(options.up) is not None)
    canonical = frame.to_canonical(cloud.centers)
    parts = segment(canonical, cloud.radii, graph=cloud.segment_graph)
    clock.lap("segment")
    joints, confidence = extract_joints(canonical, cloud.radii, parts.labels, parts.attention, parts.votes,
                                        options.joints)
    clock.lap("joints")
    if options.orient and options.refine_facing:
        turn = _facing_correction(joints)
        if turn is not None:
            frame = CanonicalFrame.from_orientation(frame.rotation[1], frame.rotation.T @ turn, frame.origin)
            return _segment_and_extract(cloud, frame, dataclasses.replace(options, refine_facing=False), clock)
    return frame, joints, confidence, parts


def _segment_and_refine(cloud, frame, options, clock) -> Reading:
    """_segment_and_extract, then the refinement."""
    frame, joints, confidence, parts = _segment_and_extract(cloud, frame, options, clock)
    canonical = frame.to_canonical(cloud.centers)
    refined = refine_joints(canonical, cloud.radii, parts, joints)
    if options.limb_ends:
        ended, moved = limb_ends(canonical, cloud.radii, refined, cloud.graph)
        if moved.any():
            refined = np.where(moved[:, None], refine_joints(canonical, cloud.radii, parts, ended), refined)
    clock.lap("joints")
    return Reading(frame, joints, confidence, parts, refined)


def _segment_turned_round(cloud, options, clock, frame):
    """_segment_and_refine in `frame` turned half round about its up."""
    turned = CanonicalFrame.from_orientation(frame.rotation[1], -frame.rotation[2], frame.origin)
    return _segment_and_refine(cloud, turned, dataclasses.replace(options, refine_facing=False), clock)


def _turn_round_check(cloud, options, clock, found):
    """The body seen from behind: segment the cloud in the frame turned half round about
    up too, and take that frame when its joints are clearly the more confident (mean
    confidence higher by TURN_MIN_GAIN) and the refinement moves them less.

    Both networks of the orientation's half-turn check now and then agree on the
    wrong answer with certainty; a body segmented from behind gives joints that its
    own extractor trusts less and that the refinement moves more. The rule was chosen
    on the synthetic val split (150 scans x 4 rotations: it turned 6 of the 11 swapped
    scans round and none of the others). With the floor's exact up (stop 11) the val
    rigs it turns gain 0.024 to 0.051 and a realval case standing right gained 0.011
    turned round, so the margin went from 0.01 to 0.02 (val: the same 5 turns)."""
    other = _segment_turned_round(cloud, options, clock, found.frame)
    gain = float(np.mean(other.confidence) - np.mean(found.confidence))
    moves = [np.linalg.norm(r.refined - r.joints, axis=1).mean() for r in (found, other)]
    return other if gain > TURN_MIN_GAIN and moves[1] < moves[0] else found


def _legs_check(cloud, options, clock, found):
    """The body still seen from behind, by its legs: unless the skeleton's legs say it
    faces forwards (legs_facing above 0), segment the cloud in the frame turned half
    round about up and take that when its legs say so by 2 more (both toes and knees
    turning from "behind" to nothing or from nothing to "ahead", or one test reversing).
    It comes after the other checks, since turning a body back up can leave it facing
    backwards."""
    facing = legs_facing(found.refined)
    if facing > 0:
        return found
    other = _segment_turned_round(cloud, options, clock, found.frame)
    return other if legs_facing(other.refined) >= facing + 2 else found


def legs_facing(joints) -> int:
    """How surely a skeleton's legs (canonical joints) face +Z: +1 for toes pointing
    forwards (toes_point "front"), -1 for backwards, and as much for knees bending
    backwards or forwards (knees_bend), each as a body seen from the front or from
    behind has them; 0 where a test says nothing."""
    toes = {"front": 1, "back": -1, None: 0}[toes_point(joints)]
    knees = {"back": 1, "front": -1, None: 0}[knees_bend(joints)]
    return toes + knees


def toes_point(joints) -> str | None:
    """Where both feet of a skeleton (canonical joints) point: "back" when each toe
    lies TOE_BEHIND_M behind its ankle and not TOE_DOWN_M below it (a body kneeling
    with its feet stretched behind it points its toes down), "front" when each lies
    TOE_BEHIND_M in front of it, else None.

    Toes point forwards on standing, sitting and lying bodies alike, and the
    segmenter finds them (the feet stick out) even when every network takes the rest
    of a body seen from behind for its front. Chosen on the synthetic val split (150
    scans x 4 rotations, the stop-13 pipeline): the 3 rigs turned round (122 to 166
    degrees off) had both toes 7 to 10 cm behind and from 4 cm below to 4 cm above
    the ankles; of the 597 others, none had both behind and level (8 rigs of 2
    kneeling bodies had them behind, 11 to 17 cm down). With orientation run 7 the
    check turns 3 val rigs round and changes no other (MODEL_CARD, stop 14)."""
    j = JOINT_INDEX
    ahead = np.array([joints[j[f"{s}_toe"], 2] - joints[j[f"{s}_ankle"], 2] for s in "lr"])
    down = np.array([joints[j[f"{s}_ankle"], 1] - joints[j[f"{s}_toe"], 1] for s in "lr"])
    if (ahead < -TOE_BEHIND_M).all() and (down < TOE_DOWN_M).all():
        return "back"
    if (ahead > TOE_BEHIND_M).all():
        return "front"
    return None


def knees_bend(joints) -> str | None:
    """Where both knees of a skeleton (canonical joints) bend: "front" when each shin
    turns from its thigh's line towards the facing by more than KNEE_FORWARD_SINE
    (the sine of the angle, about the body's left-right axis), "back" when each turns
    as far towards the back, else None (straight legs).

    A knee only bends backwards, standing, sitting, kneeling or leaping (on the rigs
    of standing bodies its sine is some 0.15: the knee joint sits in front of the
    hip-ankle line), so a skeleton whose knees both bend forwards is seen from
    behind. Chosen at stop 16 on the rigs of the stop-15 pipeline: test 000300/2, a
    leap, ended turned 166 degrees round with its toes level with its ankles, where
    the toes test says nothing, and both knees bending forwards (sines 0.12 and
    0.25); of the 1,199 other synthetic val and test rigs none had both knees bend
    forwards by more than 0.04, and none of realval's 200."""
    j = JOINT_INDEX
    sines = []
    for s in "lr":
        thigh = joints[j[f"{s}_knee"]] - joints[j[f"{s}_hip"]]
        shin = joints[j[f"{s}_ankle"]] - joints[j[f"{s}_knee"]]
        sines.append(np.cross(thigh, shin)[0] / max(np.linalg.norm(thigh) * np.linalg.norm(shin), 1e-9))
    sines = np.array(sines)
    if (sines < -KNEE_FORWARD_SINE).all():
        return "front"
    if (sines > KNEE_FORWARD_SINE).all():
        return "back"
    return None


def _upside_down_check(cloud, options, clock, found):
    """The body found upside down: when the refined skeleton is lopsided (limb
    asymmetry above UPSIDE_DOWN_ASYMMETRY) or unsure (mean confidence below
    UPSIDE_DOWN_CONFIDENCE), segment the cloud in the two frames turned upside down
    too (about left and about facing, up refined again) and take the more confident
    of them when it gains UPSIDE_DOWN_MIN_GAIN.

    A cloud segmented upside down gives a skeleton with one long and one short leg
    that its extractor trusts less. Chosen on the synthetic val split (150 scans x 4
    rotations): 26 of 600 skeletons looked again at, all 4 found upside down among
    them; the right frame gained 0.16 to 0.25 in confidence, the wrong ones lost."""
    frame, confidence = found.frame, found.confidence
    if limb_asymmetry(found.refined) <= UPSIDE_DOWN_ASYMMETRY and float(np.mean(confidence)) >= UPSIDE_DOWN_CONFIDENCE:
        return found
    up = upside_down(cloud, frame.rotation[1])
    best = found
    for facing in (-frame.rotation[2], frame.rotation[2]):  # about left, about facing
        turned = CanonicalFrame.from_orientation(up, facing, frame.origin)  # facing made orthogonal there
        other = _segment_and_refine(cloud, turned, options, clock)
        if np.mean(other.confidence) > np.mean(best.confidence):
            best = other
    return best if np.mean(best.confidence) > np.mean(confidence) + UPSIDE_DOWN_MIN_GAIN else found


def _lopsided_check(cloud, options, clock, found, given_up: bool):
    """A frame some way off: when the refined skeleton is lopsided (limb asymmetry
    above LOPSIDED_ASYMMETRY), segment the cloud in the frame tilted by
    LOPSIDED_TILT_DEG about left and about facing, both ways (not when the up is
    given), and turned by LOPSIDED_TURN_DEG about up, both ways; take the most
    symmetric of them when its asymmetry is under SYMMETRIC and its joints are no less
    confident.

    A body segmented 20 to 45 degrees off its frame (a prop or a crouch misleads the
    orientation networks) gives limbs of unequal lengths; in the right frame they
    match again. Chosen on the synthetic val split (150 scans x 4 rotations): 12 of
    600 skeletons looked at; 4 found a frame under SYMMETRIC, all of them right (up
    and facing errors from 7-16 and 16-61 degrees to 1-3 and 1-3), and none of the
    wrong frames was under it."""
    frame, confidence = found.frame, found.confidence
    if limb_asymmetry(found.refined) <= LOPSIDED_ASYMMETRY:
        return found
    left, up, facing = frame.rotation
    frames = []
    for sign in (-1.0, 1.0):
        turn = np.radians(sign * LOPSIDED_TURN_DEG)
        frames.append((up, np.cos(turn) * facing + np.sin(turn) * left))
        if not given_up:
            tilt = np.radians(sign * LOPSIDED_TILT_DEG)
            frames.append((np.cos(tilt) * up + np.sin(tilt) * facing, np.cos(tilt) * facing - np.sin(tilt) * up))
            frames.append((np.cos(tilt) * up + np.sin(tilt) * left, facing))
    best, best_asymmetry = found, SYMMETRIC
    options = dataclasses.replace(options, refine_facing=False)
    for other_up, other_facing in frames:
        other = _segment_and_refine(cloud, CanonicalFrame.from_orientation(other_up, other_facing, frame.origin),
                                    options, clock)
        asymmetry = limb_asymmetry(other.refined)
        if asymmetry < best_asymmetry and np.mean(other.confidence) >= np.mean(confidence):
            best, best_asymmetry = other, asymmetry
    return best


def _skeleton_frame(frame, joints, given_up: bool):
    """The frame turned to the up and facing that the refined joints (canonical) give
    (orient.skeleton_frame), unless that tilts it by more than MAX_SKELETON_TILT_DEG or
    turns its facing by more than MAX_SKELETON_TURN_DEG; a given up stands. Returns
    (frame, the joints in it)."""
    turned, tilt, turn = _skeleton_reading(frame, joints, given_up)
    if tilt > MAX_SKELETON_TILT_DEG or turn > MAX_SKELETON_TURN_DEG:
        return frame, joints
    return turned, turned.to_canonical(frame.to_input(joints))


def _skeleton_reading(frame, joints, given_up: bool):
    """The frame that orient.skeleton_frame reads from the refined joints (canonical),
    a given up standing, and how far it tilts up and turns the facing (degrees)."""
    up, facing = skeleton_frame(joints)
    if given_up:
        up = np.array([0.0, 1.0, 0.0])
    turned = CanonicalFrame.from_orientation(frame.rotation.T @ up, frame.rotation.T @ facing, frame.origin)
    return turned, angle_deg(up, [0, 1, 0]), angle_deg(facing, [0, 0, 1])


def _skeleton_check(cloud, options, clock, found, given_up: bool):
    """A skeleton read far from its frame's facing: when the skeleton frame turns it
    by SKELETON_RECHECK_DEG to SKELETON_RECHECK_MAX_DEG (within the tilt limit),
    segment the cloud in the turned frame and take that when the skeleton found there
    agrees (turns it by less than SKELETON_RECHECK_DEG).

    A skeleton found in a frame 40 to 60 degrees off is read less surely than one found
    near its own frame, which the segmenter was trained on. Chosen on the synthetic
    val split (150 scans x 4 rotations, skeleton frame run 2): it set 000821/3 right
    (44.1 -> 3.1 degrees; the first reading, 60.1 degrees, was over the turn limit) and
    moved no other rig by 5 degrees; 4 % of the val skeletons are segmented again."""
    turned, tilt, turn = _skeleton_reading(found.frame, found.refined, given_up)
    if tilt > MAX_SKELETON_TILT_DEG or not SKELETON_RECHECK_DEG < turn <= SKELETON_RECHECK_MAX_DEG:
        return found
    other = _segment_and_refine(cloud, turned, dataclasses.replace(options, refine_facing=False), clock)
    _, tilt, turn = _skeleton_reading(other.frame, other.refined, given_up)
    agrees = tilt <= MAX_SKELETON_TILT_DEG and turn < SKELETON_RECHECK_DEG
    return other if agrees else found


def template_joints(canonical, radii):
    """The template baseline: the mean training skeleton (stored with the segmentation
    weights, in units of the cloud's extent along each canonical axis) scaled to this
    cloud's extents. Confidence 0.5 everywhere."""
    from .segment import template

    low, high = canonical.min(0), canonical.max(0)
    return low + template() * (high - low), np.full(len(JOINT_NAMES), 0.5)


def _facing_correction(joints, min_turn_deg: float = 5.0):
    """The body's front from its own joints (canonical frame): perpendicular to the
    hip and shoulder lines, on the side of +Z. Returns it as a canonical direction when
    it differs from +Z by more than `min_turn_deg`, else None.

    It only refines the facing, by less than a quarter turn: front and back are the
    orientation's half-turn check's to settle. (Turning to where the toes point, as
    before it, flipped more scans than it fixed: orientation run 5 on 150 test scans,
    PCK 86.0 % with the toes, 88.8 % without; 8 swaps against 3.)"""
    j = JOINT_INDEX
    left = (joints[j["l_hip"]] - joints[j["r_hip"]]) + (joints[j["l_shoulder"]] - joints[j["r_shoulder"]])
    left[1] = 0.0
    if np.linalg.norm(left) < 1e-6:
        return None
    front = np.cross(unit(left), [0.0, 1.0, 0.0])
    if front[2] < 0:
        front = -front
    angle = np.degrees(np.arctan2(front[0], front[2]))
    return front if abs(angle) > min_turn_deg else None
