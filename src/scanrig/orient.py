"""Orientation: the up axis and the facing direction of a body in any 3D rotation, and
the canonical frame they define.

Up: the cloud is put in its principal-axis frame (which removes most of the rotation)
and a small point network (shared MLP, max pooling) regresses the up vector in that
frame; training turns the clouds at random first, so it learns every case the axes
leave open (T-poses, crouches, raised arms). A second network of the same shape then
refines it twice: it sees the cloud turned upright by the current estimate and
regresses the remaining tilt, an easier problem than the first (errors of a few
degrees, not any rotation).

Facing, as the paper: the up-aligned cloud is cut into K horizontal slices, each
becomes a 64x64 binary image, a Vision Transformer predicts one facing vector per
slice and an MLP merges the slice vectors into one.

Half turns: both networks now and then err by half a turn (upside down, or seen from
behind). A third PointNet, on the cloud in the frame so found, names which of the
four half turns that frame is off by; it sees the frame's four half-turned copies
at once and their answers vote.

The skeleton's frame: once the joints are found and refined, a small MLP reads the
true up and facing from them (`skeleton_frame`). The true up of a posed body is
where its pelvis points, which its skeleton's shape tells better than the cloud's
outline; the pipeline turns its frame to that answer last.

Canonical frame: up = +Y, facing = +Z, the character's left = +X, hips at the origin,
metres. `CanonicalFrame` maps the input frame there and back exactly.

The networks are defined in torch (`nets`); rigging runs their ONNX exports.
"""
from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from .geometry import Y, rotation_between, volume_centroid
from .geometry import unit as _unit

WEIGHTS = Path(__file__).parent / "weights" / "orient.pt"
SKELETON_WEIGHTS = Path(__file__).parent / "weights" / "skeleton_frame.onnx"
# the skeleton's frame overrules the networks' up by at most this tilt (degrees), and
# their facing by at most this turn: a body twisted at the waist (a running stride)
# leaves the networks' facing 21 to 25 deg off, and the skeleton frame, trained on
# their errors, right within 1.4 to 5.4 (val, 150 scans x 4 rotations: facing within 20
# deg 96.5 -> 98.3 % with a turn of 45 rather than 20; 30 gave the same). 60 since stop
# 10: a realval child avatar left 47 deg off (its pole dropped), one val scan 49 deg
# off put right, nothing else on val or realval changed; 90 changed only scans wrong
# either way
# a floor gives the up when its normal is within FLOOR_MAX_DEG of the networks' up, or
# of their up's axis when it is at least FLOOR_SURE_AREA of the body's area; a
# scanner's pole when its axis is within POLE_MAX_DEG of the networks' up (level_up)
FLOOR_MAX_DEG = 60.0
FLOOR_SURE_AREA = 0.03
POLE_MAX_DEG = 30.0
MAX_SKELETON_TILT_DEG = 20.0
MAX_SKELETON_TURN_DEG = 60.0
# the half-turn check overrules the networks only when this sure (on the 150 test
# scans run 5 cut facing flips 8 -> 4 at any posterior, 8 -> 3 from 0.8; on 60 realval
# cases it made one flip, below 0.8; run 6, shipped: 8 -> 2, none on realval)
FLIP_MIN_POSTERIOR = 0.8


# ---------------------------------------------------------------- the canonical frame

@dataclasses.dataclass
class Orientation:
    """up, facing : (3,) unit vectors in the input frame (facing is orthogonal to up);
    confidence : float in [0, 1]."""
    up: np.ndarray
    facing: np.ndarray
    confidence: float = 1.0


@dataclasses.dataclass
class CanonicalFrame:
    """The rigid map from an input frame to the canonical one (and back).

    rotation : (3, 3) float, rows are the canonical axes (left, up, facing) in input axes
    origin : (3,) float, the canonical origin (the hips), input frame, metres
    scale : float, metres per input unit
    """
    rotation: np.ndarray
    origin: np.ndarray
    scale: float = 1.0

    @classmethod
    def from_orientation(cls, up, facing, origin, scale: float = 1.0) -> "CanonicalFrame":
        """A frame from up and facing (facing is made orthogonal to up)."""
        up = _unit(np.asarray(up, float))
        facing = np.asarray(facing, float)
        facing = _unit(facing - (facing @ up) * up)
        left = np.cross(up, facing)
        return cls(np.stack([left, up, facing]), np.asarray(origin, float), float(scale))

    def snapped(self, step: float, keep_up: bool = False) -> "CanonicalFrame":
        """The frame with its facing, origin and (unless keep_up: an up the user gave)
        up rounded to multiples of `step`."""
        def grid(vector):
            return np.round(np.asarray(vector, float) / step) * step
        up = self.rotation[1] if keep_up else grid(self.rotation[1])
        return CanonicalFrame.from_orientation(up, grid(self.rotation[2]), grid(self.origin), self.scale)

    def to_canonical(self, points) -> np.ndarray:
        """(n, 3) input-frame points (input units) -> canonical metres."""
        return (np.asarray(points, float) * self.scale - self.origin) @ self.rotation.T

    def to_input(self, points) -> np.ndarray:
        """(n, 3) canonical metres -> input-frame points in input units."""
        return (np.asarray(points, float) @ self.rotation + self.origin) / self.scale

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4): homogeneous input -> canonical."""
        m = np.eye(4)
        m[:3, :3] = self.rotation * self.scale
        m[:3, 3] = -self.rotation @ self.origin
        return m




# ---------------------------------------------------------------- inputs of the networks

def principal_frame(points, weights=None) -> np.ndarray:
    """(3, 3) rotation whose rows are the cloud's principal axes, largest spread first,
    each signed so that the third moment along it is positive (right-handed)."""
    w = np.ones(len(points)) if weights is None else np.asarray(weights, float)
    centred = points - (w @ points) / w.sum()
    cov = (centred * w[:, None]).T @ centred / w.sum()
    _, vectors = np.linalg.eigh(cov)
    axes = vectors[:, ::-1].T.copy()
    skew = np.einsum("ij,nj->ni", axes, centred) ** 3
    axes *= np.where(w @ skew >= 0, 1.0, -1.0)[:, None]
    if np.linalg.det(axes) < 0:
        axes[2] *= -1
    return axes


def up_input(centers, radii, n_points: int, rng=None):
    """The up network's input: (n_points, 4) float32 (x, y, z, r in the principal
    frame, centred, divided by the cloud's RMS size) and that frame (3, 3)."""
    axes = principal_frame(centers, radii ** 3)  # volume weights, as the body's mass
    return _turned_input(centers, radii, axes, n_points, rng), axes


def refine_input(centers, radii, up, n_points: int, rng=None):
    """The refinement network's input: the cloud turned so that `up` is +Y, centred,
    divided by its RMS size, as (n_points, 4) float32 (x, y, z, r), and that turn."""
    turn = align_up(up)
    return _turned_input(centers, radii, turn, n_points, rng), turn


def _turned_input(centers, radii, turn, n_points, rng):
    """(n_points, 4) float32: a subset of the cloud centred on its volume centroid,
    turned by `turn` (3, 3) and divided by its volume-weighted RMS size, with radii."""
    weights = radii ** 3
    centred = centers - volume_centroid(centers, radii)
    size = np.sqrt((weights @ (centred ** 2).sum(1)) / weights.sum())
    index = _choose(len(centers), n_points, rng)
    local = centred[index] @ turn.T / size
    return np.column_stack([local, radii[index] / size]).astype(np.float32)


def _choose(n, k, rng):
    if rng is None:  # inference: a fixed, even subset
        return np.linspace(0, n - 1, k).astype(np.int64) if n >= k else np.arange(k) % n
    return rng.choice(n, k, replace=n < k)


# The four half turns that keep the canonical axes on their lines: none, about up
# (facing backwards), about left (upside down) and about facing (upside down, still
# facing the same way). Each is its own inverse and composing two gives the third: turn i then turn
# j is turn i ^ j (the Klein group on two bits).
HALF_TURNS = np.array([[1.0, 1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, -1.0, -1.0], [-1.0, -1.0, 1.0]])


def flip_input(centers, radii, rows, n_points: int, rng=None):
    """The flip network's input: the cloud in the frame whose rows (left, up, facing)
    are `rows` (3, 3), centred, divided by its RMS size, as (n_points, 4) float32."""
    return _turned_input(centers, radii, rows, n_points, rng)


def align_up(up) -> np.ndarray:
    """(3, 3): the smallest rotation taking `up` to +Y."""
    return rotation_between(up, Y)


def slice_images(centers, radii, up, slices: int, size: int) -> np.ndarray:
    """(slices, size, size) float32 binary images of horizontal slices of the cloud.

    The cloud is turned so that `up` is +Y; slice k holds the spheres whose centre
    lies in the k-th of `slices` equal bands of height, drawn as discs on the X-Z
    plane (image rows: Z, columns: X), in a square window that fits the whole body.
    """
    points = centers @ align_up(up).T
    height = points[:, 1]
    low, high = np.percentile(height, [1, 99])
    band = np.clip(((height - low) / max(high - low, 1e-6) * slices).astype(int), 0, slices - 1)
    # centred on the mean, so that turning the cloud about up turns the image about its centre
    flat = points[:, [0, 2]] - points[:, [0, 2]].mean(axis=0)
    half = np.max(np.linalg.norm(flat, axis=1) + radii) * 1.02
    per_pixel = size / (2 * half)
    centre = (flat + half) * per_pixel - 0.5           # pixel coordinates (col = x, row = z)
    reach = np.maximum(radii * per_pixel, 0.5)          # disc radius in pixels
    images = np.zeros((slices, size, size), np.float32)
    # stamp the discs of each size at once: each centre's nearest pixel plus every
    # offset that fits (by size, as most spheres are small: a few pixels, not the
    # largest one's square)
    span = np.ceil(reach).astype(int)
    for r in np.unique(span):
        group = np.flatnonzero(span == r)
        offsets = np.stack(np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1)), -1).reshape(-1, 2)
        pixel = np.rint(centre[group])[:, None, :] + offsets[None]
        inside = ((pixel - centre[group, None, :]) ** 2).sum(-1) <= reach[group, None] ** 2
        inside &= ((pixel >= 0) & (pixel < size)).all(-1)
        which, _ = np.nonzero(inside)
        col, row = pixel[inside].astype(np.int64).T
        images[band[group[which]], row, col] = 1.0
    return images


def yaw_of(direction, up) -> np.ndarray:
    """(2,) float: a direction in the up-aligned frame's X-Z plane, as (x, z), unit."""
    d = align_up(up) @ np.asarray(direction, float)
    return _unit(np.array([d[0], d[2]]))


def turn_slices(images, yaws, angle):
    """Turn slice images (b, k, h, w) float32 and their facing (b, 2) as (x, z) by
    `angle` (b,) radians about up: (turned images, binary; turned facing)."""
    b, k, h, w = images.shape
    turned = np.stack([(_turn_matrix(float(a), h, w) @ image.reshape(k, h * w).T).T
                       for a, image in zip(angle, images)])
    turned = (turned > 0.5).astype(np.float32).reshape(b, k, h, w)
    c, s = np.cos(angle), np.sin(angle)
    x, z = yaws[:, 0], yaws[:, 1]
    return turned, np.stack([c * x + s * z, -s * x + c * z], axis=1).astype(np.float32)


@functools.lru_cache(maxsize=64)  # inference turns by the same few angles every time
def _turn_matrix(angle: float, h: int, w: int):
    """(h w, h w) sparse: an image's pixels turned by `angle` about its centre, each
    resampled bilinearly at the inverse turn of its centre, zeros outside (what
    torch's affine_grid and grid_sample do); 4 weights a row."""
    import scipy.sparse as sp

    c, s = np.cos(angle), np.sin(angle)
    # pixel centres in [-1, 1]; points turn by [[c, s], [-s, c]] on (x, z)
    gx, gy = np.meshgrid((2 * np.arange(w) + 1) / w - 1, (2 * np.arange(h) + 1) / h - 1)
    col = (((c * gx - s * gy + 1) * w - 1) / 2).ravel()
    row = (((s * gx + c * gy + 1) * h - 1) / 2).ravel()
    col0, row0 = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
    rows, cols, weights = [], [], []
    for r in (row0, row0 + 1):
        for q in (col0, col0 + 1):
            inside = (r >= 0) & (r < h) & (q >= 0) & (q < w)
            rows.append(np.flatnonzero(inside))
            cols.append((r * w + q)[inside])
            weights.append(((1 - np.abs(row - r)) * (1 - np.abs(col - q)))[inside])
    return sp.csr_matrix((np.concatenate(weights).astype(np.float32), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(h * w, h * w))


# ---------------------------------------------------------------- the networks

@dataclasses.dataclass
class OrientConfig:
    """Hyper-parameters, saved with the weights."""
    up_points: int = 512
    slices: int = 8
    image: int = 64
    patch: int = 8
    dim: int = 64
    depth: int = 2
    heads: int = 4
    mlp_dim: int = 128
    facing_turns: int = 16   # inference averages the slices turned to this many yaws
    flip_points: int = 1024


# ---------------------------------------------------------------- inference

class OrientationModel:
    """The trained networks, loaded once: each a function of numpy arrays
    (`runtime.Network` for the shipped ONNX files, `nets.as_function` while training).

    config: the hyper-parameters; up_net, facing_net: as nets.UpNet and nets.FacingViT;
    refine_net, flip_net: the up refinement and the half-turn check, or None."""

    def __init__(self, config: OrientConfig, up_net, facing_net, refine_net=None, flip_net=None):
        self.config, self.up_net, self.facing_net = config, up_net, facing_net
        self.refine_net, self.flip_net = refine_net, flip_net

    @classmethod
    def load(cls, checkpoint=WEIGHTS) -> "OrientationModel":
        """The networks exported from `checkpoint` (nets.export_checkpoint)."""
        from .runtime import Network, exported

        nets = {name: Network(exported(checkpoint, name)) if exported(checkpoint, name).exists() else None
                for name in ("up", "facing", "refine", "flip")}
        return cls(OrientConfig(**nets["facing"].meta["config"]), nets["up"], nets["facing"], nets["refine"],
                   nets["flip"])

    def predict_up(self, centers, radii) -> np.ndarray:
        x, axes = up_input(centers, radii, self.config.up_points)
        up = _unit(self.up_net(x[None])[0] @ axes)
        if self.refine_net is not None:
            for _ in range(2):
                up = self.refine_up(centers, radii, up)
        return up

    def refine_up(self, centers, radii, up) -> np.ndarray:
        """One refinement step: the cloud turned upright by `up`, the residual tilt
        regressed there."""
        x, turn = refine_input(centers, radii, up, self.config.up_points)
        return _unit(self.refine_net(x[None])[0] @ turn)

    def predict_facing(self, centers, radii, up):
        """(facing (3,) unit, orthogonal to up; confidence in [0, 1]).

        The slice images are turned to `facing_turns` yaws and each answer turned back
        before averaging: the ViT's errors at different yaws are nearly independent
        (16 turns: median 10.0 -> 7.3 deg, flips 4 -> 2 of 53 scans with the true up)."""
        images = slice_images(centers, radii, up, self.config.slices, self.config.image)
        n = self.config.facing_turns
        angle = np.arange(n) * (2 * np.pi / n)
        turned, _ = turn_slices(np.broadcast_to(images, (n, *images.shape)), np.zeros((n, 2)), angle)
        merged, _ = self.facing_net(turned)
        x, z = merged[:, 0], merged[:, 1]
        c, s = np.cos(angle), np.sin(angle)
        back = np.stack([c * x - s * z, s * x + c * z], axis=1)
        back /= np.maximum(np.linalg.norm(back, axis=1, keepdims=True), 1e-9)
        mean = back.mean(axis=0)
        confidence = float(np.clip(np.linalg.norm(mean), 0, 1))  # agreement of the turns
        xz = _unit(mean)
        facing = align_up(up).T @ np.array([xz[0], 0.0, xz[1]])
        return _unit(facing), confidence

    def half_turn(self, centers, radii, up, facing, hypotheses: int = 4) -> tuple[int, float]:
        """Which half turn (an index into HALF_TURNS, among the first `hypotheses`) puts
        the frame (up, facing) right, and its posterior probability."""
        posterior = self.half_turn_posterior(centers, radii, up, facing, hypotheses)
        best = int(np.argmax(posterior))
        return best, float(posterior[best])

    def half_turn_posterior(self, centers, radii, up, facing, hypotheses: int = 4) -> np.ndarray:
        """(hypotheses,) the posterior probability of each of the first `hypotheses`
        half turns (HALF_TURNS) being the one that puts the frame (up, facing) right.

        The cloud goes through the flip network in all four half-turned frames, in one
        batch; were the truth the frame turned by h, the frame turned by j would be the
        truth turned by j ^ h, so each hypothesis h scores the sum over j of
        log p_j(j ^ h)."""
        rows = CanonicalFrame.from_orientation(up, facing, np.zeros(3)).rotation
        found = flip_input(centers, radii, rows, self.config.flip_points)
        # a half turn only flips the signs of axes: the copies are the found input's
        # columns negated (exactly), not three more passes over the cloud
        x = np.stack([found * np.append(turn, 1.0).astype(np.float32) for turn in HALF_TURNS])
        scores = self.flip_net(x).astype(np.float64)
        log_p = scores - scores.max(1, keepdims=True)
        log_p -= np.log(np.exp(log_p).sum(1, keepdims=True))
        j = np.arange(len(HALF_TURNS))
        score = np.array([log_p[j, j ^ h].sum() for h in range(hypotheses)])
        posterior = np.exp(score - score.max())
        return posterior / posterior.sum()


def upside_down(cloud, up, model: OrientationModel | None = None) -> np.ndarray:
    """The up vector turned upside down and refined again (from a start some 160 deg
    off, the refinement brings it to within about 8 deg)."""
    model = model or shipped_model()
    up = -_unit(np.asarray(up, float))
    if model.refine_net is not None:
        for _ in range(2):
            up = model.refine_up(cloud.centers, cloud.radii, up)
    return up


# ---------------------------------------------------------------- the skeleton's frame

def skeleton_features(joints) -> np.ndarray:
    """(63,) float32: the skeleton (21, 3) relative to its hips joint, in units of its
    RMS spread (scale-free), in the frame it is given in."""
    from .skeleton import JOINT_INDEX

    centred = joints - joints[JOINT_INDEX["hips"]]
    size = np.sqrt(((joints - joints.mean(0)) ** 2).sum(1).mean())
    return (centred / max(size, 1e-9)).ravel().astype(np.float32)


@functools.lru_cache(maxsize=1)
def skeleton_model():
    """The shipped skeleton-frame model (a runtime.Network), loaded on first use."""
    from .runtime import Network

    return Network(SKELETON_WEIGHTS)


def skeleton_frame(joints, model=None):
    """The body's up and facing (each (3,) unit, orthogonal) read from its refined
    joints (21, 3), in the frame the joints are given in, which must be near the
    canonical one (up within some 20 deg): a small MLP gives the true up and facing in
    that frame, averaged with its answer for the mirror image. model: that MLP (a
    function of skeleton_features, batched: a runtime.Network), the shipped one if None.

    See docs/MODEL_CARD.md (skeleton frame) for what it gains."""
    from .skeleton import mirror_joints

    model = model or skeleton_model()
    flip = np.array([-1.0, 1.0, 1.0])
    x = np.stack([skeleton_features(joints), skeleton_features(mirror_joints(joints))])
    out = model(x).reshape(2, 2, 3)
    out[1] *= flip
    up = _unit(_unit(out[0, 0]) + _unit(out[1, 0]))
    facing = _unit(out[0, 1]) + _unit(out[1, 1])
    return up, _unit(facing - (facing @ up) * up)


_MODEL = None


def shipped_model() -> OrientationModel:
    """The shipped networks, loaded on first use."""
    global _MODEL
    if _MODEL is None:
        _MODEL = OrientationModel.load()
    return _MODEL


def estimate_orientation(cloud, *, up=None, model: OrientationModel | None = None) -> Orientation:
    """Up and facing of an interior cloud, in the cloud's frame.

    cloud : InteriorCloud; up : (3,) known up vector (the `--up` option), or None
    """
    model = model or shipped_model()
    known_up = up is not None
    up = model.predict_up(cloud.centers, cloud.radii) if up is None else _unit(np.asarray(up, float))
    facing, confidence = model.predict_facing(cloud.centers, cloud.radii, up)
    if model.flip_net is not None:
        # a given up stands; then only the facing may turn round
        turn, posterior = model.half_turn(cloud.centers, cloud.radii, up, facing, hypotheses=2 if known_up else 4)
        if posterior >= FLIP_MIN_POSTERIOR:
            up, facing = HALF_TURNS[turn][1] * up, HALF_TURNS[turn][2] * facing
    return Orientation(up=up, facing=facing, confidence=confidence)


def level_up(scan, cloud, model: OrientationModel | None = None):
    """The up that the level things the loader dropped give (io.Levels) and which
    ("floor" or "pole"), or (None, None): a floor's normal, when within FLOOR_MAX_DEG
    of the networks' up, or of their up's axis when the floor is too big to be
    anything else (FLOOR_SURE_AREA of the body's area: the networks may read a
    handstand upside down); a big floor across their up is a table the body lies on.
    Else a scanner's pole's axis, which stands upright, signed as the networks' up
    when within POLE_MAX_DEG of it.

    Both are exact where the networks are a few degrees off: on the 300 synthetic
    test and val scans the loader found 132 floors and 26 poles, all within 0.02 deg
    of the true up, 5 % of the body's area or more where the networks were upside down
    (an acrobatic pose). The check keeps off what only looks like a floor: on realval
    (200 damaged cases) two thin pieces of gear, a hard hat's brim and a strap (1.4 and
    0.4 % of the body's area), passed for floors with the body upside down on them."""
    if scan.floor_up is None and scan.pole_axis is None:
        return None, None
    guess = estimate_orientation(cloud, model=model).up
    if scan.floor_up is not None:
        cos, near = float(scan.floor_up @ guess), np.cos(np.radians(FLOOR_MAX_DEG))
        if cos >= near or (scan.floor_area >= FLOOR_SURE_AREA and -cos >= near):
            return scan.floor_up, "floor"
        return None, None
    cos = float(scan.pole_axis @ guess)
    if abs(cos) >= np.cos(np.radians(POLE_MAX_DEG)):
        return np.sign(cos) * scan.pole_axis, "pole"
    return None, None


# ---------------------------------------------------------------- the soles

@dataclasses.dataclass
class SoleOptions:
    """When the floor a body stands on gives its up (soles_up)."""
    enabled: bool = True
    contact_m: float = 0.005    # a point this near the plane under the feet touches it
    min_patch: float = 0.15     # each foot touches it over this share of its bone's length squared, at least
    max_tilt_deg: float = 35.0  # that plane's normal within this of the skeleton's up


def soles_up(points, joints, centroid, options: SoleOptions | None = None):
    """The up of the floor the body stands on, or None: canonical frame (up about +Y),
    metres; points (n, 3) the scan's surface, joints (21, 3), centroid (3,) the body's
    centre of mass (the interior spheres' volume centroid).

    The networks and the skeleton frame read the up from the body's shape, 3 to 7 deg
    off on realval's upright avatars (their skeletons lean otherwise than the training
    skeleton's) and 20 deg on one. A body that stands has an up that needs no reading:
    the floor under it. The plane under the feet is the lowest face of the convex hull
    of the points below the knees (its normal within max_tilt_deg of +Y), with the
    faces coplanar with it; it is the floor when both feet touch it over a patch each,
    not at a point or along an edge (min_patch), and the body stands in balance on it,
    its centre of mass over the polygon of the contact (a pose that leans the body on
    tilted feet, or lifts a foot, does not)."""
    from scipy.spatial import ConvexHull, QhullError

    from .skeleton import JOINT_INDEX, bone_distances, bone_segments

    options = options or SoleOptions()
    knees = min(joints[JOINT_INDEX["l_knee"], 1], joints[JOINT_INDEX["r_knee"], 1])
    low = points[points[:, 1] < knees]
    try:
        hull = ConvexHull(low)
    except (QhullError, ValueError):  # too few points, or flat
        return None
    normal = hull.equations[:, :3]  # outward, unit
    corners = low[hull.simplices]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    under = -normal[:, 1] >= np.cos(np.radians(options.max_tilt_deg))
    if not under.any():
        return None
    largest = np.flatnonzero(under)[np.argmax(area[under])]
    coplanar = under & (normal @ normal[largest] >= np.cos(np.radians(1.0)))
    up = -_unit(area[coplanar] @ normal[coplanar])
    height = low @ up
    contact = low[height <= height.min() + options.contact_m]
    across = _unit(np.cross(up, [1.0, 0.0, 0.0]))
    plane = np.stack([across, np.cross(up, across)], axis=1)  # (3, 2): on the plane
    flat = contact @ plane
    # each contact point's foot: the nearer foot bone (ankle to toe)
    ends, first, last = bone_segments(joints)
    feet = [np.flatnonzero((first == JOINT_INDEX[f"{side}_ankle"]) & (last == JOINT_INDEX[f"{side}_toe"]))[0]
            for side in ("l", "r")]
    gap, _ = bone_distances(contact, joints)
    left = gap[:, feet[0]] < gap[:, feet[1]]
    for mine, foot in zip((left, ~left), feet):
        patch = _polygon(flat[mine])
        if patch is None or patch.volume < options.min_patch * np.sum(np.diff(ends[foot], axis=0) ** 2):
            return None  # a foot off the plane, or on it at a point or along an edge
    polygon = _polygon(flat)
    over = polygon.equations[:, :2] @ (centroid @ plane) + polygon.equations[:, 2]
    return up if (over <= 0).all() else None


def _polygon(points):
    """The convex hull of 2D points (its .volume: the area), or None where they span none."""
    from scipy.spatial import ConvexHull, QhullError

    if len(points) < 3:
        return None
    try:
        return ConvexHull(points)
    except QhullError:
        return None
