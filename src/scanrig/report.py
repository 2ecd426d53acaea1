"""Markdown reports of evaluation runs, with their figures beside them."""
from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np

from .io import atomic_write
from .skeleton import JOINT_NAMES

HEADLINE = (("cd_j2j_pct", "CD-J2J % height", ".2f"), ("precision_pct", "precision@5cm %", ".1f"),
            ("recall_pct", "recall@5cm %", ".1f"), ("iou_pct", "IoU %", ".1f"),
            ("pck5_pct", "PCK@5cm %", ".1f"), ("mean_error_cm", "mean error cm", ".2f"),
            ("lr_swaps", "L/R swaps", "d"), ("facing_median_deg", "facing median deg", ".1f"),
            ("up_median_deg", "up median deg", ".1f"), ("failed", "failed", "d"))


def headline_table(rows: dict) -> str:
    """Markdown table, one row per named summary."""
    lines = ["| run | n | " + " | ".join(h for _, h, _ in HEADLINE) + " |",
             "|---|---:|" + "---:|" * len(HEADLINE)]
    for name, s in rows.items():
        cells = [format(s[k], f) if k in s else "" for k, _, f in HEADLINE]
        lines.append(f"| {name} | {s['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_joint_table(summary: dict) -> str:
    lines = ["| joint | error cm | PCK@5cm % |", "|---|---:|---:|"]
    for name in JOINT_NAMES:
        lines.append(f"| {name} | {summary['per_joint_error_cm'][name]:.2f} | "
                     f"{summary['per_joint_pck_pct'][name]:.1f} |")
    return "\n".join(lines)


def stage_table(records) -> str:
    good = [r for r in records if "timings_s" in r]
    stages = sorted({k for r in good for k in r["timings_s"]}, key=list(good[0]["timings_s"]).index)
    lines = ["| stage | median s | p95 s |", "|---|---:|---:|"]
    for stage in stages:
        t = [r["timings_s"].get(stage, 0.0) for r in good]
        lines.append(f"| {stage} | {np.median(t):.3f} | {np.percentile(t, 95):.3f} |")
    wall = [r["wall_s"] for r in good]
    lines.append(f"| all (rig() wall) | {np.median(wall):.3f} | {np.percentile(wall, 95):.3f} |")
    return "\n".join(lines)


def figures(records, folder: Path, stem: str) -> list:
    """Per-joint error bars and error against rotation angle; returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    good = [r for r in records if "error" not in r]
    errors = 100 * np.array([r["joint_errors_m"] for r in good])
    names = []
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.bar(range(21), errors.mean(0), yerr=errors.std(0), color="#4c72b0", capsize=2)
    ax.axhline(5, color="k", ls="--", lw=1, label="5 cm")
    ax.set_xticks(range(21), JOINT_NAMES, rotation=60, ha="right")
    ax.set_ylabel("error (cm)")
    ax.legend()
    fig.tight_layout()
    names.append(_save(fig, folder / f"{stem}_per_joint.png"))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    angle = [r["rotation_deg"] for r in good]
    ax.scatter(angle, errors.mean(1), s=6, alpha=0.6)
    ax.set_xlabel("rotation from upright (deg)")
    ax.set_ylabel("mean joint error (cm)")
    fig.tight_layout()
    names.append(_save(fig, folder / f"{stem}_vs_rotation.png"))
    plt.close("all")
    return names


def worst_gallery(records, cases, path: Path, count: int = 12) -> str | None:
    """A grid of the `count` worst-rigged cases (largest mean joint error): the scan
    from the front in the rig's upright frame, the predicted skeleton in colour and the
    true one dashed black. `cases` regenerates the cases (seeded, like the records)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .export.preview import draw_skeleton
    from .pipeline import RigOptions, rig

    good = [r for r in records if "error" not in r]
    worst = sorted(good, key=lambda r: -np.mean(r["joint_errors_m"]))[:count]
    wanted = {r["name"]: r for r in worst}
    found = {c.name: c for c in cases if c.name in wanted}
    if not found:
        return None
    columns = min(6, len(found))
    rows = int(np.ceil(len(found) / columns))
    fig, axes = plt.subplots(rows, columns, figsize=(2.4 * columns, 3.6 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, r in zip(axes.ravel(), [w for w in worst if w["name"] in found]):
        case = found[r["name"]]
        result = rig(case.source, RigOptions(skin=False, units=case.units))
        points = result.frame.to_canonical(result.scan.vertices)
        points = points[:: max(1, len(points) // 8000)]
        ax.scatter(points[:, 0], points[:, 1], s=0.2, c="#aaaaaa", linewidths=0)
        draw_skeleton(ax, result.frame.to_canonical(result.joints)[:, :2], result.confidence)
        draw_skeleton(ax, result.frame.to_canonical(case.joints)[:, :2], colour="black", style="--")
        ax.set_aspect("equal")
        ax.set_title(f"{r['name']}\n{100 * np.mean(r['joint_errors_m']):.1f} cm", fontsize=7)
    fig.tight_layout()
    name = _save(fig, path)
    plt.close(fig)
    return name


def _save(fig, path: Path) -> str:
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    return path.name


def write_report(path, records: dict, summaries: dict, run: dict, title: str = "scanrig evaluation",
                 cases=None) -> None:
    """records and summaries: pipeline name -> records / summary; "scanrig" is ours.
    cases: the cases again (an iterable), for the gallery of the worst."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ours = records["scanrig"]
    images = figures(ours, path.parent, path.stem)
    if cases is not None:
        gallery = worst_gallery(ours, cases, path.parent / f"{path.stem}_worst.png")
        images += [gallery] if gallery else []
    failures = [r for r in ours if "error" in r]
    text = [f"# {title}", "",
            f"Data `{run.get('data')}`, rotation `{run.get('rotate')}`, damage `{run.get('damage')}`, "
            f"{run.get('repeats')} repeats, seed {run.get('seed')}; machine {platform.machine()}, "
            f"{os.cpu_count()} cores.", "",
            headline_table(summaries), "", "## Per joint", "", per_joint_table(summaries["scanrig"]), "",
            "## Runtime per stage", "", stage_table(ours), "",
            *[f"![{name}]({name})" for name in images], ""]
    if failures:
        text += ["## Failures", ""] + [f"- {r['name']}: {r['error']}" for r in failures] + [""]
    with atomic_write(path, "w") as f:
        f.write("\n".join(text))


# the sections of docs/RESULTS.md that benchmarks/robustness.py and benchmarks/skeletons.py
# write (paper_tables.py keeps them)
ROBUSTNESS = "## Robustness matrix: realval as every kind of input"
POSED = "## Robustness matrix on posed bodies: realval in the data engine's poses"
CONVENTIONS = "## Skeleton conventions: realval in its own skeletons, leave one subject out"


def section(text: str, heading: str) -> str:
    """The part of a Markdown text from the line `heading` to the next '## ' heading
    (or the end), or '' where there is none."""
    lines = text.splitlines()
    if heading not in lines:
        return ""
    start = lines.index(heading)
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return "\n".join(lines[start:end]).rstrip() + "\n"


def with_section(text: str, heading: str, body: str) -> str:
    """The text with its section `heading` replaced by `body` (appended where absent)."""
    new = f"{heading}\n\n{body.strip()}\n"
    old = section(text, heading)
    return text.replace(old, new) if old else text.rstrip() + "\n\n" + new
