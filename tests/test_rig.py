"""`scanrig rig` and `scanrig.rig()` with the shipped weights: the contract of DESIGN.md
sections 2 to 4, and an accuracy floor on fixed scans."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

import scanrig
from scanrig.cli import main
from scanrig.orient import SoleOptions
from scanrig.skeleton import JOINT_NAMES, PARENTS

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "scan.ply"


@pytest.fixture(scope="module")
def example_rig():
    return scanrig.rig(EXAMPLE)


def test_rig_json_schema(tmp_path, capsys):
    assert main(["rig", str(EXAMPLE), "--out", str(tmp_path), "--preview"]) == 0
    out = json.loads((tmp_path / "scan.rig.json").read_text())
    assert out["format"] == "scanrig.rig/1" and out["input"] == "scan.ply" and out["units"] == "mm"
    assert list(out["joints"]) == list(JOINT_NAMES)
    assert all(len(p) == 3 and all(np.isfinite(p)) for p in out["joints"].values())
    assert out["parents"] == {n: (None if p < 0 else JOINT_NAMES[p]) for n, p in zip(JOINT_NAMES, PARENTS)}
    assert all(0 <= c <= 1 for c in out["confidence"].values()) and list(out["confidence"]) == list(JOINT_NAMES)
    for key in ("up", "facing"):
        assert np.isclose(np.linalg.norm(out[key]), 1, atol=1e-5)
    assert abs(np.dot(out["up"], out["facing"])) < 1e-5
    assert {"load", "interior", "orient", "segment", "joints"} <= set(out["timings_s"])
    assert (tmp_path / "scan.rig.png").stat().st_size > 10_000
    assert "scan.rig.json" in capsys.readouterr().out
    assert not list(tmp_path.glob("*.tmp"))


def test_a_rig_from_an_older_version_refuses_joint_moves_clearly(example_rig):
    """A rig pickled before the spheres' radii were kept (the server's saved jobs)
    cannot recompute its skin: a clear error, not an internal one."""
    import dataclasses

    old = dataclasses.replace(example_rig, radii=None)
    with pytest.raises(ValueError, match="older scanrig"):
        old.with_joints({"l_elbow": example_rig.joints[7]})
    assert example_rig.with_joints({"l_elbow": example_rig.joints[7]}).weights is not None


def test_joints_are_in_the_input_frame_and_units(example_rig):
    scan = trimesh.load(EXAMPLE, process=False)
    # millimetres, inside the scan's bounding box, and spread over a body's height
    low, high = scan.bounds
    assert ((example_rig.joints > low - 50) & (example_rig.joints < high + 50)).all()
    along_up = example_rig.joints @ example_rig.up
    assert 1200 < np.ptp(along_up) < 2000  # head to toe of a ~1.7 m body, in mm


def test_rotated_copy_gives_rotated_joints(example_rig):
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_euler("xyz", [40, -70, 15], degrees=True).as_matrix()
    scan = trimesh.load(EXAMPLE, process=False)
    turned = scanrig.rig((np.asarray(scan.vertices) @ rotation.T / 10.0, np.asarray(scan.faces)), units="cm")
    expected = example_rig.joints @ rotation.T / 10.0
    assert np.median(np.linalg.norm(turned.joints - expected, axis=1)) < 3.0  # cm


def test_errors_exit_2_one_line_and_no_output(tmp_path, capsys):
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    code = main(["rig", str(tmp_path / "missing.ply"), str(bad), str(EXAMPLE), "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("scanrig: error: ") for e in err)
    assert "missing.ply" in err[0] and "bad.obj" in err[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.obj", "scan.rig.glb", "scan.rig.json"]


@pytest.mark.parametrize("shape", ["ball"])
def test_non_human_objects_are_refused(tmp_path, capsys, shape):
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    path = tmp_path / f"{shape}.ply"
    mesh.export(path)
    assert main(["rig", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "human" in err
    assert not (tmp_path / f"{shape}.rig.json").exists()


@pytest.mark.slow  # a process per bad option
def test_bad_options_exit_2():
    for args in (["--up", "sideways"], ["--format", "fbx"], ["--units", "km"]):
        result = subprocess.run([sys.executable, "-m", "scanrig", "rig", str(EXAMPLE), *args],
                                capture_output=True, text=True)
        assert result.returncode == 2 and result.stderr.count("\n") == 1, args
        assert "Traceback" not in result.stderr


def test_known_up_and_no_orient(tmp_path):
    from scanrig.metrics import angle_deg

    scan = trimesh.load(Path(__file__).parent / "data" / "anny_body.ply", process=False)
    given = scanrig.rig(scan, up="y")
    assert np.allclose(given.up, [0, 1, 0])
    upright = scanrig.rig(scan, orient=False)  # the input axes are the body's
    assert np.allclose(upright.up, [0, 1, 0]) and np.allclose(upright.facing, [0, 0, 1])
    assert angle_deg(given.facing, [0, 0, 1]) < 20


def test_a_floor_in_the_scan_gives_the_rig_its_up():
    """The up of a scan standing on a floor slab is the floor's normal, whatever the
    rotation; switched off, it is the networks' (a degree or more off)."""
    from conftest import random_rotation
    from scanrig.metrics import angle_deg

    body = trimesh.load(Path(__file__).parent / "data" / "anny_body.ply", process=False)
    slab = trimesh.creation.box(extents=[1.2, 0.02, 1.0])
    slab.apply_translation([0.0, body.vertices[:, 1].min() - 0.012, 0.0])
    scan = trimesh.util.concatenate([body, slab])
    rotation = random_rotation(11)
    scan.vertices = scan.vertices @ rotation.T
    rig = scanrig.rig(scan, skin=False)
    assert rig.up_from == "floor" and angle_deg(rig.up, rotation[:, 1]) < 0.01
    assert angle_deg(rig.facing, rotation[:, 2]) < 15
    # without it, the soles on it give it too, as the networks alone do not
    assert angle_deg(scanrig.rig(scan, skin=False, level_up=False).up, rotation[:, 1]) < 0.5
    networks = scanrig.rig(scan, skin=False, level_up=False, soles=SoleOptions(enabled=False))
    assert angle_deg(networks.up, rotation[:, 1]) > 0.1


def test_a_table_the_body_lies_on_does_not_give_the_up():
    """A body lying on its side on a table, its spread arms as tall as half its length:
    the loader drops the table as a floor, whose normal lies across the networks' up,
    so the body's own up stands and the joints are the body's alone (read upright
    along the table's normal, the example scan's were 0.6 m off)."""
    body = trimesh.load(Path(__file__).parent / "data" / "anny_body.ply", process=False)
    lying = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # up along +x, left along -y
    vertices = body.vertices @ lying.T
    table = trimesh.creation.box(extents=[2.2, 0.02, 1.0])
    table.apply_translation([vertices[:, 0].mean(), vertices[:, 1].min() - 0.011, vertices[:, 2].mean()])
    scan = trimesh.util.concatenate([trimesh.Trimesh(vertices, body.faces, process=False), table])
    assert scanrig.load_scan(scan).floor_up @ [0, 1, 0] > 0.99
    rig = scanrig.rig(scan, skin=False)
    assert rig.up_from in ("networks", "soles")
    alone = scanrig.rig(body, skin=False).joints @ lying.T
    assert np.linalg.norm(rig.joints - alone, axis=1).max() < 0.03


def test_a_brim_over_the_head_is_not_taken_for_the_floor():
    """A small thin piece just over the head (a hat's brim, 2 % of the body's area)
    passes the loader's floor test with the body hanging under it; the body's own up,
    the other way, overrules it."""
    from scanrig.metrics import angle_deg

    body = trimesh.load(Path(__file__).parent / "data" / "anny_body.ply", process=False)
    brim = trimesh.creation.box(extents=[0.14, 0.01, 0.14])
    brim.apply_translation([0.0, body.vertices[:, 1].max() + 0.006, 0.0])
    scan = trimesh.util.concatenate([body, brim])
    loaded = scanrig.load_scan(scan)
    assert angle_deg(loaded.floor_up, [0, -1, 0]) < 0.01 and loaded.floor_area < 0.03
    rig = scanrig.rig(scan, skin=False)
    assert rig.up_from in ("networks", "soles") and angle_deg(rig.up, [0, 1, 0]) < 15


def test_accuracy_floor_on_fixed_synthetic_scans(fixed_scans):
    """A regression guard on three fixed synthetic scans (seed 7777, never trained on)."""
    from scanrig.eval import Case, score

    pcks = []
    for index, s in enumerate(fixed_scans):
        rig = scanrig.rig((s["vertices"], s["faces"]), units=str(s["units"]))
        case = Case(str(index), s["vertices"], s["faces"], str(s["units"]), s["joints"], s["up"],
                    s["facing"], float(s["height_m"]), 0.0)
        result = score(case, rig)
        assert not result["lr_swap"]
        pcks.append(result["pck"])
    assert np.mean(pcks) >= 0.7, pcks


def test_the_last_bits_of_the_orientation_do_not_change_the_rig(body, monkeypatch):
    """The orientation's up and facing moved by 1e-7 (what a BLAS with other threads
    changes, magnified by the segmenter's point sampling): the same joints to 1e-9."""
    from scanrig import pipeline
    from scanrig.orient import Orientation

    plain = scanrig.rig(body, skin=False)
    estimate = pipeline.estimate_orientation

    def nudged(cloud, up=None):
        found = estimate(cloud, up=up)
        return Orientation(found.up + 1e-7, found.facing - 1e-7, found.confidence)
    monkeypatch.setattr(pipeline, "estimate_orientation", nudged)
    again = scanrig.rig(body, skin=False)
    np.testing.assert_allclose(again.joints, plain.joints, rtol=0, atol=1e-9)
