"""Training: `scanrig train orient` (and, later, `segment`).

Seeded, resumable (a checkpoint after every epoch beside the output, picked up by the
next run with the same output path), with a progress bar. Training reads the geometry
that the data engine precomputed (interior clouds) and never recomputes it.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .geometry import random_rotation, rotate
from .orient import OrientConfig, build_models, slice_images, up_input, yaw_of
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


def _perturb(up, rng, degrees):
    """up turned by a random angle of about `degrees` (the up network's error)."""
    axis = np.cross(up, rng.normal(size=3))
    return rotate(up, axis, np.radians(abs(rng.normal(0, degrees))))


def train_orient(data, out, *, epochs_up: int = 100, epochs_facing: int = 60, seed: int = 0,
                 batch: int = 32, progress: bool = True) -> dict:
    """Train the up network and the facing ViT on a synthetic dataset; write `out`.

    Returns the validation metrics (median and p95 angle errors, degrees).
    """
    import torch
    from tqdm import tqdm

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    config = OrientConfig()
    up_net, facing_net = build_models(config)
    train, val = load_clouds(data, "train"), load_clouds(data, "val")
    if not train or not val:
        raise ValueError(f"{data} has no train or val samples")
    out = Path(out)
    checkpoint = out.with_suffix(".ckpt")
    optim_up = torch.optim.Adam(up_net.parameters(), lr=1e-3)
    optim_facing = torch.optim.Adam(facing_net.parameters(), lr=5e-4)
    sched_up = torch.optim.lr_scheduler.StepLR(optim_up, step_size=20, gamma=0.6)
    sched_facing = torch.optim.lr_scheduler.StepLR(optim_facing, step_size=15, gamma=0.6)
    state = {"epoch_up": 0, "epoch_facing": 0, "wall_s": 0.0}
    if checkpoint.exists():  # resume
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False)
        up_net.load_state_dict(saved["up"])
        facing_net.load_state_dict(saved["facing"])
        optim_up.load_state_dict(saved["optim_up"])
        optim_facing.load_state_dict(saved["optim_facing"])
        sched_up.load_state_dict(saved["sched_up"])
        sched_facing.load_state_dict(saved["sched_facing"])
        state = saved["state"]
        rng = np.random.default_rng([seed, state["epoch_up"], state["epoch_facing"]])
        torch.manual_seed(seed + state["epoch_up"] * 1000 + state["epoch_facing"])

    def save_checkpoint():
        torch.save({"up": up_net.state_dict(), "facing": facing_net.state_dict(),
                    "optim_up": optim_up.state_dict(), "optim_facing": optim_facing.state_dict(),
                    "sched_up": sched_up.state_dict(), "sched_facing": sched_facing.state_dict(),
                    "state": state}, checkpoint)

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
    images = np.stack([slice_images(c, r, _perturb(u, rng, 2.0), config.slices, config.image)
                       for c, r, u, _ in train])
    yaws = np.stack([yaw_of(f, u) for _, _, u, f in train]).astype(np.float32)

    def facing_loss(chunk):
        angle = torch.from_numpy(rng.uniform(0, 2 * np.pi, len(chunk)).astype(np.float32))
        turned, target = _turn(torch.from_numpy(images[chunk]), torch.from_numpy(yaws[chunk]), angle)
        merged, per_slice = facing_net(turned)
        unit = merged / merged.norm(dim=1, keepdim=True).clamp_min(1e-6)
        return ((unit - target) ** 2).sum(1).mean() + 0.2 * ((per_slice - target[:, None]) ** 2).sum(2).mean()

    run_stage("facing", facing_net, optim_facing, sched_facing, epochs_facing, batch // 2, facing_loss)

    metrics = evaluate_orient(up_net, facing_net, config, val, seed=seed)
    torch.save({"config": dataclasses.asdict(config), "up": up_net.state_dict(),
                "facing": facing_net.state_dict(),
                "meta": {"data": str(data), "train": len(train), "val_n": len(val), "seed": seed,
                         "epochs_up": epochs_up, "epochs_facing": epochs_facing,
                         "wall_s": round(state["wall_s"], 1), "val_metrics": metrics}}, out)
    return metrics


def _turn(images, yaws, angle):
    """Turn slice images (b, k, h, w) and their facing (b, 2) by `angle` (b,) about up."""
    import torch

    c, s = torch.cos(angle), torch.sin(angle)
    # points turn by [[c, s], [-s, c]] on (x, z); the image samples at the inverse
    theta = torch.zeros(len(angle), 2, 3)
    theta[:, 0, 0], theta[:, 0, 1], theta[:, 1, 0], theta[:, 1, 1] = c, -s, s, c
    b, k, h, w = images.shape
    grid = torch.nn.functional.affine_grid(theta, (b, k, h, w), align_corners=False)
    turned = (torch.nn.functional.grid_sample(images, grid, align_corners=False) > 0.5).float()
    target = torch.stack([c * yaws[:, 0] + s * yaws[:, 1], -s * yaws[:, 0] + c * yaws[:, 1]], dim=1)
    return turned, target


def evaluate_orient(up_net, facing_net, config, clouds, *, seed: int = 0, rotations: int = 1) -> dict:
    """Up and facing angle errors (degrees) on clouds, each under random SO(3) rotations."""
    from .metrics import angle_deg
    from .orient import OrientationModel

    model = OrientationModel.__new__(OrientationModel)
    model.config, model.up_net, model.facing_net = config, up_net.eval(), facing_net.eval()
    rng = np.random.default_rng(seed + 1)
    up_errors, facing_errors = [], []
    for centers, radii, up, facing in clouds:
        for _ in range(rotations):
            rotation = random_rotation(rng)
            c = centers @ rotation.T
            predicted_up = model.predict_up(c, radii)
            predicted_facing, _ = model.predict_facing(c, radii, predicted_up)
            up_errors.append(angle_deg(predicted_up, rotation @ up))
            facing_errors.append(angle_deg(predicted_facing, rotation @ facing))
    up_errors, facing_errors = np.array(up_errors), np.array(facing_errors)
    return {"n": len(up_errors),
            "up_median_deg": float(np.median(up_errors)), "up_p99_deg": float(np.percentile(up_errors, 99)),
            "facing_median_deg": float(np.median(facing_errors)),
            "facing_within_20_pct": float(100 * np.mean(facing_errors <= 20))}


if __name__ == "__main__":
    import sys

    print(json.dumps(train_orient(sys.argv[1], sys.argv[2], epochs_up=int(sys.argv[3]),
                                  epochs_facing=int(sys.argv[4])), indent=1))
