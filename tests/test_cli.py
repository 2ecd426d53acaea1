import subprocess
import sys

import numpy as np
import trimesh

from scanrig.cli import main


def test_interior_command_writes_ply(tmp_path, body, capsys):
    scan = tmp_path / "person.obj"
    trimesh.Trimesh(body.vertices * 100.0, body.faces).export(scan)  # centimetres
    assert main(["interior", str(scan), "--out", str(tmp_path / "out")]) == 0
    cloud = trimesh.load(tmp_path / "out" / "person.interior.ply")
    points = np.asarray(cloud.vertices)
    assert 1800 <= len(points) <= 2600
    # written in the input's frame and units (cm)
    assert np.ptp(points[:, 1]) > 100.0
    assert "units cm" in capsys.readouterr().out


def test_errors_are_one_line_and_exit_2(tmp_path, body, capsys):
    good = tmp_path / "good.ply"
    body.export(good)
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"solid nothing\nendsolid\n")
    code = main(["interior", str(tmp_path / "missing.obj"), str(bad), str(good)])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2
    assert err[0].startswith("scanrig: error: ") and "missing.obj: file not found" in err[0]
    assert err[1].startswith(f"scanrig: error: {bad}: ")
    assert (tmp_path / "good.interior.ply").exists()
    assert not (tmp_path / "bad.interior.ply").exists()
    assert not list(tmp_path.glob("*.tmp"))


def test_an_out_folder_that_is_a_file_exits_2(tmp_path, body, capsys):
    good, taken = tmp_path / "good.ply", tmp_path / "taken"
    body.export(good)
    taken.write_text("a file where the folder should be")
    for arguments in (["rig"], ["batch", "--quiet"]):
        assert main(arguments + [str(good), "--out", str(taken)]) == 2
        assert capsys.readouterr().err == f"scanrig: error: --out {taken}: a file, not a folder\n"
    assert taken.read_text() == "a file where the folder should be"


def test_bad_arguments_exit_2(capsys):
    result = subprocess.run([sys.executable, "-m", "scanrig", "interior", "x.obj", "--units", "km"],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "invalid choice" in result.stderr
    assert "Traceback" not in result.stderr


def test_rig_gives_scans_of_one_name_their_own_outputs(tmp_path, body, capsys):
    """scan.ply and scan.obj into one folder each get their own files (the batch's
    short hash of the input's name); a scan named twice is rigged once."""
    for suffix in (".ply", ".obj"):
        body.export(tmp_path / f"scan{suffix}")
    ply, obj = str(tmp_path / "scan.ply"), str(tmp_path / "scan.obj")
    assert main(["rig", ply, obj, ply, "--format", "json", "--out", str(tmp_path / "out")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert len(written) == 2 and all(name.startswith("scan-") and name.endswith(".rig.json") for name in written)


def test_rig_names_the_files_a_scan_names_that_are_not_there(tmp_path, body, capsys):
    """An OBJ whose texture (or .mtl) is not beside it is rigged, untextured, and the
    summary says which file it lacks rather than losing the look without a word."""
    from PIL import Image

    uv = (body.vertices[:, :2] - body.vertices[:, :2].min(0)) / np.ptp(body.vertices[:, :2], axis=0)
    trimesh.Trimesh(body.vertices, body.faces, process=False, visual=trimesh.visual.TextureVisuals(
        uv=uv, image=Image.new("RGB", (8, 8)))).export(tmp_path / "scan.obj")
    texture = next(p for p in tmp_path.iterdir() if p.name.startswith("material") and p.suffix != ".mtl")
    assert main(["rig", str(tmp_path / "scan.obj"), "--out", str(tmp_path / "a"), "--format", "json"]) == 0
    assert "not found" not in capsys.readouterr().out
    texture.unlink()
    assert main(["rig", str(tmp_path / "scan.obj"), "--out", str(tmp_path / "b"), "--format", "json"]) == 0
    assert f"files it names not found: {texture.name})" in capsys.readouterr().out
