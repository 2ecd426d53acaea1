"""Each joint's confidence: the probability that it lies within 5 cm of where it should.

The segmentation's attention alone says how sure the network is of a joint's points,
not whether the joint is right: a hand folded onto the belly gets many confident
points, and a Rocketbox spine sits 5 cm from where the training skeleton puts it. So
the pipeline measures, per joint, what else tells a wrong joint (`evidence`: how the
points and their votes agree, how far the refinement moved it, whether its bone lies
inside the body and matches its mirror bone and the body's size) and a logistic model
(`Calibration`) turns that into a probability. The model has an intercept and slopes
per joint, drawn towards slopes the joints share; it is fitted by
`scanrig train confidence` on rigged scans whose truth is known (docs/MODEL_CARD.md).
"""
from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit
from scipy.spatial import cKDTree

from .limbs import outside_share
from .skeleton import CHILDREN, DEPTH_ORDER, MIRROR, N_JOINTS, PARENTS

FEATURES = ("attention", "points", "certainty", "vote_spread", "refine_move", "bone_outside",
            "bone_asymmetry", "bone_length", "joint_outside", "scan_attention", "votes_near", "thickness",
            "open_rays")
# which way each feature may move the probability (+1 up, -1 down, 0 either): a bone
# through the air or votes far apart never make a joint more likely right, even where
# the fitting scans hold too few such joints to say so
SIGNS = (1, 0, 1, -1, -1, -1, -1, -1, -1, 1, 1, 0, -1)
LENGTH = FEATURES.index("bone_length")  # standardised per joint (a bone too long or too short is suspect)
NEAR_M = 0.05              # the confidence is the probability of being this near
# in the fit, a synthetic scan weighs this much against a real one: real scans miss in
# ways synthetic ones rarely do (another skeleton's convention, layered clothes), while
# synthetic ones bring the poses realval lacks
SYNTHETIC_WEIGHT = 0.05
MIN_SCALE = 1e-3           # a feature that hardly varies in the fit is not magnified past this
SHIPPED = Path(__file__).parent / "weights" / "confidence.json"
FORMAT = "scanrig.confidence/1"


def _bone_lengths(joints) -> np.ndarray:
    """(21,) each joint's bone from its parent (the root's: to its first child)."""
    other = [CHILDREN[k][0] if p < 0 else p for k, p in enumerate(PARENTS)]
    return np.linalg.norm(joints - joints[other], axis=1)


def evidence(centers, radii, parts, extracted, attention_confidence, refined, attention_threshold=0.3,
             open_rays=None) -> np.ndarray:
    """(21, len(FEATURES)) what tells each joint's reliability; canonical metres.

    parts: the segmentation (labels, probabilities, attention, votes); extracted: the
    joints before the refinement, refined: after it (and after the limb ends);
    attention_confidence: joints.extract_joints's confidence from the attention;
    open_rays (21,): InteriorCloud.open_share at the refined joints (a joint by a cut
    that left the scan open, where a scanner missed the feet or a hand, is placed from
    a limb the cut shortened; None: all enclosed)."""
    labels = parts.labels
    tree = cKDTree(centers)
    spread, near, certainty, outside = np.full(N_JOINTS, 2.0), np.zeros(N_JOINTS), np.zeros(N_JOINTS), np.zeros(N_JOINTS)
    for k in range(N_JOINTS):
        mine = labels == k
        sure = mine & (parts.attention >= attention_threshold)
        if sure.any():
            weight = parts.attention[sure] + 1e-9
            gap = np.linalg.norm(parts.votes[sure] - extracted[k], axis=1)
            spread[k] = np.sqrt(np.average(gap ** 2, weights=weight)) / NEAR_M
            # the share of the points' own guesses that land near the joint given
            near[k] = np.average(np.linalg.norm(parts.votes[sure] - refined[k], axis=1) <= NEAR_M, weights=weight)
        if mine.any():
            certainty[k] = parts.probabilities[mine, k].mean()
        parent = PARENTS[k] if PARENTS[k] >= 0 else CHILDREN[k][0]
        outside[k] = outside_share(tree, radii, refined[parent], refined[k])
    length = np.maximum(_bone_lengths(refined), 1e-6)
    distance, index = tree.query(refined, k=min(16, len(radii)))
    columns = {
        "attention": attention_confidence,
        "points": np.log1p(np.bincount(labels, minlength=N_JOINTS) * N_JOINTS / max(len(labels), 1)),
        "certainty": certainty,
        "vote_spread": spread,
        "refine_move": np.linalg.norm(refined - extracted, axis=1) / NEAR_M,
        "bone_outside": outside,
        "bone_asymmetry": np.abs(np.log(length / length[list(MIRROR)])),
        "bone_length": np.log(length / length.sum()),
        "joint_outside": np.clip((distance - radii[index]).min(axis=1) / NEAR_M, -2.0, 4.0),
        "scan_attention": np.full(N_JOINTS, np.mean(attention_confidence)),
        "votes_near": near,
        # the body's thickness there, against its size (clothing and hair make it thicker)
        "thickness": radii[index[:, :8]].mean(axis=1) / length.sum(),
        "open_rays": np.zeros(N_JOINTS) if open_rays is None else _down_the_limb(np.asarray(open_rays, float)),
    }
    return np.stack([columns[name] for name in FEATURES], axis=1).astype(float)


def _down_the_limb(values) -> np.ndarray:
    """(21,) each joint's value or, along a limb (a joint with one child), the largest
    of its own and those below it: a limb cut short shortens every bone of it, so its
    knee is as much a guess as the ankle by the cut."""
    out = np.array(values, float)
    for k in reversed(DEPTH_ORDER):  # children first
        if len(CHILDREN[k]) == 1:
            out[k] = max(out[k], out[CHILDREN[k][0]])
    return out


def _lengths_scored(features, length_mean, length_scale) -> np.ndarray:
    """The evidence with bone_length made the absolute z-score of its joint's log-length."""
    x = np.array(features, float)
    x[..., LENGTH] = np.abs(x[..., LENGTH] - length_mean) / length_scale
    return x


@dataclasses.dataclass
class Calibration:
    """A logistic model of P(joint within NEAR_M | evidence).

    mean, scale (F,): the standardisation of the evidence (bone_length is made the
    absolute z-score of its joint's log-length, from length_mean, length_scale (21,));
    intercept (21,), slopes (21, F): per joint."""
    mean: np.ndarray
    scale: np.ndarray
    length_mean: np.ndarray
    length_scale: np.ndarray
    intercept: np.ndarray
    slopes: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    def design(self, features) -> np.ndarray:
        """(..., 21, F) evidence -> the standardised design the slopes multiply."""
        return (_lengths_scored(features, self.length_mean, self.length_scale) - self.mean) / self.scale

    def probability(self, features) -> np.ndarray:
        """(..., 21) the probability that each joint lies within NEAR_M."""
        x = self.design(features)
        return expit(self.intercept + np.sum(x * self.slopes, axis=-1))

    def to_json(self) -> dict:
        arrays = {f.name: np.round(getattr(self, f.name), 6).tolist()
                  for f in dataclasses.fields(self) if f.name != "meta"}
        return {"format": FORMAT, "features": list(FEATURES), **arrays, "meta": self.meta}

    @classmethod
    def from_json(cls, data: dict) -> "Calibration":
        if data.get("format") != FORMAT or data.get("features") != list(FEATURES):
            raise ValueError(f"not a {FORMAT} file for the features {FEATURES}")
        return cls(**{f.name: np.asarray(data[f.name], float) for f in dataclasses.fields(cls) if f.name != "meta"},
                   meta=data.get("meta", {}))


@functools.lru_cache(maxsize=1)
def shipped_calibration() -> Calibration:
    return Calibration.from_json(json.loads(SHIPPED.read_text()))


def fit_calibration(features, near, *, weights=None, l2: float = 1.0, l2_joint: float = 3.0,
                    meta: dict | None = None) -> Calibration:
    """Fit a Calibration by maximum likelihood, each slope of the sign SIGNS allows,
    with L2 penalties: l2 on the slopes' mean over the joints, l2_joint on each joint's
    departure from that mean (and from the mean intercept), so that a joint seen wrong
    only a few times keeps the others' slopes.

    features (N, 21, F) evidence of N rigged scans, near (N, 21) bool: within NEAR_M,
    weights (N,): each scan's weight in the likelihood (default 1)."""
    features = np.asarray(features, float)
    near = np.asarray(near, float)
    weights = np.ones(len(near)) if weights is None else np.asarray(weights, float)
    length_mean = features[..., LENGTH].mean(axis=0)
    length_scale = np.maximum(features[..., LENGTH].std(axis=0), MIN_SCALE)
    staged = _lengths_scored(features, length_mean, length_scale)
    n_features = features.shape[-1]
    mean = staged.reshape(-1, n_features).mean(axis=0)
    scale = np.maximum(staged.reshape(-1, n_features).std(axis=0), MIN_SCALE)
    x = (staged - mean) / scale

    def loss(theta):
        intercept, slopes = theta[:N_JOINTS], theta[N_JOINTS:].reshape(N_JOINTS, n_features)
        logit = intercept + np.sum(x * slopes, axis=-1)
        # -log likelihood: log(1 + e^z) - y z, stably
        nll = np.sum(weights[:, None] * (np.logaddexp(0.0, logit) - near * logit))
        g_logit = weights[:, None] * (expit(logit) - near)
        shared = slopes.mean(axis=0)
        own, centred = slopes - shared, intercept - intercept.mean()
        penalty = l2 * np.sum(shared ** 2) + l2_joint * (np.sum(own ** 2) + np.sum(centred ** 2))
        g_slopes = np.einsum("nj,njf->jf", g_logit, x) + 2 * l2 * shared / N_JOINTS + 2 * l2_joint * own
        return nll + penalty, np.concatenate([g_logit.sum(axis=0) + 2 * l2_joint * centred, g_slopes.reshape(-1)])

    sign_bounds = {1: (0.0, None), -1: (None, 0.0), 0: (None, None)}
    bounds = [(None, None)] * N_JOINTS + [sign_bounds[sign] for sign in SIGNS] * N_JOINTS
    theta = np.zeros(N_JOINTS + N_JOINTS * n_features)
    result = minimize(loss, theta, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": 5000})
    return Calibration(mean=mean, scale=scale, length_mean=length_mean, length_scale=length_scale,
                       intercept=result.x[:N_JOINTS], slopes=result.x[N_JOINTS:].reshape(N_JOINTS, n_features),
                       meta=meta or {})


def calibration_error(probability, near, bins: int = 10) -> float:
    """Expected calibration error: over `bins` equal-width bins of the probability, the
    share of joints in each times |its mean probability - its share within NEAR_M|."""
    probability, near = np.ravel(probability), np.ravel(near).astype(float)
    which = np.minimum((probability * bins).astype(int), bins - 1)
    total = 0.0
    for b in range(bins):
        inside = which == b
        if inside.any():
            total += inside.mean() * abs(probability[inside].mean() - near[inside].mean())
    return float(total)


def rigged_evidence(cases, cache: Path, *, progress: bool = False) -> dict:
    """Rig each case (eval.load_cases) and keep its joints' evidence and its scores:
    {"records": eval.score's dicts, "evidence": (N, 21, F), "errors": (N, 21) metres},
    refused cases left out. One small file per case in `cache`, so a stopped run goes on."""
    from .eval import rig_each, score
    from .io import atomic_write
    from .pipeline import RigOptions

    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    cases = list(cases)

    def path_of(case):
        return cache / (case.name.replace("/", "__") + ".npz")

    todo = [c for c in cases if not path_of(c).exists()]
    for case, found in rig_each(todo, RigOptions(skin=False), progress=progress, total=len(todo)):
        stored = ({"refused": found} if isinstance(found, str)
                  else {"evidence": found.evidence, "record": json.dumps(score(case, found))})
        with atomic_write(path_of(case)) as f:  # a stopped run leaves no half-written case
            np.savez(f, **stored)
    records, features = [], []
    for case in cases:
        with np.load(path_of(case)) as stored:
            if "evidence" in stored:
                records.append(json.loads(str(stored["record"])))
                features.append(stored["evidence"])
    return {"records": records, "evidence": np.array(features).reshape(-1, N_JOINTS, len(FEATURES)),
            "errors": np.array([r["joint_errors_m"] for r in records]).reshape(-1, N_JOINTS)}


def fitting_set(folder, cache, *, turns: int, seed: int = 0, posed: bool = False, kinds=None,
                progress: bool = False) -> dict:
    """The rigged scans of a folder to fit on (a synthetic dataset's val split, or a
    folder shaped like realval, its meshes `posed` and given as `kinds` of input as
    eval.load_cases makes them), `turns` seeded SO(3) turns each with scan damage (or
    as each kind): {"evidence" (N, 21, F), "near" (N, 21) bool, "subjects" (N,),
    "weights" (N,)}."""
    from .eval import is_synthetic, load_cases

    cases = load_cases(folder, rotate_mode="so3", damage="scan", repeats=turns, seed=seed, split="val", posed=posed,
                       kinds=kinds)
    return as_fitting_set(rigged_evidence(cases, cache, progress=progress), synthetic=is_synthetic(folder))


def as_fitting_set(rigged: dict, *, synthetic: bool) -> dict:
    """rigged_evidence's answer as a set to fit on (see fitting_set)."""
    subjects = np.array([r["name"].split("/")[0] for r in rigged["records"]])
    return {"evidence": rigged["evidence"], "near": rigged["errors"] <= NEAR_M, "subjects": subjects,
            "weights": np.full(len(subjects), SYNTHETIC_WEIGHT if synthetic else 1.0)}


def fit_sets(sets, *, leave_out: str | None = None, meta: dict | None = None) -> Calibration:
    """fit_calibration on fitting_sets together, without the subject `leave_out`."""
    keep = [s["subjects"] != leave_out for s in sets]
    return fit_calibration(np.concatenate([s["evidence"][k] for s, k in zip(sets, keep)]),
                           np.concatenate([s["near"][k] for s, k in zip(sets, keep)]),
                           weights=np.concatenate([s["weights"][k] for s, k in zip(sets, keep)]), meta=meta)
