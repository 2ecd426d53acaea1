"""Textured scans as users bring them, through to the animated GLB.

    python benchmarks/textured.py [--data ../shared/data/realval] [--limit N] [--texture 8192]

1. UV seams: each realval mesh cut into 8 UV charts (left and right of its midplane x
   4 height bands; the seams' vertices repeated, as a textured export holds them) and
   textured, written as an OBJ with its JPEG, rigged, saved and walked
   (cmu_mb_02_01_walk): the widest gap that opens between the copies of one vertex in
   the walk (the GLB's mesh is the mesh as given, its seams and all).
2. A photogrammetry-style scan: the test body standing on a floor slab, one textured
   mesh, an N x N photo-like JPEG texture, as OBJ: `scanrig rig` wall time (whole
   process), the GLB's size, how many of its vertices lie at the floor's height, and
   how far those move in the walk.
3. A game avatar: the test body as a glTF scene of 5 meshes, each with its own 2048-px
   texture (the hair's with an alpha mode, BLEND): `scanrig rig` wall time, the GLB's
   size, its primitives and the hair's alpha mode.
"""
import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
import scanrig  # noqa: E402
from scanrig.animate import MOTIONS, accessor_array, animate, load_rig_glb, posed_vertices  # noqa: E402

WALK = MOTIONS / "cmu_mb_02_01_walk.bvh"


def cut_into_charts(mesh, image):
    """The mesh with its vertices repeated along the seams of 8 UV charts, textured."""
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    centre = v[f].mean(axis=1)
    chart = (centre[:, 0] > np.median(centre[:, 0])) * 4 + np.digitize(
        centre[:, 1], np.quantile(centre[:, 1], [0.25, 0.5, 0.75]))
    copies, index = np.unique((f * 8 + chart[:, None]).ravel(), return_inverse=True)
    vertices = v[copies // 8]
    uv = np.column_stack([(copies % 8) / 8.0, (vertices[:, 1] - vertices[:, 1].min()) / np.ptp(vertices[:, 1])])
    return trimesh.Trimesh(vertices, index.reshape(-1, 3), process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, image=image))


def walk_frames(path):
    """The rig's walk: (its file, the frames measured)."""
    rig_file = load_rig_glb(path)
    count = rig_file.document.accessors[rig_file.document.animations[0].samplers[0].input].count
    return rig_file, np.unique(np.linspace(0, count - 1, 40).astype(int))


def seam_gap(mesh_path, folder) -> float:
    """The widest gap (metres) between copies of one vertex in the walk."""
    rig = scanrig.rig(mesh_path)
    animate(rig.save(folder / "seams.rig.glb"), WALK, folder / "seams.walk.glb")
    rig_file, frames = walk_frames(folder / "seams.walk.glb")
    document = rig_file.document
    rest = accessor_array(document, document.meshes[0].primitives[0].attributes.POSITION)
    _, group = np.unique(rest, axis=0, return_inverse=True)
    group = group.ravel()
    widest = 0.0
    for frame in frames:
        posed = posed_vertices(rig_file, frame)
        centre = np.zeros((group.max() + 1, 3))
        np.add.at(centre, group, posed)
        centre /= np.bincount(group)[:, None]
        widest = max(widest, 2 * float(np.linalg.norm(posed - centre[group], axis=1).max()))
    return widest


def photo_texture(n, seed=0) -> Image.Image:
    """An n x n image with a photo's statistics: smooth colour and fine noise."""
    rng = np.random.default_rng(seed)
    low = Image.fromarray(rng.integers(0, 256, (max(n // 64, 2),) * 2 + (3,), dtype=np.uint8))
    base = np.asarray(low.resize((n, n), Image.BICUBIC)).astype(np.float32)
    return Image.fromarray(np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8))


def rig_command(path) -> float:
    """`scanrig rig PATH` (GLB and JSON beside it), as a user runs it: its wall time, s."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "scanrig", "rig", str(path), "--out", str(path.parent)],
                   env=dict(os.environ, PYTHONPATH=str(ROOT / "src")), check=True, capture_output=True)
    return time.perf_counter() - start


def floor_scan(folder, n) -> dict:
    body = trimesh.load(ROOT / "tests" / "data" / "anny_body.ply", process=False)
    floor = trimesh.creation.box(extents=[1.2, 0.02, 1.2]).subdivide().subdivide()
    floor.apply_translation([0.0, body.vertices[:, 1].min() - 0.01, 0.0])
    both = trimesh.util.concatenate([body, floor])
    uv = (both.vertices[:, :2] - both.vertices[:, :2].min(0)) / np.ptp(both.vertices[:, :2], axis=0)
    photo_texture(n).save(folder / "skin.jpg", quality=90)
    scan = trimesh.Trimesh(both.vertices, both.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.open(folder / "skin.jpg")))
    scan.export(folder / "scan.obj")
    texture = sum(p.stat().st_size for p in folder.glob("material*") if p.suffix != ".mtl")
    wall = rig_command(folder / "scan.obj")
    glb = folder / "scan.rig.glb"
    animate(glb, WALK, folder / "scan.walk.glb")
    rig_file, frames = walk_frames(folder / "scan.walk.glb")
    rest = posed_vertices(rig_file, 0)
    low = rest[:, 1] < 0.0  # upright metres, the feet on y = 0: the floor lies below them
    move = max(float(np.linalg.norm(posed_vertices(rig_file, k)[low] - rest[low], axis=1).max(initial=0.0))
               for k in frames)
    return {"texture_mb": texture / 1e6, "wall_s": wall, "glb_mb": glb.stat().st_size / 1e6,
            "floor_vertices": int(low.sum()), "floor_move_m": move, "body_vertices": len(body.vertices),
            "glb_vertices": len(rest)}


def avatar_scene(folder) -> dict:
    body = trimesh.load(ROOT / "tests" / "data" / "anny_body.ply", process=False)
    v, f = np.asarray(body.vertices), np.asarray(body.faces)
    height = v[f].mean(axis=1)[:, 1]
    band = np.digitize(height, np.quantile(height, [0.2, 0.4, 0.6, 0.8]))
    scene = trimesh.Scene()
    for k in range(5):
        part = body.submesh([np.flatnonzero(band == k)], append=True)
        uv = (part.vertices[:, :2] - part.vertices[:, :2].min(0)) / np.ptp(part.vertices[:, :2], axis=0)
        image = photo_texture(2048, seed=k)
        if k == 4:  # the hair: cards with see-through parts
            pixels = np.asarray(image.convert("RGBA")).copy()
            pixels[::8, :, 3] = 0
            image = Image.fromarray(pixels)
        material = trimesh.visual.material.PBRMaterial(name=f"part{k}", baseColorTexture=image,
                                                       alphaMode="BLEND" if k == 4 else None)
        part.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        scene.add_geometry(part, node_name=f"part{k}")
    scene.export(folder / "avatar.glb")
    wall = rig_command(folder / "avatar.glb")
    import pygltflib

    glb = folder / "avatar.rig.glb"
    document = pygltflib.GLTF2().load(str(glb))
    return {"wall_s": wall, "glb_mb": glb.stat().st_size / 1e6, "in_mb": (folder / "avatar.glb").stat().st_size / 1e6,
            "primitives": len(document.meshes[0].primitives),
            "blend": sorted(m.name for m in document.materials if m.alphaMode == "BLEND")}


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "realval"))
    parser.add_argument("--limit", type=int, help="the first N meshes only")
    parser.add_argument("--texture", type=int, default=8192, help="the floor scan's texture's side, pixels")
    args = parser.parse_args()
    meshes = sorted(Path(args.data).glob("*/rest.ply"))[: args.limit]
    if not meshes:
        raise SystemExit(f"benchmarks/textured.py: no */rest.ply in {args.data}")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    gaps = []
    with tempfile.TemporaryDirectory() as name:
        folder = Path(name)
        for path in meshes:
            cut = cut_into_charts(trimesh.load(path, process=False), Image.new("RGB", (64, 64), (180, 140, 120)))
            cut.export(folder / "seams.obj")
            gaps.append(seam_gap(folder / "seams.obj", folder))
            print(f"{path.parent.name}: widest seam gap in the walk {100 * gaps[-1]:.2f} cm", flush=True)
        print(f"\nUV seams, {len(gaps)} meshes x 8 charts, walk: widest seam gap median "
              f"{100 * np.median(gaps):.2f} cm, max {100 * max(gaps):.2f} cm")
        floor = floor_scan(folder, args.texture)
        avatar = avatar_scene(folder)
    print(f"\nThe test body on a floor slab, textured ({args.texture} px JPEG, {floor['texture_mb']:.1f} MB), as OBJ:"
          f" `scanrig rig` {floor['wall_s']:.1f} s, GLB {floor['glb_mb']:.1f} MB, {floor['glb_vertices']} vertices"
          f" (the body's {floor['body_vertices']}); {floor['floor_vertices']} at the floor's height, moving up to"
          f" {100 * floor['floor_move_m']:.1f} cm in the walk")
    print(f"\nA 5-material glTF avatar, 2048-px textures ({avatar['in_mb']:.1f} MB): `scanrig rig`"
          f" {avatar['wall_s']:.1f} s, GLB {avatar['glb_mb']:.1f} MB, {avatar['primitives']} primitive(s),"
          f" alpha mode BLEND on: {', '.join(avatar['blend']) or 'none'}")


if __name__ == "__main__":
    main()
