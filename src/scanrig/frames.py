"""The frame search: in which canonical frame the cloud is read.

The orientation networks give a first frame, and now and then they are wrong in a way
that reading the cloud there shows: a body segmented from behind, upside down or some
way off gives joints that the extractor trusts less and the refinement moves more,
limbs of unequal lengths, toes pointing back, knees bending forwards, a skeleton whose
own frame (orient.skeleton_frame) disagrees, a frame the half-turn network doubts.
`settle_frame` reads the cloud (`read`: segment, extract, refine) in the first frame
and in the frames around the best so far (`candidates`: the half turns, turns of 45
deg about up, the skeleton's own frame), each frame once, and keeps the most plausible
(`plausibility`: a logistic model of those signs, fitted by `scanrig train search` on
the synthetic val rigs, weights/frame_search.json). It stops when the best is sure or
its budget of readings is spent.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

from .confidence import evidence, shipped_calibration
from .joints import extract_joints
from .limbs import limb_ends
from .metrics import angle_deg
from .orient import MAX_SKELETON_TILT_DEG, CanonicalFrame, skeleton_frame, upside_down
from .orient import shipped_model as orientation_model
from .refine import refine_joints
from .segment import Segmentation, segment
from .skeleton import JOINT_INDEX, limb_asymmetry

SHIPPED = Path(__file__).parent / "weights" / "frame_search.json"
FORMAT = "scanrig.frame_search/1"
# every frame is rounded to this (its up and facing, unitless; its origin, metres) before
# segmenting: the segmenter's point sampling magnifies a frame's last bits, which the
# BLAS's thread count changes (one thread or two swapped a realval scan's facing)
FRAME_STEP = 1e-4
SIGNS = ("confidence", "refine_move", "asymmetry", "toes_ahead", "knees_back", "skeleton_tilt", "skeleton_turn",
         "half_turn", "expected_pck", "weakest_joint")
KINDS = ("turned round", "upside down about left", "upside down about facing", "skeleton frame",
         "turned left", "turned right")


@dataclasses.dataclass
class FrameSearchOptions:
    """How far the frame search looks. Its plausibility model and when it is sure come
    with the weights (weights/frame_search.json)."""
    budget: int = 16           # readings at most, the first one included
    turn_deg: float = 45.0     # the turned candidates, about up


@dataclasses.dataclass
class Reading:
    """What the cloud says in one frame: the frame it was segmented in (snapped, its
    facing corrected from the joints), the joints extracted there (21, 3, canonical)
    with their attention confidence (21,), the segmentation, the joints refined
    (21, 3, canonical), their evidence (confidence.evidence, (21, F)) and the signs of
    its plausibility (len(SIGNS),); the last two only when the joints are refined."""
    frame: CanonicalFrame
    joints: np.ndarray
    confidence: np.ndarray
    parts: Segmentation
    refined: np.ndarray
    evidence: np.ndarray | None = None
    signs: np.ndarray | None = None


def read(cloud, frame, options, clock, *, refine_facing: bool, given_up: bool = False) -> Reading:
    """Segment the cloud in `frame`, extract the joints (and once more facing the
    joints' own front when that differs and `refine_facing`), refine them and send
    end joints off their limbs to the limbs' ends. options: a RigOptions; given_up:
    the frame's up is known (the user's, or a floor's)."""
    frame = frame.snapped(FRAME_STEP, keep_up=_user_up(options))
    canonical = frame.to_canonical(cloud.centers)
    parts = segment(canonical, cloud.radii, graph=cloud.segment_graph)
    clock.lap("segment")
    joints, confidence = extract_joints(canonical, cloud.radii, parts.labels, parts.attention, parts.votes,
                                        options.joints)
    clock.lap("joints")
    if refine_facing:
        turn = facing_correction(joints)
        if turn is not None:
            frame = CanonicalFrame.from_orientation(frame.rotation[1], frame.rotation.T @ turn, frame.origin)
            return read(cloud, frame, options, clock, refine_facing=False, given_up=given_up)
    if not options.refine_joints:
        return Reading(frame, joints, confidence, parts, joints)
    refined = refine_joints(canonical, cloud.radii, parts, joints)
    if options.limb_ends:
        ended, moved = limb_ends(canonical, cloud.radii, refined, cloud.graph)
        if moved.any():
            refined = np.where(moved[:, None], refine_joints(canonical, cloud.radii, parts, ended), refined)
    joint_evidence = evidence(canonical, cloud.radii, parts, joints, confidence, refined,
                              options.joints.attention_threshold, cloud.open_share(frame.to_input(refined)))
    clock.lap("joints")
    return Reading(frame, joints, confidence, parts, refined, joint_evidence,
                   reading_signs(cloud, frame, joints, confidence, refined, joint_evidence, given_up))


def _user_up(options) -> bool:
    from .pipeline import parse_up  # the pipeline imports this module

    return parse_up(options.up) is not None


def facing_correction(joints, min_turn_deg: float = 5.0):
    """The body's front from its own joints (canonical frame): perpendicular to the
    hip and shoulder lines, on the side of +Z. Returns it as a canonical direction when
    it differs from +Z by more than `min_turn_deg`, else None.

    It only refines the facing, by less than a quarter turn: front and back are the
    frame search's to settle."""
    j = JOINT_INDEX
    left = (joints[j["l_hip"]] - joints[j["r_hip"]]) + (joints[j["l_shoulder"]] - joints[j["r_shoulder"]])
    left[1] = 0.0
    if np.linalg.norm(left) < 1e-6:
        return None
    front = np.cross(left / np.linalg.norm(left), [0.0, 1.0, 0.0])
    if front[2] < 0:
        front = -front
    angle = np.degrees(np.arctan2(front[0], front[2]))
    return front if abs(angle) > min_turn_deg else None


def skeleton_reading(frame, joints, given_up: bool):
    """The frame that orient.skeleton_frame reads from the refined joints (canonical),
    a given up standing, and how far it tilts up and turns the facing (degrees)."""
    up, facing = skeleton_frame(joints)
    if given_up:
        up = np.array([0.0, 1.0, 0.0])
    turned = CanonicalFrame.from_orientation(frame.rotation.T @ up, frame.rotation.T @ facing, frame.origin)
    return turned, angle_deg(up, [0, 1, 0]), angle_deg(facing, [0, 0, 1])


# ---------------------------------------------------------------- plausibility

def reading_signs(cloud, frame, joints, confidence, refined, joint_evidence, given_up: bool) -> np.ndarray:
    """(len(SIGNS),) what tells a reading in the right frame from one in a wrong one:
    the joints' mean attention confidence, how far the refinement moved them (in 5 cm),
    the limbs' asymmetry, how far the toes point forwards and the knees bend backwards
    (sines, both feet and knees averaged), how far the skeleton's own frame tilts and
    turns it (in quarter turns), the half-turn network's log-probability that no half
    turn puts the frame right, and from the calibrated confidence (the probability of
    each joint being within 5 cm, from its evidence) its mean, the PCK@5cm it
    expects, and its least (a hand folded onto the belly)."""
    toes, knees = legs_signs(refined)
    _, tilt, turn = skeleton_reading(frame, refined, given_up)
    model = orientation_model()
    half_turn = 0.0
    if model.flip_net is not None:
        posterior = model.half_turn_posterior(cloud.centers, cloud.radii, frame.rotation[1], frame.rotation[2])
        half_turn = float(np.log(max(posterior[0], 1e-6)))
    calibrated = shipped_calibration().probability(joint_evidence)
    return np.array([np.mean(confidence), np.linalg.norm(refined - joints, axis=1).mean() / 0.05,
                     limb_asymmetry(refined), toes, knees, tilt / 90.0, turn / 90.0, half_turn,
                     np.mean(calibrated), np.min(calibrated)])


def legs_signs(joints) -> tuple[float, float]:
    """How far a skeleton's (canonical joints) toes point forwards (+Z) and its knees
    bend backwards, as sines averaged over both legs: toes point forwards and knees
    bend backwards on standing, sitting, kneeling and leaping bodies alike, and the
    segmenter finds the feet (they stick out) even where every network takes a body
    seen from behind for its front."""
    j = JOINT_INDEX
    toes, knees = [], []
    for s in "lr":
        foot = joints[j[f"{s}_toe"]] - joints[j[f"{s}_ankle"]]
        toes.append(foot[2] / max(np.linalg.norm(foot), 1e-9))
        thigh = joints[j[f"{s}_knee"]] - joints[j[f"{s}_hip"]]
        shin = joints[j[f"{s}_ankle"]] - joints[j[f"{s}_knee"]]
        knees.append(np.cross(thigh, shin)[0] / max(np.linalg.norm(thigh) * np.linalg.norm(shin), 1e-9))
    return float(np.mean(toes)), float(np.mean(knees))


@dataclasses.dataclass
class Plausibility:
    """A logistic model of P(a reading is as good as any frame's | its signs), with
    `sure`: the plausibility at which the search stops; `switch`: how much higher a
    reading's log-odds must be than the best's to replace it (two readings of a scan
    that are as good differ by chance); and `order`: the candidate kinds in the order
    they are read."""
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    intercept: float
    sure: float
    switch: float = 0.0
    order: tuple = KINDS
    meta: dict = dataclasses.field(default_factory=dict)

    def log_odds(self, signs) -> np.ndarray:
        return self.intercept + ((np.asarray(signs, float) - self.mean) / self.scale) @ self.weights

    def __call__(self, signs) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.log_odds(signs)))

    def to_json(self) -> dict:
        return {"format": FORMAT, "signs": list(SIGNS), "mean": np.round(self.mean, 6).tolist(),
                "scale": np.round(self.scale, 6).tolist(), "weights": np.round(self.weights, 6).tolist(),
                "intercept": round(float(self.intercept), 6), "sure": self.sure, "switch": self.switch,
                "order": list(self.order), "meta": self.meta}

    @classmethod
    def from_json(cls, data: dict) -> Plausibility:
        if data.get("format") != FORMAT or data.get("signs") != list(SIGNS) or set(data["order"]) != set(KINDS):
            raise ValueError(f"not a {FORMAT} file for the signs {SIGNS}")
        return cls(np.asarray(data["mean"], float), np.asarray(data["scale"], float),
                   np.asarray(data["weights"], float), float(data["intercept"]), float(data["sure"]),
                   float(data["switch"]), tuple(data["order"]), data.get("meta", {}))


@functools.lru_cache(maxsize=1)
def shipped_plausibility() -> Plausibility:
    return Plausibility.from_json(json.loads(SHIPPED.read_text()))


# ---------------------------------------------------------------- the search

def candidates(cloud, reading: Reading, options: FrameSearchOptions, given_up: bool) -> dict:
    """{kind: (frame, refine_facing)}: the frames around a reading's worth reading too.
    With the up given, only those that keep it (turned round, turned about up, the
    skeleton's facing)."""
    left, up, facing = reading.frame.rotation
    origin = reading.frame.origin
    frames = {"turned round": (up, -facing)}
    turn = np.radians(options.turn_deg)
    frames["turned left"] = (up, np.cos(turn) * facing + np.sin(turn) * left)
    frames["turned right"] = (up, np.cos(turn) * facing - np.sin(turn) * left)
    if not given_up:
        flipped = upside_down(cloud, up)
        frames["upside down about left"] = (flipped, -facing)
        frames["upside down about facing"] = (flipped, facing)
    turned, tilt_deg, _ = skeleton_reading(reading.frame, reading.refined, given_up)
    if tilt_deg <= MAX_SKELETON_TILT_DEG:
        frames["skeleton frame"] = (turned.rotation[1], turned.rotation[2])
    # a frame turned upside down gets its facing from the joints again
    return {kind: (CanonicalFrame.from_orientation(u, f, origin), kind.startswith("upside down"))
            for kind, (u, f) in frames.items()}


def _key(frame) -> bytes:
    """Frames this alike (their axes within about 1e-3) are read once."""
    return np.round(frame.rotation / 1e-3).astype(np.int64).tobytes()


def settle_frame(cloud, first: Reading, options, clock, *, given_up: bool,
                 plausibility: Plausibility | None = None) -> Reading:
    """The most plausible reading of the cloud. Around `first`, the candidates are read
    in the plausibility model's order (a reading replaces the best when its log-odds
    beat the best's by the model's `switch`), then around the new best if there is
    one, and so on, each frame once, until the best is sure or options.search.budget
    readings are spent. options: a RigOptions (its
    refine_facing decides only for the upside-down frames)."""
    plausibility = plausibility or shipped_plausibility()
    seen = {_key(first.frame)}

    def around(centre):
        ring = candidates(cloud, centre, options.search, given_up)
        return {kind: functools.partial(read_once, frame, refine_facing) for kind, (frame, refine_facing) in ring.items()}

    def read_once(frame, refine_facing):
        if _key(frame) in seen:
            return None
        seen.add(_key(frame))
        other = read(cloud, frame, options, clock, refine_facing=refine_facing and options.refine_facing,
                     given_up=given_up)
        seen.add(_key(other.frame))
        return other

    best, _ = _search(first, lambda r: float(plausibility.log_odds(r.signs)), around, plausibility,
                      options.search.budget)
    return best


def _search(first, score, around, plausibility: Plausibility, budget: int):
    """The search itself, on any kind of reading: score(reading) -> its log-odds;
    around(reading) -> {kind: a function giving that candidate's reading, or None where
    it was read already}. Returns (the best reading, the readings spent)."""
    sure = np.log(plausibility.sure / (1.0 - plausibility.sure)) if plausibility.sure < 1 else np.inf
    best, best_score, spent, centre = first, score(first), 1, first
    while spent < budget and best_score < sure:
        ring = around(centre)
        for kind in plausibility.order:
            if spent >= budget or best_score >= sure:
                break
            other = ring[kind]() if kind in ring else None
            if other is None:
                continue
            spent += 1
            other_score = score(other)
            if other_score >= best_score + plausibility.switch:
                best, best_score = other, other_score
        if best is centre:
            break  # nothing around it is more plausible
        centre = best
    return best, spent


# ---------------------------------------------------------------- fitting

def all_readings(cloud, first: Reading, options, clock, *, given_up: bool) -> dict:
    """{kind: Reading} for every candidate around `first` (and "first" itself): what
    `scanrig train search` fits on."""
    found = {"first": first}
    for kind, (frame, refine_facing) in candidates(cloud, first, options.search, given_up).items():
        found[kind] = read(cloud, frame, options, clock, refine_facing=refine_facing and options.refine_facing,
                           given_up=given_up)
    return found


def fit_plausibility(records, *, margin: float = 0.05, l2: float = 1.0, max_loss: float = 0.001,
                     budget: int | None = None, meta: dict | None = None) -> Plausibility:
    """Fit the model on collected readings (`collect`'s records): a reading is good when
    its PCK@5cm is within `margin` of the best frame around its scan's first reading;
    an L2-penalised logistic regression of good on the signs. The kinds are read in the
    order of how often each beats the first by more than `margin` (KINDS' order among
    equals); `switch` is the 95th percentile of the chance difference in log-odds
    between two readings of a scan that are as good (the first frame and the skeleton
    frame's, a few degrees apart, where their PCK is the same); `sure` is the lowest
    plausibility (in steps of 0.05 from 0.5) at which stopping early loses at most
    `max_loss` of PCK@5cm on these scans against never stopping early."""
    from scipy.optimize import minimize

    budget = budget or FrameSearchOptions().budget
    signs, good = [], []
    for record in records:
        readings = record["readings"]
        top = max(r["pck"] for r in readings.values())
        for reading in readings.values():
            signs.append(reading["signs"])
            good.append(reading["pck"] >= top - margin)
    signs, good = np.asarray(signs, float), np.asarray(good, float)
    mean, scale = signs.mean(axis=0), np.maximum(signs.std(axis=0), 1e-6)
    x = (signs - mean) / scale

    def loss(theta):
        z = theta[0] + x @ theta[1:]
        p = 1.0 / (1.0 + np.exp(-z))
        nll = np.sum(np.logaddexp(0.0, z) - good * z) + l2 * np.sum(theta[1:] ** 2)
        return nll, np.concatenate([[np.sum(p - good)], x.T @ (p - good) + 2 * l2 * theta[1:]])

    theta = minimize(loss, np.zeros(x.shape[1] + 1), jac=True, method="L-BFGS-B").x
    beats = {kind: sum(r["readings"][kind]["pck"] > r["readings"]["first"]["pck"] + margin
                       for r in records if kind in r["readings"]) for kind in KINDS}
    order = tuple(sorted(KINDS, key=lambda kind: -beats[kind]))  # sorted() is stable
    model = Plausibility(mean, scale, theta[1:], float(theta[0]), 1.0, 0.0, order)
    # the chance difference between two readings of a scan that are as good: the first
    # and the skeleton frame's (a few degrees apart) where their PCK is the same
    jitter = [abs(model.log_odds(r["readings"]["skeleton frame"]["signs"]) - model.log_odds(r["readings"]["first"]["signs"]))
              for r in records if "skeleton frame" in r["readings"]
              and abs(r["readings"]["skeleton frame"]["pck"] - r["readings"]["first"]["pck"]) < 1e-9]
    model.switch = round(float(np.percentile(jitter, 95)), 2) if jitter else 0.0
    never, _ = simulate(records, model, budget)
    for sure in np.arange(0.5, 1.0, 0.05):
        model.sure = round(float(sure), 2)
        if simulate(records, model, budget)[0] >= never - max_loss - 1e-9:
            break
    else:
        model.sure = 1.0
    pck, reads = simulate(records, model, budget)
    model.meta = {**(meta or {}), "margin": margin, "l2": l2, "max_loss": max_loss, "budget": budget, "scans": len(records),
                  "pck_first": round(float(np.mean([r["readings"]["first"]["pck"] for r in records])), 4),
                  "pck_searched": round(pck, 4), "readings_per_scan": round(reads, 2)}
    return model


def simulate(records, model: Plausibility, budget: int) -> tuple[float, float]:
    """settle_frame on collected readings: (mean PCK@5cm, mean readings per scan). Where
    the search moves on to a reading that is not the one collected around, it stops."""
    pcks, spent_all = [], []
    for record in records:
        beyond = record["readings"].get(record.get("beyond"))

        def around(centre, record=record, beyond=beyond):
            pool = (record["readings"] if centre is record["readings"]["first"]
                    else record["around"] if centre is beyond else {})
            return {kind: (lambda reading=reading: reading) for kind, reading in pool.items() if kind != "first"}

        best, spent = _search(record["readings"]["first"], lambda r: float(model.log_odds(r["signs"])), around,
                              model, budget)
        pcks.append(best["pck"])
        spent_all.append(spent)
    return float(np.mean(pcks)), float(np.mean(spent_all))


def collect(cases, cache: Path, *, progress: bool = False) -> list:
    """Per case (eval.load_cases): every reading around its first (all_readings) with
    their signs and PCK@5cm, and where a candidate beats the first, the readings around
    that one too (the search moves there, and may go on): one small file per case in
    `cache`, so a stopped run goes on. Refused cases are left out."""
    from tqdm import tqdm

    from .interior import interior_cloud
    from .io import ScanError, atomic_write, load_scan
    from .metrics import joint_errors
    from .pipeline import RigOptions, _Clock, check_cloud, first_frame
    from .units import UNIT_SCALE

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    options = RigOptions(skin=False)
    found = []
    for case in tqdm(list(cases), disable=not progress, desc="read"):
        path = cache / (case.name.replace("/", "__") + ".json")
        if not path.exists():
            record = {"name": case.name}
            try:
                scan = load_scan(case.source, units=case.units)
                cloud = interior_cloud(scan, options.interior)
                check_cloud(cloud)
                clock = _Clock()
                frame, up, _ = first_frame(scan, cloud, options, clock)
                given_up = up is not None
                first = read(cloud, frame, options, clock, refine_facing=True, given_up=given_up)
                truth = case.joints * UNIT_SCALE[case.units]

                def scored(readings):
                    return {kind: {"signs": r.signs.tolist(),
                                   "pck": float(np.mean(joint_errors(r.frame.to_input(r.refined), truth) <= 0.05))}
                            for kind, r in readings.items()}

                readings = all_readings(cloud, first, options, clock, given_up=given_up)
                record["readings"] = scored(readings)
                best = max(readings, key=lambda kind: record["readings"][kind]["pck"])
                if record["readings"][best]["pck"] > record["readings"]["first"]["pck"]:
                    record["beyond"] = best
                    record["around"] = scored(all_readings(cloud, readings[best], options, clock, given_up=given_up))
            except ScanError as error:
                record["refused"] = str(error)
            with atomic_write(path, "w") as f:
                json.dump(record, f)
        record = json.loads(path.read_text())
        if "refused" not in record:
            found.append(record)
    return found
