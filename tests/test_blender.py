"""The rig and its animation as Blender imports and plays them (Debian's `blender`,
headless, through tools/blender_check.py): one armature named after the scan, bones
along their limbs, nothing scaled or turned, and the same mesh and joints, frame by
frame, as the glTF spec's skinning gives (animate.posed_vertices)."""
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import scanrig
from scanrig.animate import MOTIONS, animate, load_rig_glb, posed_joints, posed_vertices, rest_edges
from scanrig.skeleton import JOINT_NAMES

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "scan.ply"


def blender_report(path, out, frames=8) -> dict:
    if shutil.which("blender") is None:
        pytest.fail("Blender is needed (apt install blender python3-numpy)")
    subprocess.run(["blender", "-b", "--factory-startup", "--python-exit-code", "1", "--python",
                    str(ROOT / "tools" / "blender_check.py"), "--", str(path), str(out), str(frames)],
                   check=True, capture_output=True, timeout=300)
    return json.loads(Path(out).read_text())


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    folder = tmp_path_factory.mktemp("blender")
    rig = scanrig.rig(EXAMPLE)
    rig_path = rig.save(folder / "scan.rig.glb")
    out = folder / "walk.glb"
    animate(rig_path, MOTIONS / "cmu_mb_02_01_walk.bvh", out)
    return rig_path, out, folder


def test_blender_imports_one_armature_with_bones_along_the_limbs(walk):
    rig_path, _, folder = walk
    report = blender_report(rig_path, folder / "rig.json")
    assert report["armatures"] == ["scan_skeleton"] and report["meshes"] == ["scan"]
    assert sorted(report["bones"]) == sorted(JOINT_NAMES)
    assert max(report["bone_limb_deg"].values()) < 5
    for placed in report["objects"].values():  # metres already: no scale, no turn
        assert np.allclose(placed["scale"], 1, atol=1e-5) and placed["rotation_deg"] < 1e-3


def test_blender_plays_the_animation_as_the_file_says(walk):
    _, out, folder = walk
    report = blender_report(out, folder / "walk.json")
    assert report["action"].startswith("scan_cmu_mb_02_01_walk")
    rig = load_rig_glb(out)
    edges, rest, _ = rest_edges(rig)
    for frame in report["frames"]:
        key = frame["key"]
        ours = posed_joints(rig, key)[:, :3, 3]  # metres, +Y up: the file's frame
        theirs = np.array([frame["heads"][name] for name in JOINT_NAMES])
        assert np.abs(ours - theirs).max() < 1e-3
        posed = posed_vertices(rig, key)
        stretched = np.mean(np.linalg.norm(posed[edges[:, 0]] - posed[edges[:, 1]], axis=1) > 2 * rest)
        assert abs(stretched - frame["over_2x"]) < 2e-3


def test_blender_imports_a_mixamo_named_t_pose(tmp_path):
    from scanrig.bvh import JOINT_MAPS
    from scanrig.export import ExportOptions

    rig = scanrig.rig(EXAMPLE)
    path = rig.save(tmp_path / "scan.rig.glb", ExportOptions(bone_names="mixamo", rest_pose="t"))
    report = blender_report(path, tmp_path / "t.json")
    assert sorted(report["bones"]) == sorted(JOINT_MAPS["mixamo"].values())
    assert max(report["bone_limb_deg"].values()) < 5
