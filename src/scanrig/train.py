"""Training: `scanrig train orient`, `segment`, `refine` and `skin`.

Seeded, with a progress bar; orient, segment and refine are resumable (a checkpoint after
every epoch beside the output, picked up by the next run with the same output path);
skin takes minutes and simply reruns. Training reads the geometry that the data
engine precomputed (interior clouds) and never recomputes it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from .geometry import random_rotation, rotate, volume_centroid
from .orient import (HALF_TURNS, CanonicalFrame, OrientConfig, flip_input, refine_input,
                     slice_images, turn_slices, up_input, yaw_of)
from .skeleton import N_JOINTS
from .synth.dataset import load_sample, split_of


def load_clouds(folder, split: str) -> list:
    """(centers, radii, up, facing) of every sample of a split in a dataset folder."""
    out = []
    for path in sorted((Path(folder) / "samples").glob("*.npz")):
        if split_of(int(path.stem)) != split:
            continue
        s = load_sample(path, ("interior_centers_m", "interior_radii_m", "up", "facing"))
        out.append((s["interior_centers_m"].astype(np.float64), s["interior_radii_m"].astype(np.float64),
                    s["up"].astype(np.float64), s["facing"].astype(np.float64)))
    return out


def _train_and_val(data, load):
    """The train samples of one dataset folder or several (`data`), the val samples of
    the first, and the folders as one string to record with the weights. `load(folder,
    split)` reads one split of one folder."""
    folders = [data] if isinstance(data, (str, Path)) else list(data)
    train = [sample for folder in folders for sample in load(folder, "train")]
    val = load(folders[0], "val")
    if not train or not val:
        raise ValueError(f"{folders[0]} has no val samples, or no folder has train samples")
    return train, val, " ".join(str(folder) for folder in folders)


def _perturb(up, rng, degrees):
    """up turned by a random angle of about `degrees` (the up network's error)."""
    axis = np.cross(up, rng.normal(size=3))
    return rotate(up, axis, np.radians(abs(rng.normal(0, degrees))))


def train_orient(data, out, *, epochs_up: int = 150, epochs_facing: int = 180, epochs_refine: int = 100,
                 epochs_flip: int = 80, seed: int = 0, batch: int = 32, lr_facing: float = 5e-4, init=None,
                 progress: bool = True) -> dict:
    """Train the up network, the facing ViT, the up refinement and the half-turn check
    on a synthetic dataset; write `out`. `data`: a folder, or several (train on all
    their train splits, validate on the first's val split). `init`: start from these
    weights (a fine-tuning run; a stage given 0 epochs keeps its network as it is).

    Returns the validation metrics (median and p95 angle errors, degrees).
    """
    import torch
    from tqdm import tqdm

    from .nets import FacingViT, UpNet, export_checkpoint

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    config = OrientConfig()
    up_net, facing_net, refine_net, flip_net = (UpNet(), FacingViT(**dataclasses.asdict(config)), UpNet(),
                                                UpNet(len(HALF_TURNS)))
    train, val, sources = _train_and_val(data, load_clouds)
    if init is not None:
        start = torch.load(init, map_location="cpu", weights_only=False)
        for net, key in ((up_net, "up"), (facing_net, "facing"), (refine_net, "refine"), (flip_net, "flip")):
            if key in start:  # (weights from before the half-turn check lack it)
                net.load_state_dict(start[key])
    trained_flip = epochs_flip > 0 or (init is not None and "flip" in start)
    out = Path(out)
    checkpoint = out.with_suffix(".ckpt")
    optim_up = torch.optim.Adam(up_net.parameters(), lr=1e-3)
    optim_facing = torch.optim.Adam(facing_net.parameters(), lr=lr_facing)
    # cosine decay: the facing Transformer keeps improving long after a step schedule
    # has frozen it (MODEL_CARD, run 2)
    sched_up = torch.optim.lr_scheduler.CosineAnnealingLR(optim_up, T_max=epochs_up)
    sched_facing = torch.optim.lr_scheduler.CosineAnnealingLR(optim_facing, T_max=epochs_facing)
    optim_refine = torch.optim.Adam(refine_net.parameters(), lr=1e-3)
    sched_refine = torch.optim.lr_scheduler.CosineAnnealingLR(optim_refine, T_max=epochs_refine)
    optim_flip = torch.optim.Adam(flip_net.parameters(), lr=1e-3)
    sched_flip = torch.optim.lr_scheduler.CosineAnnealingLR(optim_flip, T_max=max(epochs_flip, 1))
    state = {"epoch_up": 0, "epoch_facing": 0, "epoch_refine": 0, "epoch_flip": 0, "wall_s": 0.0}
    if checkpoint.exists():  # resume
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False)
        up_net.load_state_dict(saved["up"])
        facing_net.load_state_dict(saved["facing"])
        optim_up.load_state_dict(saved["optim_up"])
        optim_facing.load_state_dict(saved["optim_facing"])
        sched_up.load_state_dict(saved["sched_up"])
        sched_facing.load_state_dict(saved["sched_facing"])
        if "refine" in saved:  # (checkpoints from before the refinement stage lack it)
            refine_net.load_state_dict(saved["refine"])
            optim_refine.load_state_dict(saved["optim_refine"])
            sched_refine.load_state_dict(saved["sched_refine"])
        if "flip" in saved:
            flip_net.load_state_dict(saved["flip"])
            optim_flip.load_state_dict(saved["optim_flip"])
            sched_flip.load_state_dict(saved["sched_flip"])
        state = {"epoch_refine": 0, "epoch_flip": 0, **saved["state"]}
        rng = np.random.default_rng([seed, state["epoch_up"], state["epoch_facing"], state["epoch_refine"],
                                     state["epoch_flip"]])
        torch.manual_seed(seed + state["epoch_up"] * 1000 + state["epoch_facing"] + 7 * state["epoch_refine"]
                          + 13 * state["epoch_flip"])

    def save_checkpoint():
        torch.save({"up": up_net.state_dict(), "facing": facing_net.state_dict(),
                    "refine": refine_net.state_dict(), "flip": flip_net.state_dict(),
                    "optim_flip": optim_flip.state_dict(), "sched_flip": sched_flip.state_dict(),
                    "optim_up": optim_up.state_dict(), "optim_facing": optim_facing.state_dict(),
                    "optim_refine": optim_refine.state_dict(),
                    "sched_up": sched_up.state_dict(), "sched_facing": sched_facing.state_dict(),
                    "sched_refine": sched_refine.state_dict(), "state": state}, checkpoint)

    def run_stage(name, net, optimizer, scheduler, epochs, batch_size, batch_loss):
        """Train one network for its epochs (from where a checkpoint left off); each
        epoch goes through the training scans in random batches of `batch_size`."""
        counter = f"epoch_{name}"
        bar = tqdm(total=epochs, initial=state[counter], desc=name, disable=not progress)
        while state[counter] < epochs:
            start = time.perf_counter()
            net.train()
            for chunk in np.array_split(rng.permutation(len(train)), max(1, len(train) // batch_size)):
                loss = batch_loss(chunk)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            scheduler.step()
            state[counter] += 1
            state["wall_s"] += time.perf_counter() - start
            save_checkpoint()
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        bar.close()

    # ---- up: every sample under a fresh random rotation, every epoch
    def up_loss(chunk):
        xs, targets = [], []
        for i in chunk:
            centers, radii, up, _ = train[i]
            rotation = random_rotation(rng)
            x, axes = up_input(centers @ rotation.T, radii, config.up_points, rng)
            xs.append(x)
            targets.append(axes @ (rotation @ up))
        prediction = up_net(torch.from_numpy(np.stack(xs)))
        target = torch.from_numpy(np.stack(targets).astype(np.float32))
        return (1 - torch.nn.functional.cosine_similarity(prediction, target)).mean()

    run_stage("up", up_net, optim_up, sched_up, epochs_up, batch, up_loss)

    # ---- facing: slice images from the true up (turned by a few degrees, as the up
    # network errs), precomputed once; every batch turns them by a random yaw
    if state["epoch_facing"] < epochs_facing:  # (only then: they take a minute)
        images = np.stack([slice_images(c, r, _perturb(u, rng, 4.0), config.slices, config.image)
                           for c, r, u, _ in train])
        yaws = np.stack([yaw_of(f, u) for _, _, u, f in train]).astype(np.float32)

    def facing_loss(chunk):
        angle = rng.uniform(0, 2 * np.pi, len(chunk))
        batch_images, batch_yaws = images[chunk], yaws[chunk]
        # half of them mirrored (x -> -x: image columns, the yaw's x): mirrored people
        # face the same way, so that doubles the bodies without new left/right cues
        mirror = rng.random(len(chunk)) < 0.5
        batch_images = np.where(mirror[:, None, None, None], batch_images[..., ::-1], batch_images)
        batch_yaws = np.where(mirror[:, None], batch_yaws * np.array([-1.0, 1.0], np.float32), batch_yaws)
        turned, target = (torch.from_numpy(a) for a in turn_slices(batch_images, batch_yaws, angle))
        merged, per_slice = facing_net(turned)
        unit = merged / merged.norm(dim=1, keepdim=True).clamp_min(1e-6)
        return ((unit - target) ** 2).sum(1).mean() + 0.2 * ((per_slice - target[:, None]) ** 2).sum(2).mean()

    run_stage("facing", facing_net, optim_facing, sched_facing, epochs_facing, batch // 2, facing_loss)

    # ---- up refinement: the cloud turned upright by the true up tilted by the first
    # network's kind of error (a few degrees, now and then tens), the rest regressed
    def refine_loss(chunk):
        xs, targets = [], []
        for i in chunk:
            centers, radii, up, _ = train[i]
            rotation = random_rotation(rng)
            up = rotation @ up
            tilt = 8.0 if rng.random() < 0.85 else 30.0
            coarse = _perturb(up, rng, tilt)
            x, turn = refine_input(centers @ rotation.T, radii, coarse, config.up_points, rng)
            xs.append(x)
            targets.append(turn @ up)
        prediction = refine_net(torch.from_numpy(np.stack(xs)))
        target = torch.from_numpy(np.stack(targets).astype(np.float32))
        return (1 - torch.nn.functional.cosine_similarity(prediction, target)).mean()

    run_stage("refine", refine_net, optim_refine, sched_refine, epochs_refine, batch, refine_loss)

    # ---- half-turn check: the cloud in its true frame, tilted and turned by about the
    # networks' errors, then turned by one of the four half turns, which it names
    def flip_loss(chunk):
        xs, labels = [], []
        for i in chunk:
            centers, radii, up, facing = train[i]
            tilted = _perturb(up, rng, 6.0 if rng.random() < 0.8 else 20.0)
            facing = rotate(facing, tilted, np.radians(rng.normal(0, 15.0)))
            rows = CanonicalFrame.from_orientation(tilted, facing, np.zeros(3)).rotation
            if rng.random() < 0.5:  # a mirrored person: the same half turns, the same names
                rows[0] *= -1
            label = int(rng.integers(len(HALF_TURNS)))
            xs.append(flip_input(centers, radii, HALF_TURNS[label][:, None] * rows, config.flip_points, rng))
            labels.append(label)
        logits = flip_net(torch.from_numpy(np.stack(xs)))
        return torch.nn.functional.cross_entropy(logits, torch.tensor(labels))

    run_stage("flip", flip_net, optim_flip, sched_flip, epochs_flip, batch, flip_loss)

    metrics = evaluate_orient(up_net, facing_net, config, val, seed=seed, refine_net=refine_net,
                              flip_net=flip_net if trained_flip else None)
    torch.save({"config": dataclasses.asdict(config), "up": up_net.state_dict(),
                "facing": facing_net.state_dict(), "refine": refine_net.state_dict(),
                **({"flip": flip_net.state_dict()} if trained_flip else {}),
                "meta": {"data": sources, "train": len(train), "val_n": len(val), "seed": seed,
                         "epochs_up": epochs_up, "epochs_facing": epochs_facing, "epochs_refine": epochs_refine,
                         "epochs_flip": epochs_flip,
                         "init": None if init is None else str(init), "lr_facing": lr_facing,
                         "wall_s": round(state["wall_s"], 1), "val_metrics": metrics}}, out)
    export_checkpoint(out)
    return metrics


def evaluate_orient(up_net, facing_net, config, clouds, *, seed: int = 0, rotations: int = 1,
                    refine_net=None, flip_net=None) -> dict:
    """Up and facing angle errors (degrees) on clouds, each under random SO(3) rotations."""
    from .interior import InteriorCloud
    from .metrics import angle_deg
    from .nets import as_function
    from .orient import OrientationModel, estimate_orientation

    model = OrientationModel(config, *(None if net is None else as_function(net)
                                       for net in (up_net, facing_net, refine_net, flip_net)))
    rng = np.random.default_rng(seed + 1)
    up_errors, facing_errors = [], []
    for centers, radii, up, facing in clouds:
        for _ in range(rotations):
            rotation = random_rotation(rng)
            predicted = estimate_orientation(InteriorCloud(centers @ rotation.T, radii), model=model)
            up_errors.append(angle_deg(predicted.up, rotation @ up))
            facing_errors.append(angle_deg(predicted.facing, rotation @ facing))
    up_errors, facing_errors = np.array(up_errors), np.array(facing_errors)
    return {"n": len(up_errors),
            "up_median_deg": float(np.median(up_errors)), "up_p99_deg": float(np.percentile(up_errors, 99)),
            "facing_median_deg": float(np.median(facing_errors)),
            "facing_within_20_pct": float(100 * np.mean(facing_errors <= 20))}


if __name__ == "__main__":
    import sys

    print(json.dumps(train_orient(sys.argv[1], sys.argv[2], epochs_up=int(sys.argv[3]),
                                  epochs_facing=int(sys.argv[4])), indent=1))


# ---------------------------------------------------------------- segmentation

def load_segment_samples(folder, split: str, config, rng) -> list:
    """Per sample of a split: a cloud cut or padded to `config.points` points, its
    labels, attention targets, true up, facing and joints (metres), and its graph."""
    from .segment import build_graph
    from .units import UNIT_SCALE

    keys = ("interior_centers_m", "interior_radii_m", "labels", "attention", "up", "facing",
            "joints", "units")
    out = []
    for path in sorted((Path(folder) / "samples").glob("*.npz")):
        if split_of(int(path.stem)) != split:
            continue
        s = load_sample(path, keys)
        n = len(s["interior_radii_m"])
        index = np.sort(rng.choice(n, config.points, replace=False)) if n >= config.points \
            else np.concatenate([np.arange(n), rng.choice(n, config.points - n)])
        centers = s["interior_centers_m"][index].astype(np.float64)
        radii = s["interior_radii_m"][index].astype(np.float64)
        out.append({"centers": centers, "radii": radii,
                    "labels": s["labels"][index].astype(np.int64),
                    "attention": s["attention"][index].astype(np.float32),
                    "up": s["up"].astype(np.float64), "facing": s["facing"].astype(np.float64),
                    "joints": s["joints"].astype(np.float64) * UNIT_SCALE[str(s["units"])],
                    "graph": build_graph(centers, radii, config)})
    return out


def noisy_frame(sample, rng, *, yaw_deg=12.0, tilt_deg=4.0):
    """The canonical frame of a sample from its true up and facing turned by errors like
    the orientation stage's: a small tilt, a yaw error (now and then a large one)."""
    from .orient import CanonicalFrame

    up = _perturb(sample["up"], rng, tilt_deg)
    yaw = rng.normal(0, yaw_deg) if rng.random() < 0.8 else rng.uniform(-45, 45)
    facing = rotate(sample["facing"], up, np.radians(yaw))
    return CanonicalFrame.from_orientation(up, facing, volume_centroid(sample["centers"], sample["radii"]))


def train_segment(data, out, *, epochs: int = 20, seed: int = 0, batch: int = 8, lr: float = 1e-3,
                  init=None, progress: bool = True) -> dict:
    """Train the segmentation network on a synthetic dataset; write `out`. `data`: a
    folder, or several (train on all their train splits, validate on the first's val
    split). `init`: start from these weights (a fine-tuning run, usually with a lower
    `lr`).

    Every batch puts each cloud in a canonical frame from its true orientation turned
    by orientation-like errors, and mirrors half of them (left and right swapped, labels
    too). Returns the validation metrics.
    """
    import torch
    from tqdm import tqdm

    from .nets import PointMLPSegmenter, export_checkpoint
    from .segment import SegmentConfig, graph_tensors, normalise, segment_loss
    from .skeleton import MIRROR

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    config = SegmentConfig()
    net = PointMLPSegmenter(**dataclasses.asdict(config))
    if init is not None:
        start_from = torch.load(init, map_location="cpu", weights_only=False)
        config = SegmentConfig.from_dict(start_from["config"])
        net = PointMLPSegmenter(**dataclasses.asdict(config))
        net.load_state_dict(start_from["net"])
    train, val, sources = _train_and_val(data, lambda folder, split: load_segment_samples(folder, split, config, rng))
    out = Path(out)
    checkpoint = out.with_suffix(".ckpt")
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    state = {"epoch": 0, "wall_s": 0.0, "history": [], "init": None if init is None else str(init), "lr": lr}
    state, rng = _resume(checkpoint, net, optimizer, state, seed, rng)
    mirror = np.array(MIRROR)

    def batch_tensors(chunk):
        xs, labels, attention, offsets = [], [], [], []
        for i in chunk:
            s = train[i]
            frame = noisy_frame(s, rng)
            canonical, joints = frame.to_canonical(s["centers"]), frame.to_canonical(s["joints"])
            label = s["labels"]
            if rng.random() < 0.5:  # the mirror image of a body is a body
                canonical[:, 0] *= -1
                joints[:, 0] *= -1
                joints, label = joints[mirror], mirror[label]
            x, height = normalise(canonical, s["radii"], return_height=True)
            xs.append(x)
            labels.append(label)
            attention.append(s["attention"])
            offsets.append(((joints[label] - canonical) / height).T.astype(np.float32))
        return (torch.from_numpy(np.stack(xs)), graph_tensors([train[i]["graph"] for i in chunk]),
                torch.from_numpy(np.stack(labels)), torch.from_numpy(np.stack(attention)),
                torch.from_numpy(np.stack(offsets)))

    bar = tqdm(total=epochs, initial=state["epoch"], desc="segment", disable=not progress)
    while state["epoch"] < epochs:
        start = time.perf_counter()
        _cosine_lr(optimizer, lr, state["epoch"], epochs)
        net.train()
        losses = []
        for chunk in np.array_split(rng.permutation(len(train)), max(1, len(train) // batch)):
            x, graph, labels, attention, offsets = batch_tensors(chunk)
            logits, predicted, offset = net(x, graph)
            loss = segment_loss(logits, predicted, offset, labels, attention, offsets)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        state["epoch"] += 1
        state["wall_s"] += time.perf_counter() - start
        metrics = evaluate_segment(net, config, val)
        state["history"].append({"epoch": state["epoch"], "loss": float(np.mean(losses)), **metrics})
        torch.save({"net": net.state_dict(), "optimizer": optimizer.state_dict(), "state": state}, checkpoint)
        _save_segment(out, net, config, sources, train, seed, state, metrics)
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses):.4f}", acc=f"{metrics['label_accuracy']:.3f}",
                        pck=f"{metrics['pck5']:.3f}")
    bar.close()
    # (again: a finished run re-run writes the weights with what later versions add)
    _save_segment(out, net, config, sources, train, seed, state, state["history"][-1])
    export_checkpoint(out)
    return state["history"][-1]


def _resume(checkpoint, net, optimizer, state, seed, rng):
    """(state, rng): a one-network run's saved state, net and optimizer loaded from
    `checkpoint` when it exists, and the random streams reseeded from its epoch; else
    the state and rng as given."""
    import torch

    if not checkpoint.exists():
        return state, rng
    saved = torch.load(checkpoint, map_location="cpu", weights_only=False)
    net.load_state_dict(saved["net"])
    optimizer.load_state_dict(saved["optimizer"])
    state = saved["state"]
    torch.manual_seed(seed + state["epoch"])
    return state, np.random.default_rng([seed, state["epoch"]])


def _cosine_lr(optimizer, lr, epoch, epochs):
    """Cosine decay from lr, computed from the epoch (a resumed run may change `epochs`)."""
    for group in optimizer.param_groups:
        group["lr"] = lr * 0.5 * (1 + np.cos(np.pi * epoch / epochs))


def skeleton_template(samples) -> np.ndarray:
    """(21, 3): the mean true skeleton in the canonical frame, each axis in units of the
    cloud's extent along it (0 at the cloud's low end, 1 at its high end)."""
    from .orient import CanonicalFrame

    out = []
    for s in samples:
        frame = CanonicalFrame.from_orientation(s["up"], s["facing"], [0.0, 0.0, 0.0])
        canonical = frame.to_canonical(s["centers"])
        low, high = canonical.min(0), canonical.max(0)
        out.append((frame.to_canonical(s["joints"]) - low) / (high - low))
    return np.mean(out, axis=0)


def _save_segment(out, net, config, data, train, seed, state, metrics):
    import torch

    torch.save({"config": dataclasses.asdict(config), "net": net.state_dict(),
                "template": skeleton_template(train).tolist(),
                "meta": {"data": str(data), "train": len(train), "seed": seed, "epochs": state["epoch"],
                         "init": state.get("init"), "lr": state.get("lr", 1e-3),
                         "wall_s": round(state["wall_s"], 1), "val_metrics": metrics,
                         "history": state["history"]}}, out)


def evaluate_segment(net, config, samples) -> dict:
    """Label accuracy, and joints (true orientation, no noise) within 5 cm: PCK and the
    mean error in cm."""
    import torch

    from .joints import extract_joints
    from .orient import CanonicalFrame
    from .segment import graph_tensors, normalise

    net.eval()
    correct, total, errors = 0, 0, []
    with torch.no_grad():
        for s in samples:
            frame = CanonicalFrame.from_orientation(s["up"], s["facing"], volume_centroid(s["centers"], s["radii"]))
            canonical = frame.to_canonical(s["centers"])
            x, height = normalise(canonical, s["radii"], return_height=True)
            logits, attention, offset = net(torch.from_numpy(x)[None], graph_tensors([s["graph"]]))
            labels = logits[0].argmax(0).numpy()
            correct += int((labels == s["labels"]).sum())
            total += len(labels)
            votes = canonical + offset[0].T.numpy() * height
            joints, _ = extract_joints(canonical, s["radii"], labels, attention[0].numpy(), votes)
            errors.append(np.linalg.norm(joints - frame.to_canonical(s["joints"]), axis=1))
    errors = np.concatenate(errors)
    return {"label_accuracy": correct / total, "pck5": float(np.mean(errors <= 0.05)),
            "joint_error_cm": float(100 * errors.mean())}


# ---------------------------------------------------------------- skinning

def load_skin_rows(folder, split: str, rng, *, per_scan: int, max_scans: int | None = None,
                   joint_noise_m: float = 0.015, predicted: bool = False, progress: bool = False):
    """Features, allowed joints and true weights of `per_scan` random body vertices of
    each scan of a split.

    The sphere labels and joints are the true ones, the joints with N(0, joint_noise_m)
    noise, as predicted joints would have; or, with `predicted`, the pipeline's own
    (orientation, segmentation and joints on the scan's interior cloud), errors and all,
    as the model meets them when rigging."""
    from tqdm import tqdm

    from .interior import InteriorCloud
    from .io import Scan, ScanError
    from .pipeline import RigOptions, rig_cloud
    from .skin import vertex_features
    from .synth.sample import dense_weights
    from .units import UNIT_SCALE

    keys = ("vertices", "is_body", "units", "joints", "interior_centers_m", "interior_radii_m", "labels",
            "skin_index", "skin_weight")
    paths = [p for p in sorted((Path(folder) / "samples").glob("*.npz")) if split_of(int(p.stem)) == split]
    features, allowed, truth = [], [], []
    for path in tqdm(paths[:max_scans], desc=f"skin rows ({split})", disable=not progress):
        s = load_sample(path, keys)
        scale = UNIT_SCALE[s["units"]]
        body = np.flatnonzero(s["is_body"])
        pick = rng.choice(body, min(per_scan, len(body)), replace=False)
        vertices = s["vertices"][pick].astype(np.float64) * scale
        centers, labels = s["interior_centers_m"].astype(np.float64), s["labels"].astype(np.int64)
        radii = s["interior_radii_m"].astype(np.float64)
        probabilities = None  # the true labels': no segmentation to weigh them
        if predicted:
            scan = Scan(vertices, None, units="m")  # (only its units are read: no skinning)
            cloud = InteriorCloud(centers, radii)
            try:
                rig = rig_cloud(scan, cloud, RigOptions(skin=False))
            except ScanError:
                continue
            vertices, centers, labels = rig.frame.to_canonical(vertices), rig.centers, rig.labels
            joints, probabilities = rig.frame.to_canonical(rig.joints), rig.probabilities
        else:
            joints = s["joints"].astype(np.float64) * scale
            joints = joints + rng.normal(0, joint_noise_m, joints.shape)
        f, reach, _, _ = vertex_features(vertices, centers, radii, labels, joints, probabilities)
        features.append(f)
        allowed.append(reach > 0)
        truth.append(dense_weights({k: s[k][pick] for k in ("skin_index", "skin_weight")}))
    return np.concatenate(features), np.concatenate(allowed), np.concatenate(truth)


def train_skin(data, out, *, epochs: int = 40, seed: int = 0, per_scan: int = 600, max_scans: int | None = None,
               hidden: int = 128, batch: int = 4096, predicted: bool = False, progress: bool = True) -> dict:
    """Train the skin model (skin.py, step 3) on a synthetic dataset's true weights;
    write `out` (.onnx, as runtime.Network runs it). The loss is the L1
    between weight vectors (the benchmark's metric) plus the cross-entropy to the true
    weights within the allowed joints: alone, the L1 lets a joint's score sink where
    the softmax gives it no gradient (one run never chose r_ankle). Returns the
    validation metrics. `predicted`: the training rows take the pipeline's own labels
    and joints (load_skin_rows); validation keeps the true ones."""
    import torch
    from tqdm import tqdm

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    start = time.time()
    x, allowed, y = load_skin_rows(data, "train", rng, per_scan=per_scan, max_scans=max_scans,
                                   predicted=predicted, progress=progress)
    vx, vallowed, vy = load_skin_rows(data, "val", rng, per_scan=per_scan)
    mean, std = x.mean(0), x.std(0) + 1e-6
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], hidden), torch.nn.ReLU(),
                              torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                              torch.nn.Linear(hidden, y.shape[1]))
    optim = torch.optim.Adam(net.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, T_max=epochs)
    tx = torch.from_numpy((x - mean) / std)
    ta, ty = torch.from_numpy(allowed), torch.from_numpy(y)

    def log_weights_of(features, mask):
        return torch.log_softmax(net(features).masked_fill(~mask, -1e9), dim=1)

    def weights_of(features, mask):
        return log_weights_of(features, mask).exp()

    reachable = ty * ta
    reachable = reachable / reachable.sum(1, keepdim=True).clamp_min(1e-9)

    history = []
    bar = tqdm(range(epochs), desc="skin", disable=not progress)
    for epoch in bar:
        net.train()
        order = torch.randperm(len(tx))
        total = 0.0
        for i in range(0, len(order), batch):
            b = order[i:i + batch]
            log_p = log_weights_of(tx[b], ta[b])
            loss = (log_p.exp() - ty[b]).abs().sum(1).mean() - (reachable[b] * log_p.clamp_min(-30)).sum(1).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
            total += loss.item() * len(b)
        sched.step()
        metrics = _skin_metrics(net, weights_of, (vx - mean) / std, vallowed, vy)
        history.append({"epoch": epoch + 1, "loss": total / len(tx), **metrics})
        bar.set_postfix(l1=f"{metrics['l1']:.3f}", precision=f"{metrics['precision']:.3f}",
                        recall=f"{metrics['recall']:.3f}")
    meta = {"data": str(data), "train_rows": len(x), "per_scan": per_scan, "seed": seed, "epochs": epochs,
            "predicted": predicted,
            "hidden": hidden, "wall_s": round(time.time() - start, 1), "history": history}
    _save_mlp(out, net, mean, std, meta)
    return history[-1]


def _save_mlp(out, net, mean, std, meta: dict):
    """Write a torch MLP over standardised features as an ONNX file at `out` that takes
    the raw features (nets.Standardised), the run's `meta` in its metadata. Returns it
    loaded (runtime.Network)."""
    from .nets import Standardised, export
    from .runtime import Network

    example = {"features": np.zeros((2, len(mean)), np.float32)}
    return Network(export(Standardised(net, mean, std), out, example, ["y"], dynamic={"features": {0: "rows"}},
                          meta=meta))


def _skin_metrics(net, weights_of, features, allowed, truth) -> dict:
    """Mean L1 between weight vectors (top 4 kept, as shipped) and the precision and
    recall of the influencing joints (weight >= 0.05)."""
    import torch

    from .skin import SkinOptions, _top

    net.eval()
    with torch.no_grad():
        p = weights_of(torch.from_numpy(features), torch.from_numpy(allowed)).numpy()
    p = _top(p, SkinOptions().max_influences)
    tp = int(((truth >= 0.05) & (p >= 0.05)).sum())
    return {"l1": float(np.abs(p - truth).sum(1).mean()),
            "precision": tp / max(int((p >= 0.05).sum()), 1), "recall": tp / max(int((truth >= 0.05).sum()), 1)}


# ---------------------------------------------------------------- joint refinement

def load_refine_samples(folder, split: str, *, max_scans: int | None = None, progress: bool = False) -> list:
    """Per scan of a split: its interior cloud through the pipeline without the joint
    refinement (orientation, segmentation, joints), in the pipeline's canonical frame:
    the cloud, the segmentation's outputs, the extracted joints and the true ones."""
    from tqdm import tqdm

    from .interior import InteriorCloud
    from .io import Scan, ScanError
    from .pipeline import RigOptions, rig_cloud
    from .segment import segment
    from .units import UNIT_SCALE

    keys = ("interior_centers_m", "interior_radii_m", "joints", "units")
    paths = [p for p in sorted((Path(folder) / "samples").glob("*.npz")) if split_of(int(p.stem)) == split]
    out = []
    for path in tqdm(paths[:max_scans], desc=f"refine inputs ({split})", disable=not progress):
        s = load_sample(path, keys)
        centers, radii = s["interior_centers_m"].astype(np.float64), s["interior_radii_m"].astype(np.float64)
        try:
            rig = rig_cloud(Scan(centers, None, units="m"), InteriorCloud(centers, radii),
                            RigOptions(skin=False, refine_joints=False))
        except ScanError:
            continue
        parts = segment(rig.centers, radii)  # the pipeline's last segmentation, in its last frame
        out.append({"canonical": rig.centers, "radii": radii,
                    "probabilities": parts.probabilities.astype(np.float32),
                    "attention": parts.attention.astype(np.float32), "votes": parts.votes,
                    "joints": rig.frame.to_canonical(rig.joints),
                    "truth": rig.frame.to_canonical(s["joints"].astype(np.float64) * UNIT_SCALE[str(s["units"])])})
    return out


def refine_batch(samples, rng, *, noise_m: float = 0.01, truth_share: float = 0.3, truth_noise_m: float = 0.025):
    """(points, context, target) float32 for the refinement network: every joint of the
    given samples. The starting joints are the extracted ones plus N(0, noise_m) noise,
    or for a `truth_share` of the scans the true ones plus N(0, truth_noise_m), so the
    network learns to correct errors larger than the training split's; half the scans
    are mirrored. target: true joint - starting joint, in refine.UNIT_M."""
    from .refine import UNIT_M, mirrored, refine_inputs
    from .skeleton import MIRROR

    points, context, target = [], [], []
    for s in samples:
        canonical, probabilities, votes, truth = s["canonical"], s["probabilities"], s["votes"], s["truth"]
        if rng.random() < truth_share:
            joints = truth + rng.normal(0, truth_noise_m, truth.shape)
        else:
            joints = s["joints"] + rng.normal(0, noise_m, truth.shape)
        if rng.random() < 0.5:
            canonical, probabilities, votes, joints = mirrored(canonical, probabilities, votes, joints)
            truth = truth[list(MIRROR)] * [-1.0, 1.0, 1.0]
        p, c = refine_inputs(canonical, s["radii"], probabilities, s["attention"], votes, joints)
        points.append(p)
        context.append(c)
        target.append(((truth - joints) / UNIT_M).astype(np.float32))
    return np.concatenate(points), np.concatenate(context), np.concatenate(target)


def evaluate_refine(model, samples) -> dict:
    """PCK@5cm and mean joint error of the extracted joints before and after `model`
    (a refine.RefineModel), against the truth."""
    from .segment import Segmentation

    before, after = [], []
    for s in samples:
        parts = Segmentation(s["probabilities"].argmax(1), s["probabilities"], s["attention"], s["votes"])
        moved = model.refine(s["canonical"], s["radii"], parts, s["joints"])
        before.append(np.linalg.norm(s["joints"] - s["truth"], axis=1))
        after.append(np.linalg.norm(moved - s["truth"], axis=1))
    before, after = np.concatenate(before), np.concatenate(after)
    return {"pck5_before": float(np.mean(before <= 0.05)), "pck5": float(np.mean(after <= 0.05)),
            "joint_error_cm_before": float(100 * before.mean()), "joint_error_cm": float(100 * after.mean())}


def train_refine(data, out, *, epochs: int = 40, seed: int = 0, batch: int = 16, lr: float = 1e-3,
                 init=None, max_scans: int | None = None, progress: bool = True) -> dict:
    """Train the joint refinement network (refine.py) on a synthetic dataset: the
    pipeline's own joints on the train split, moved towards the true ones; write
    `out` (.pt). `init`: start from these weights. Resumable: a checkpoint after every
    epoch beside the output (the pipeline's joints are recomputed on a resume:
    minutes, not an epoch's work lost). Returns the validation metrics."""
    import torch
    from tqdm import tqdm

    from .nets import RefineNet, as_function, export_checkpoint
    from .refine import CONTEXT_FEATURES, POINT_FEATURES, RefineModel

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    train = load_refine_samples(data, "train", max_scans=max_scans, progress=progress)
    val = load_refine_samples(data, "val", max_scans=max_scans, progress=progress)
    if not train or not val:
        raise ValueError(f"{data} has no train or val samples")
    net = RefineNet(point_features=POINT_FEATURES, context_features=CONTEXT_FEATURES)
    if init is not None:
        net.load_state_dict(torch.load(init, map_location="cpu", weights_only=False)["net"])
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    out = Path(out)
    checkpoint = out.with_suffix(".ckpt")
    state = {"epoch": 0, "wall_s": 0.0, "history": [], "init": None if init is None else str(init)}
    state, rng = _resume(checkpoint, net, optimizer, state, seed, rng)
    bar = tqdm(total=epochs, initial=state["epoch"], desc="refine", disable=not progress)
    metrics = state["history"][-1] if state["history"] else {}
    while state["epoch"] < epochs:
        start = time.perf_counter()
        _cosine_lr(optimizer, lr, state["epoch"], epochs)
        net.train()
        losses = []
        for chunk in np.array_split(rng.permutation(len(train)), max(1, len(train) // batch)):
            points, context, target = (torch.from_numpy(a) for a in refine_batch([train[i] for i in chunk], rng))
            # the mean distance to the truth: every joint's error counts in proportion
            loss = (net(points, context) - target).norm(dim=1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        state["epoch"] += 1
        state["wall_s"] += time.perf_counter() - start
        net.eval()
        metrics = evaluate_refine(RefineModel(as_function(net)), val)
        state["history"].append({"epoch": state["epoch"], "loss": float(np.mean(losses)), **metrics})
        torch.save({"net": net.state_dict(), "optimizer": optimizer.state_dict(), "state": state}, checkpoint)
        torch.save({"net": net.state_dict(),
                    "meta": {"data": str(data), "train": len(train), "seed": seed, "epochs": state["epoch"],
                             "init": state.get("init"), "lr": lr, "wall_s": round(state["wall_s"], 1), "val_metrics": metrics,
                             "history": state["history"]}}, out)
        bar.update(1)
        bar.set_postfix(loss=f"{np.mean(losses):.3f}", pck=f"{metrics['pck5']:.3f}",
                        before=f"{metrics['pck5_before']:.3f}")
    bar.close()
    export_checkpoint(out)
    return metrics


# ---------------------------------------------------------------- the skeleton's frame

def load_frame_samples(folder, split: str, *, turns: int = 1, seed: int = 0, max_scans: int | None = None,
                       progress: bool = False, resume=None) -> list:
    """Per scan of a split and per turn: its interior cloud through the shipped pipeline
    (without the skeleton frame), and in the pipeline's canonical frame its refined
    joints and the true up and facing. Turn 0 is the stored cloud; each further turn
    turns it by a random rotation first (seeded by `seed`, the scan and the turn), so
    that the pipeline errs differently. `resume`: a file that keeps the samples found
    so far (every FRAME_SAVE_EVERY scans and at the end); a rerun with the same
    arguments goes on from it (the whole seed-1 train split twice takes an hour)."""
    from tqdm import tqdm

    from .interior import InteriorCloud
    from .io import Scan, ScanError
    from .pipeline import RigOptions, rig_cloud

    keys = ("interior_centers_m", "interior_radii_m", "up", "facing")
    paths = [p for p in sorted((Path(folder) / "samples").glob("*.npz")) if split_of(int(p.stem)) == split]
    runs = [(turn, path) for turn in range(turns) for path in paths[:max_scans]]
    key = json.dumps([str(Path(folder).resolve()), split, turns, seed, max_scans])
    out, done = _read_frame_samples(resume, key)
    for k, (turn, path) in enumerate(tqdm(runs, desc=f"frame inputs ({split})", disable=not progress)):
        if k < done:
            continue
        if resume is not None and k > done and k % FRAME_SAVE_EVERY == 0:
            _write_frame_samples(resume, key, out, k)  # the samples of the first k scans
        s = load_sample(path, keys)
        rotation = np.eye(3) if turn == 0 else random_rotation(np.random.default_rng([seed, int(path.stem), turn]))
        centers = s["interior_centers_m"].astype(np.float64) @ rotation.T
        radii = s["interior_radii_m"].astype(np.float64)
        try:
            rig = rig_cloud(Scan(centers, None, units="m"), InteriorCloud(centers, radii),
                            RigOptions(skin=False, skeleton_frame=False))
        except ScanError:
            continue
        to_canonical = rig.frame.rotation @ rotation
        out.append({"joints": rig.frame.to_canonical(rig.joints), "up": to_canonical @ s["up"].astype(np.float64),
                    "facing": to_canonical @ s["facing"].astype(np.float64)})
    if resume is not None:
        _write_frame_samples(resume, key, out, len(runs))
    return out


FRAME_SAVE_EVERY = 100


def _write_frame_samples(path, key: str, samples: list, done: int) -> None:
    from .io import atomic_write

    arrays = {name: np.array([s[name] for s in samples]).reshape(len(samples), *shape)
              for name, shape in (("joints", (N_JOINTS, 3)), ("up", (3,)), ("facing", (3,)))}
    with atomic_write(Path(path)) as file:
        np.savez(file, key=np.array(key), done=np.array(done), **arrays)


def _read_frame_samples(path, key: str):
    """The samples kept in `path` and how many scans they came from, or ([], 0) when
    there is no such file or it was made with other arguments."""
    if path is None or not Path(path).exists():
        return [], 0
    with np.load(path) as saved:
        if str(saved["key"]) != key:
            return [], 0
        samples = [{"joints": j, "up": u, "facing": f} for j, u, f in zip(saved["joints"], saved["up"], saved["facing"])]
        return samples, int(saved["done"])


def frame_batch(samples, rng, *, tilt_deg: float):
    """(features, target) float32 for the skeleton-frame model: every sample turned by
    a random rotation of about `tilt_deg` (as the orientation stage errs), half of them
    mirrored; target: the true up and facing (6,) in the turned frame."""
    from scipy.spatial.transform import Rotation

    from .orient import skeleton_features
    from .skeleton import MIRROR

    x, y = [], []
    for s in samples:
        axis = rng.normal(size=3)
        turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.normal(0.0, tilt_deg))).as_matrix()
        joints, up, facing = s["joints"] @ turn.T, turn @ s["up"], turn @ s["facing"]
        if rng.random() < 0.5:
            flip = np.array([-1.0, 1.0, 1.0])
            joints, up, facing = (joints * flip)[list(MIRROR)], up * flip, facing * flip
        x.append(skeleton_features(joints))
        y.append(np.concatenate([up, facing]))
    return np.array(x, np.float32), np.array(y, np.float32)


def evaluate_frame(model, samples) -> dict:
    """Median and 90th-percentile errors (degrees) of up and facing, the pipeline's
    (the canonical axes) and the skeleton-frame model's (`model`: its arrays)."""
    from .metrics import angle_deg
    from .orient import skeleton_frame

    errors = {k: [] for k in ("up_before", "up", "facing_before", "facing")}
    for s in samples:
        up, facing = skeleton_frame(s["joints"], model)
        errors["up_before"].append(angle_deg([0.0, 1.0, 0.0], s["up"]))
        errors["up"].append(angle_deg(up, s["up"]))
        errors["facing_before"].append(angle_deg([0.0, 0.0, 1.0], s["facing"]))
        errors["facing"].append(angle_deg(facing, s["facing"]))
    return {f"{k}_{q}": float(np.percentile(v, p)) for k, v in errors.items() for q, p in (("median", 50), ("p90", 90))}


def train_skeleton_frame(data, out, *, epochs: int = 600, seed: int = 0, hidden: int = 256, lr: float = 2e-3,
                         turns: int = 1, tilt_deg: float = 8.0, max_scans: int | None = None,
                         progress: bool = True) -> dict:
    """Train the skeleton-frame model (orient.skeleton_frame) on a synthetic dataset,
    or several (`data`: train on all their train splits, `turns` times each, validate
    on the first's val split once): the shipped pipeline's refined joints, the true up
    and facing as targets (loss: squared distance of the unit vectors); write `out`
    (.onnx). Fresh tilts and mirrors every epoch. Most of the time goes to the
    pipeline's joints (an hour for the seed-1 train split twice), which are kept beside
    `out` as they come and resume a stopped run; the fit itself (minutes) has no
    checkpoint. Returns the validation metrics."""
    start = time.time()

    def load(folder, split):
        # the samples are kept beside `out` as they come, so that a stopped run goes on
        tag = hashlib.sha1(str(Path(folder).resolve()).encode()).hexdigest()[:8]
        return load_frame_samples(folder, split, turns=turns if split == "train" else 1, seed=seed,
                                  max_scans=max_scans, progress=progress,
                                  resume=Path(out).with_name(f"{Path(out).stem}.{tag}.{split}.samples.npz"))

    train, val, sources = _train_and_val(data, load)
    meta = {"data": sources, "train": len(train), "val": len(val), "turns": turns, "seed": seed, "epochs": epochs,
            "hidden": hidden, "lr": lr}
    return fit_skeleton_frame(train, val, out, epochs=epochs, seed=seed, hidden=hidden, lr=lr, tilt_deg=tilt_deg,
                              progress=progress, meta=meta, start=start)


def fit_skeleton_frame(train, val, out, *, epochs: int, seed: int, hidden: int, lr: float, tilt_deg: float,
                       progress: bool = False, meta: dict | None = None, start: float | None = None) -> dict:
    """train_skeleton_frame's fit, on samples from load_frame_samples."""
    import torch
    from tqdm import tqdm

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    start = time.time() if start is None else start
    x0, _ = frame_batch(train, rng, tilt_deg=tilt_deg)
    mean, std = x0.mean(0), x0.std(0) + 1e-6
    net = torch.nn.Sequential(torch.nn.Linear(x0.shape[1], hidden), torch.nn.ReLU(),
                              torch.nn.Linear(hidden, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 6))
    optimizer = torch.optim.Adam(net.parameters(), lr=lr)
    for epoch in tqdm(range(epochs), desc="skeleton frame", disable=not progress):
        _cosine_lr(optimizer, lr, epoch, epochs)
        x, y = frame_batch(train, rng, tilt_deg=tilt_deg)
        x, y = torch.from_numpy((x - mean) / std), torch.from_numpy(y)
        order = torch.randperm(len(x))
        for i in range(0, len(order), 64):
            b = order[i:i + 64]
            p = net(x[b]).reshape(-1, 2, 3)
            p = p / p.norm(dim=2, keepdim=True).clamp_min(1e-6)
            loss = ((p - y[b].reshape(-1, 2, 3)) ** 2).sum((1, 2)).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    meta = {**(meta or {}), "tilt_deg": tilt_deg, "wall_s": round(time.time() - start, 1)}
    return evaluate_frame(_save_mlp(out, net, mean, std, meta), val)
