"""Evaluation end to end on a two-subject folder in the realval format, the report, and
the left/right swap check."""
import json
import re
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from scanrig.cli import main
from scanrig.eval import Case, load_cases, score
from scanrig.skeleton import JOINT_NAMES, MIRROR, PARENTS
from scanrig.units import UNIT_SCALE

pytestmark = pytest.mark.slow  # rigging whole evaluation sets


def _realval_folder(root, fixed_scans):
    """Two subjects, upright metres, from the fixed synthetic scans."""
    for k, s in enumerate(fixed_scans[:2]):
        scale = UNIT_SCALE[str(s["units"])]
        rotation, shift = s["rotation"].astype(float), s["translation_m"].astype(float)
        upright = (s["vertices"] * scale - shift) @ rotation
        joints = (s["joints"] * scale - shift) @ rotation
        folder = root / f"subject{k}"
        folder.mkdir(parents=True)
        trimesh.Trimesh(upright, s["faces"], process=False).export(folder / "rest.ply")
        (folder / "rest_joints.json").write_text(json.dumps({"joints21": dict(zip(JOINT_NAMES, joints.tolist()))}))
    return root


def test_cases_are_seeded_and_turned(tmp_path, fixed_scans):
    folder = _realval_folder(tmp_path / "data", fixed_scans)
    a = list(load_cases(folder, repeats=2, seed=3))
    b = list(load_cases(folder, repeats=2, seed=3))
    assert len(a) == 4 and [c.name for c in a] == [c.name for c in b]
    assert all(np.allclose(x.vertices, y.vertices) for x, y in zip(a, b))
    assert not np.allclose(a[0].up, a[1].up)  # each repeat its own rotation
    for case in a:  # the truth turns with the scan
        assert np.isclose(np.linalg.norm(case.up), 1) and abs(case.up @ case.facing) < 1e-6


def test_posed_cases_are_the_meshes_in_seeded_poses(tmp_path, fixed_scans):
    """Each posed copy is its mesh in a pose of its own (every vertex kept, the bones'
    lengths too), the same from the same seed, and apart from the rest pose's copies."""
    folder = _realval_folder(tmp_path / "data", fixed_scans)
    rest = list(load_cases(folder, rotate_mode="none", damage="none", repeats=2, seed=3))
    posed = list(load_cases(folder, rotate_mode="none", damage="none", repeats=2, seed=3, posed=True))
    again = list(load_cases(folder, rotate_mode="none", damage="none", repeats=2, seed=3, posed=True))
    assert [c.name for c in posed] == [c.name for c in again] and len(posed) == 4
    assert all(np.array_equal(a.vertices, b.vertices) for a, b in zip(posed, again))
    assert [c.name.split("/")[0] for c in posed] == [c.name.split("/")[0] for c in rest]
    assert len({c.name for c in posed} | {c.name for c in rest}) == 8

    def bones(case):
        joints = case.joints * UNIT_SCALE[case.units]
        return np.array([np.linalg.norm(joints[k] - joints[p]) for k, p in enumerate(PARENTS) if p >= 0])

    for a, b in zip(rest, posed):
        assert a.vertices.shape == b.vertices.shape and a.height_m == b.height_m
        moved = np.linalg.norm((a.vertices - a.joints[0]) - (b.vertices - b.joints[0]), axis=1) * UNIT_SCALE[a.units]
        assert np.percentile(moved, 90) > 0.02  # posed, not merely moved
        assert np.allclose(bones(a), bones(b), atol=1e-6)
    # each copy as each kind of input: a soup has a vertex per corner, surface points no faces
    given = list(load_cases(folder, repeats=1, seed=3, posed=True, kinds=("mesh", "soup", "points")))
    assert [c.name.rsplit("/", 2)[1].rsplit("-", 1)[1] for c in given] == ["mesh", "soup", "points"] * 2
    assert np.array_equal(given[0].vertices.shape, posed[0].vertices.shape)
    assert len(given[1].vertices) == 3 * len(given[1].faces) and given[2].faces is None
    with pytest.raises(ValueError, match="unknown input kinds"):
        list(load_cases(folder, kinds=("mesh", "photo")))
    (tmp_path / "synth").mkdir()
    (tmp_path / "synth" / "manifest.json").write_text("{}")  # a synthetic dataset's mark
    with pytest.raises(ValueError, match="posed and damaged already"):
        list(load_cases(tmp_path / "synth", posed=True))


def test_eval_command_and_report(tmp_path, fixed_scans, capsys):
    folder = _realval_folder(tmp_path / "data", fixed_scans)
    report = tmp_path / "report" / "eval.md"
    assert main(["eval", "--data", str(folder), "--repeats", "1", "--seed", "0", "--report", str(report),
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[:out.rindex("}") + 1])
    ours = summary["scanrig"]
    assert ours["n"] == 2 and ours["failed"] == 0 and summary["run"]["seed"] == 0
    assert 0 <= ours["pck5_pct"] <= 100 and ours["cd_j2j_pct"] > 0
    text = report.read_text()
    assert "| scanrig | 2 |" in text and "## Per joint" in text and "| l_knee |" in text
    for image in ("eval_per_joint.png", "eval_vs_rotation.png", "eval_worst.png"):
        assert (report.parent / image).stat().st_size > 5000


def _modules_of_extras(*extras):
    """The top-level modules of the packages that only these extras of scanrig bring."""
    from importlib.metadata import packages_distributions, requires

    def name(requirement):
        return re.match(r"[A-Za-z0-9_.-]+", requirement).group(0).lower().replace("_", "-").replace(".", "-")
    only = {name(r) for r in requires("scanrig") if any(f'extra == "{e}"' in r for e in extras)}
    only -= {name(r) for r in requires("scanrig") if "extra ==" not in r}
    return sorted(m for m, dists in packages_distributions().items()
                  if any(name(d) in only for d in dists) and m.isidentifier())


def test_eval_with_scan_damage_needs_no_extra(tmp_path, fixed_scans):
    """eval --damage scan runs on the base install: every module of the synth and
    train extras unimportable, the data engine's damage (re-meshing, decimation,
    holes, floors) all the same."""
    folder = _realval_folder(tmp_path / "data", fixed_scans[:1])
    missing = _modules_of_extras("synth", "train")
    assert {"anny", "torch"} <= set(missing)
    script = ("import sys\n"
              "class Missing:\n"  # as if not installed (scipy looks into sys.modules for torch)
              "    def find_spec(self, name, path=None, target=None):\n"
              f"        if name.partition('.')[0] in {missing!r}: raise ImportError(name)\n"
              "sys.meta_path.insert(0, Missing())\n"
              "from scanrig.cli import main\n"
              f"code = main(['eval', '--data', {str(folder)!r}, '--damage', 'scan', '--repeats', '2', '--quiet'])\n"
              "assert 'skimage' in sys.modules, 'no case was re-meshed'\n"
              "sys.exit(code)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout[:done.stdout.rindex("}") + 1])
    assert summary["scanrig"]["n"] == 2 and summary["scanrig"]["failed"] == 0


def test_score_flags_a_left_right_swap(fixed_scans):
    s = fixed_scans[0]
    case = Case("x", s["vertices"], s["faces"], str(s["units"]), s["joints"].astype(float), s["up"], s["facing"],
                float(s["height_m"]), 0.0)
    rig = type("Rig", (), {"joints": case.joints, "up": case.up, "facing": case.facing, "timings": {},
                           "up_from": "networks"})
    perfect = score(case, rig)
    assert perfect["pck"] == 1 and perfect["cd_j2j"] == 0 and not perfect["lr_swap"]
    rig.joints = case.joints[list(MIRROR)]
    swapped = score(case, rig)
    assert swapped["lr_swap"] and swapped["pck"] < 0.5 and swapped["precision"] == 1


def test_a_report_section_is_replaced_in_place_or_appended():
    from scanrig.report import section, with_section

    text = "# results\n\ntables\n\n## Robustness\n\nold\n\n## After\n\nmore\n"
    assert with_section(text, "## Robustness", "new") == "# results\n\ntables\n\n## Robustness\n\nnew\n\n## After\n\nmore\n"
    assert section(text, "## After") == "## After\n\nmore\n" and section(text, "## None") == ""
    assert with_section("# results\n", "## Robustness", "new") == "# results\n\n## Robustness\n\nnew\n"
