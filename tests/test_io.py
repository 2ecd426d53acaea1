import json
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from scanrig.io import ScanError, atomic_write, load_scan, referenced_files, write_points_ply
from scanrig.limits import ScanLimits
from scanrig.units import detect_units

DATA = Path(__file__).parent / "data"


# ---------------------------------------------------------------- formats

@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off", ".glb"])
def test_every_mesh_format_loads(tmp_path, body, suffix):
    path = tmp_path / f"scan{suffix}"
    body.export(path)
    scan = load_scan(path)
    assert scan.faces is not None and len(scan.faces) == len(body.faces)
    assert scan.units == "m"
    assert np.allclose(np.ptp(scan.vertices, axis=0), body.extents, atol=1e-5)


@pytest.mark.parametrize("suffix", [".gltf", ".3mf"])
def test_scenes_are_flattened_with_node_transforms(tmp_path, body, suffix):
    scene = trimesh.Scene()
    moved = np.eye(4)
    moved[:3, 3] = [10.0, 0, 0]
    scene.add_geometry(body, transform=moved)
    path = tmp_path / f"scene{suffix}"
    scene.export(path)
    scan = load_scan(path)
    assert np.allclose(scan.vertices.min(axis=0), body.bounds[0] + [10, 0, 0], atol=1e-4)


def test_fbx_and_collada_load_with_their_node_transforms(tmp_path):
    """An .fbx and a .dae that Blender wrote (tests/data: an icosphere of 0.5 m
    radius, its object scaled 2x and moved 10 m along x) load welded, the transform
    applied, in the units each file holds (Blender writes FBX in centimetres)."""
    for suffix, units, scale in ((".fbx", "cm", 100.0), (".dae", "m", 1.0)):
        scan = load_scan(DATA / f"sphere_moved{suffix}")
        assert scan.units == units and len(scan.faces) == 320 and len(scan.vertices) == 162
        centre = scan.vertices.mean(axis=0)
        assert np.allclose(centre, [10.0 * scale, 0, 0], atol=1e-3 * scale)
        assert np.allclose(np.linalg.norm(scan.vertices - centre, axis=1), scale, atol=1e-3 * scale)
    (tmp_path / "bad.fbx").write_bytes(b"Kaydara FBX Binary  \0garbage")
    with pytest.raises(ScanError, match=r"^not a readable FBX mesh \("):
        load_scan(tmp_path / "bad.fbx")


def test_fbx_and_collada_keep_their_uvs_and_textures():
    """An .fbx and a .dae that Blender wrote of a UV-unwrapped icosphere whose material
    has an image texture beside the file (tests/data/skin.png): the mesh as given
    keeps its UVs (the OBJ Blender wrote of it has the same, vertex by vertex) and the
    texture as the file is, which the rigged GLB then carries; and one the FBX embeds."""
    from scanrig.export.glb import _texture_image

    blender_uv = cKDTree(np.asarray(trimesh.load(DATA / "sphere_textured.obj", process=False).visual.uv))
    for suffix in (".fbx", ".dae"):
        scan = load_scan(DATA / f"sphere_textured{suffix}")
        look = scan.original
        assert look is not None and look.visual.kind == "texture" and look.visual.material.name == "skin_material"
        uv = np.asarray(look.visual.uv)
        assert len(uv) == len(look.vertices) > len(scan.vertices) and uv.min() >= 0 and uv.max() <= 1
        assert np.ptp(uv, axis=0).min() > 0.5
        assert blender_uv.query(uv)[0].max() < 1e-5 and cKDTree(uv).query(blender_uv.data)[0].max() < 1e-5
        assert _texture_image(look.visual.material) == ((DATA / "skin.png").read_bytes(), "image/png")
        assert cKDTree(scan.vertices).query(look.vertices)[0].max() < 1e-6 * np.ptp(scan.vertices)
    # Blender's FBX with its texture embedded (embed_textures, as Mixamo's are), read alone
    # and lacking nothing
    scan = load_scan(DATA / "sphere_embedded.fbx")
    assert scan.missing_files == ()
    embedded = scan.original.visual.material.baseColorTexture
    assert embedded is not None and embedded.format == "PNG" and embedded.size == (8, 8)
    assert embedded.convert("RGB").getpixel((3, 3)) == (51, 153, 230)


def _usd_mesh(stage, path, vertices, sides, corners, purpose=None):
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, np.float32)))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.asarray(sides, np.int32)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.asarray(corners, np.int32)))
    if purpose:
        mesh.GetPurposeAttr().Set(purpose)


def test_usd_stages_load_their_meshes_placed(tmp_path, body):
    """A .usdz as Apple's tools package one (a centimetre stage, the body under a moved
    and scaled transform, a guide mesh beside it left out) loads as the body; a
    quad and a pentagon are cut into fans of triangles."""
    from pxr import Gf, Usd, UsdGeom, UsdUtils

    from scanrig.io import _read_usd

    stage = Usd.Stage.CreateNew(str(tmp_path / "body.usdc"))
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    root = UsdGeom.Xform.Define(stage, "/scan")
    root.AddTranslateOp().Set(Gf.Vec3d(5.0, 0.0, 0.0))
    root.AddScaleOp().Set(Gf.Vec3f(100.0, 100.0, 100.0))
    _usd_mesh(stage, "/scan/body", body.vertices, np.full(len(body.faces), 3), body.faces.ravel())
    _usd_mesh(stage, "/scan/guide", body.vertices + 3.0, np.full(len(body.faces), 3), body.faces.ravel(), "guide")
    stage.GetRootLayer().Save()
    assert UsdUtils.CreateNewUsdzPackage(str(tmp_path / "body.usdc"), str(tmp_path / "body.usdz"))
    scan = load_scan(tmp_path / "body.usdz")
    assert scan.units == "cm" and len(scan.faces) == len(body.faces)
    assert np.allclose(scan.vertices.min(axis=0), body.vertices.min(axis=0) * 100 + [5, 0, 0], atol=1e-3)
    stage = Usd.Stage.CreateNew(str(tmp_path / "polygons.usda"))
    _usd_mesh(stage, "/polygons", np.random.default_rng(0).random((9, 3)), [4, 5], [0, 1, 2, 3, 4, 5, 6, 7, 8])
    stage.GetRootLayer().Save()
    assert _read_usd(tmp_path / "polygons.usda").faces.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7],
                                                                    [4, 7, 8]]


def test_usd_without_usd_core_says_what_to_install(tmp_path, monkeypatch):
    import sys

    (tmp_path / "scan.usdz").write_bytes(b"PK\x03\x04 a package")
    monkeypatch.setitem(sys.modules, "pxr", None)  # as if usd-core were not installed
    with pytest.raises(ScanError, match=r"^reading \.usdz needs usd-core: pip install 'scanrig\[usd\]'$"):
        load_scan(tmp_path / "scan.usdz")


def test_point_cloud_formats(tmp_path, body):
    points = body.sample(3000, seed=1) if hasattr(body, "sample") else body.vertices
    points = np.asarray(points)
    normals = np.tile([0.0, 0.0, 2.0], (len(points), 1))
    np.save(tmp_path / "p.npy", np.hstack([points, normals]))
    np.savetxt(tmp_path / "p.xyz", points)
    trimesh.PointCloud(points).export(tmp_path / "p.ply")
    with_normals = load_scan(tmp_path / "p.npy")
    assert with_normals.is_point_cloud and np.allclose(with_normals.normals, [0, 0, 1])
    for name in ("p.xyz", "p.ply"):
        scan = load_scan(tmp_path / name)
        assert scan.is_point_cloud and len(scan.vertices) == len(np.unique(points, axis=0))


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_scanner_point_clouds(tmp_path, body, encoding):
    """PCL's .pcd in its three encodings, with normals or without and with the NaN
    points of a depth camera's organised cloud, LiDAR's .las and .laz (georeferenced:
    a 500 km offset at 0.1 mm steps) and an .e57 of two stations load as the points
    they hold."""
    import laspy
    import pye57
    import pypcd4

    points, faces = trimesh.sample.sample_surface(body, 3000, seed=1)
    normals = body.face_normals[faces]
    fields = ("x", "y", "z", "normal_x", "normal_y", "normal_z")
    pypcd4.PointCloud.from_points(np.hstack([points, normals]).astype(np.float32), fields,
                                  (np.float32,) * 6).save(tmp_path / "n.pcd", encoding=pypcd4.Encoding(encoding))
    scan = load_scan(tmp_path / "n.pcd")
    assert scan.is_point_cloud and cKDTree(points).query(scan.vertices)[0].max() < 1e-6
    assert np.allclose(np.abs(np.einsum("ij,ij->i", scan.normals, normals[cKDTree(points).query(scan.vertices)[1]])),
                       1, atol=1e-4)
    organised = np.vstack([points, np.full((500, 3), np.nan)]).astype(np.float32)
    pypcd4.PointCloud.from_xyz_points(organised).save(tmp_path / "o.pcd", encoding=pypcd4.Encoding(encoding))
    scan = load_scan(tmp_path / "o.pcd")
    assert scan.normals is None and np.isfinite(scan.vertices).all()
    assert cKDTree(points).query(scan.vertices)[0].max() < 1e-6
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = [1e-4] * 3, [5e5, 4e6, 0.0]
    for suffix in (".las", ".laz"):
        las = laspy.LasData(header)
        las.x, las.y, las.z = (points + header.offsets).T
        las.write(tmp_path / f"p{suffix}")
        scan = load_scan(tmp_path / f"p{suffix}")
        assert scan.units == "m" and cKDTree(points + header.offsets).query(scan.vertices)[0].max() < 1e-4
    # E57: two stations, the second placed by its pose (a half turn about z and a shift)
    e57 = pye57.E57(str(tmp_path / "p.e57"), mode="w")
    half = len(points) // 2
    e57.write_scan_raw(dict(zip(("cartesianX", "cartesianY", "cartesianZ"), points[:half].T)))
    station = (points[half:] - [1.0, 0.0, 0.0]) * [-1, -1, 1]
    e57.write_scan_raw(dict(zip(("cartesianX", "cartesianY", "cartesianZ"), station.T)),
                       rotation=np.array([0.0, 0.0, 0.0, 1.0]), translation=np.array([1.0, 0.0, 0.0]))
    e57.close()
    scan = load_scan(tmp_path / "p.e57")
    assert len(scan.vertices) == len(points) and cKDTree(points).query(scan.vertices)[0].max() < 1e-6
    (tmp_path / "bad.pcd").write_text("VERSION 0.7\nFIELDS x y z\nDATA ascii\n")
    with pytest.raises(ScanError, match=r"^not a readable PCD point cloud \("):
        load_scan(tmp_path / "bad.pcd")


def test_scanner_point_clouds_keep_their_colours(tmp_path, body):
    """A .pcd's packed rgb, a LAS's 16-bit and an E57's 8-bit red, green and blue come
    through as each point's RGBA (what the GLB's points carry); none where a file has none."""
    import laspy
    import pye57
    import pypcd4

    points = trimesh.sample.sample_surface(body, 3000, seed=1)[0]
    rgb = np.random.default_rng(0).integers(0, 256, (len(points), 3)).astype(np.uint8)
    code = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    pypcd4.PointCloud.from_points([*points.astype(np.float32).T, code.view(np.float32)], ("x", "y", "z", "rgb"),
                                  (np.float32,) * 4).save(tmp_path / "c.pcd")
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [1e-5] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.red, las.green, las.blue = (rgb.astype(np.uint16) * 257).T
    las.write(tmp_path / "c.las")
    e57 = pye57.E57(str(tmp_path / "c.e57"), mode="w")
    e57.write_scan_raw({"cartesianX": points[:, 0], "cartesianY": points[:, 1], "cartesianZ": points[:, 2],
                        "colorRed": rgb[:, 0], "colorGreen": rgb[:, 1], "colorBlue": rgb[:, 2]})
    e57.close()
    for name in ("c.pcd", "c.las", "c.e57"):
        scan = load_scan(tmp_path / name)
        nearest = cKDTree(points).query(scan.vertices)[1]
        assert scan.colours is not None and np.array_equal(scan.colours[:, :3], rgb[nearest]), name
        assert (scan.colours[:, 3] == 255).all()
    header = laspy.LasHeader(point_format=1, version="1.2")
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.write(tmp_path / "plain.las")
    assert load_scan(tmp_path / "plain.las").colours is None


def test_a_zip_of_one_scan_loads_with_the_files_beside_it(tmp_path, body):
    """A .zip as Sketchfab or a photogrammetry service gives it (a folder with the
    scan, its .mtl, its texture and a licence.txt) loads its one scan, textured; a zip
    of no scan, of two, over the size limit unpacked, or not a zip is refused by name."""
    import zipfile

    from PIL import Image

    from scanrig.export.glb import _texture_image
    from scanrig.limits import ScanLimits

    uv = (body.vertices[:, :2] - body.vertices[:, :2].min(0)) / np.ptp(body.vertices[:, :2], axis=0)
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (32, 32, 3)).astype(np.uint8)).save(tmp_path / "t.jpg")
    (tmp_path / "model").mkdir()
    trimesh.Trimesh(body.vertices, body.faces, process=False, visual=trimesh.visual.TextureVisuals(
        uv=uv, image=Image.open(tmp_path / "t.jpg"))).export(tmp_path / "model" / "scan.obj")
    (tmp_path / "model" / "licence.txt").write_text("CC-BY 4.0\n")
    files = sorted((tmp_path / "model").iterdir())
    with zipfile.ZipFile(tmp_path / "scan.zip", "w", zipfile.ZIP_DEFLATED) as archive:
        for path in files:
            archive.write(path, f"model/{path.name}")
        archive.writestr("__MACOSX/model/._scan.obj", b"\0\5\26\7")
    scan = load_scan(tmp_path / "scan.zip")
    texture = next(p for p in files if p.suffix in (".jpg", ".jpeg")).read_bytes()
    assert len(scan.faces) == len(body.faces) and scan.original is not None
    assert _texture_image(scan.original.visual.material) == (texture, "image/jpeg")
    with zipfile.ZipFile(tmp_path / "two.zip", "w") as archive:
        archive.write(tmp_path / "model" / "scan.obj", "a.obj")
        archive.write(tmp_path / "model" / "scan.obj", "b/c.obj")
    with zipfile.ZipFile(tmp_path / "none.zip", "w") as archive:
        archive.writestr("readme.md", "nothing here")
    (tmp_path / "bad.zip").write_bytes(b"PK\x03\x04 not really")
    for name, message in (("two.zip", r"^the \.zip holds 2 scans \(a\.obj, b/c\.obj\); zip one$"),
                          ("none.zip", r"^the \.zip holds no scan \("), ("bad.zip", r"^not a readable ZIP archive")):
        with pytest.raises(ScanError, match=message):
            load_scan(tmp_path / name)
    with pytest.raises(ScanError, match="over the limit"):  # what it holds, unpacked, not the zip's own size
        load_scan(tmp_path / "scan.zip", limits=ScanLimits(max_bytes=2 * (tmp_path / "scan.zip").stat().st_size))


def test_ply_point_normals_are_read(tmp_path, body):
    points = np.asarray(body.vertices)
    write_points_ply(tmp_path / "n.ply", points, nx=np.ones(len(points)), ny=np.zeros(len(points)),
                     nz=np.zeros(len(points)))
    scan = load_scan(tmp_path / "n.ply")
    assert scan.is_point_cloud and np.allclose(scan.normals, [1, 0, 0])


@pytest.mark.parametrize("columns", ["xyz", "xyz i", "xyz rgb", "xyz rgb01", "xyz n", "xyz n rgb", "xyz rgb n",
                                     "xyz pts rgb"])
def test_xyz_columns_after_the_position(tmp_path, body, columns):
    """An .xyz file's normals are the first three columns after the position that are
    unit vectors; colours (0-255 or 0-1) and intensities are not normals. Its colours
    are the first three other columns of whole numbers from 0 to 255 (after a .pts
    file's intensity, -2048 to 2047)."""
    points = np.asarray(body.vertices)
    rng = np.random.default_rng(0)
    normals = rng.normal(size=points.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    extra = {"i": rng.random((len(points), 1)), "rgb": rng.integers(0, 256, points.shape),
             "rgb01": rng.random(points.shape), "n": normals, "pts": rng.integers(-2048, 2048, (len(points), 1))}
    table = np.hstack([points] + [extra[c] for c in columns.split()[1:]])
    np.savetxt(tmp_path / "cloud.xyz", table, fmt="%.6f")
    scan = load_scan(tmp_path / "cloud.xyz")
    assert scan.is_point_cloud and len(scan.vertices) == len(np.unique(points.round(6), axis=0))
    assert (scan.normals is not None) == ("n" in columns.split())
    _, row = cKDTree(points).query(scan.vertices)
    if scan.normals is not None:
        assert np.allclose(scan.normals, normals[row], atol=1e-4)
    assert (scan.colours is not None) == ("rgb" in columns.split())
    if scan.colours is not None:
        assert np.array_equal(scan.colours[:, :3], extra["rgb"][row])


@pytest.mark.parametrize("suffix,header,delimiter", [
    (".txt", "", " "), (".txt", "X Y Z Nx Ny Nz\n", " "), (".asc", "# CloudCompare\n", " "),
    (".pts", "{n}\n", " "), (".csv", "x,y,z,nx,ny,nz\n", ","), (".csv", "", ","),
])
def test_text_point_clouds(tmp_path, body, suffix, header, delimiter):
    """The text formats scanners and CloudCompare write: rows of numbers apart by spaces
    or commas, after a line of names or a .pts file's count."""
    points = np.asarray(body.vertices)
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    path = tmp_path / f"cloud{suffix}"
    with open(path, "w") as f:
        f.write(header.format(n=len(points)))
        np.savetxt(f, np.hstack([points, normals]), fmt="%.6f", delimiter=delimiter)
    scan = load_scan(path)
    assert scan.is_point_cloud and len(scan.vertices) == len(np.unique(points.round(6), axis=0))
    assert np.allclose(scan.normals, [0, 0, 1])


@pytest.mark.parametrize("with_normals", [False, True])
def test_an_ascii_ply_point_cloud_loads(tmp_path, body, with_normals):
    """As scanners' and MeshLab's exports write them (trimesh reads an ASCII PLY's
    columns into a dict, a binary one's into a structured array)."""
    points = np.asarray(body.vertices)
    columns = np.hstack([points, np.tile([0.0, 1.0, 0.0], (len(points), 1))]) if with_normals else points
    names = ("x", "y", "z", "nx", "ny", "nz")[:columns.shape[1]]
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(points)}\n"
              + "".join(f"property float {n}\n" for n in names) + "end_header\n")
    path = tmp_path / "ascii.ply"
    with open(path, "w") as f:
        f.write(header)
        np.savetxt(f, columns, fmt="%.6f")
    scan = load_scan(path)
    assert scan.is_point_cloud and len(scan.vertices) == len(np.unique(points.round(6), axis=0))
    assert (scan.normals is not None) == with_normals
    if with_normals:
        assert np.allclose(scan.normals, [0, 1, 0])


def test_in_memory_inputs(body):
    assert len(load_scan(body).faces) == len(body.faces)
    assert len(load_scan((body.vertices, body.faces)).faces) == len(body.faces)
    assert load_scan(np.asarray(body.vertices)).is_point_cloud


# ---------------------------------------------------------------- units

def test_detect_units():
    assert detect_units(1.8) == "m"
    assert detect_units(180.0) == "cm"
    assert detect_units(1800.0) == "mm"
    assert detect_units(0.7) == "m"  # a child, or a body lying curled
    assert detect_units(10.0) is None


@pytest.mark.parametrize("scale,units", [(1.0, "m"), (100.0, "cm"), (1000.0, "mm")])
def test_units_auto_and_given(body, scale, units):
    assert load_scan((body.vertices * scale, body.faces)).units == units
    assert load_scan((body.vertices * scale, body.faces), units=units).units == units


def test_absurd_given_units_are_refused(body):
    with pytest.raises(ScanError, match="did you mean --units mm"):
        load_scan((body.vertices * 1000, body.faces), units="m")


# ---------------------------------------------------------------- rejections

def test_missing_file(tmp_path):
    with pytest.raises(ScanError, match="file not found"):
        load_scan(tmp_path / "nope.obj")


def test_unsupported_suffix(tmp_path):
    path = tmp_path / "scan.docx"
    path.write_bytes(b"hello")
    with pytest.raises(ScanError, match="unsupported file type .docx"):
        load_scan(path)


def test_empty_file(tmp_path):
    (tmp_path / "empty.obj").write_bytes(b"")
    with pytest.raises(ScanError, match="the file is empty"):
        load_scan(tmp_path / "empty.obj")


@pytest.mark.parametrize("name,content", [
    ("bad.ply", b"this is not a ply file at all\x00\x01"),
    ("bad.glb", b"glTF-garbage-garbage-garbage"),
    ("bad.npy", b"\x93NUMPY garbage"),
    ("bad.xyz", b"1 2\n3 4 5 6\nseven\n"),
    ("short.xyz", b"1 2\n3 4\n"),
    ("bad.3mf", b"PK\x03\x04garbage"),
    ("bad.fbx", b"Kaydara FBX Binary  \0garbage"),
    ("bad.dae", b'<?xml version="1.0"?><COLLADA>garbage'),
    ("bad.usdz", b"PK\x03\x04garbage"),
    ("bad.usda", b"#usda 1.0\n(garbage"),
    ("bad.pcd", b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2\n"),
    ("bad.las", b"LASF garbage garbage"),
    ("bad.e57", b"ASTM-E57 garbage garbage"),
])
@pytest.mark.filterwarnings("error")  # the one line of the error, no library's warning
def test_unreadable_files(tmp_path, name, content, capfd):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(ScanError) as info:
        load_scan(tmp_path / name)
    message = str(info.value)
    assert "\n" not in message and not message.endswith("()"), message
    assert not capfd.readouterr().err  # nor a reader's own diagnostics


def test_text_that_is_not_a_mesh(tmp_path):
    (tmp_path / "notes.obj").write_text("hello world\nthis is text\n")
    with pytest.raises(ScanError, match="no (usable geometry|mesh)"):
        load_scan(tmp_path / "notes.obj")


def test_too_few_points():
    with pytest.raises(ScanError, match="only 10 points; "):
        load_scan(np.random.default_rng(0).random((10, 3)))
    # what the cleaning leaves is counted against what was given (here duplicates go)
    with pytest.raises(ScanError, match=r"only 50 points left of 150 once cleaned; "):
        load_scan(np.tile(np.random.default_rng(0).random((50, 3)), (3, 1)))


def test_a_gltf_without_its_buffer_says_so(tmp_path, body):
    body.export(tmp_path / "scan.gltf")
    for buffer in tmp_path.glob("*.bin"):
        buffer.unlink()
    with pytest.raises(ScanError, match=r"not a readable GLTF mesh \(a file it refers to is missing: "):
        load_scan(tmp_path / "scan.gltf")


def _textured(body):
    from PIL import Image

    v = np.asarray(body.vertices)
    uv = 0.25 + 0.5 * (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    image = Image.fromarray((np.random.default_rng(0).uniform(0, 255, (16, 16, 3))).astype(np.uint8))
    return trimesh.Trimesh(v, body.faces, visual=trimesh.visual.TextureVisuals(uv=uv, image=image), process=False)


def _quantized(plain, path):
    """The GLB `plain` as gltfpack and gltf-transform write one (KHR_mesh_quantization):
    positions as int16 standing for -1..1, undone by the node's scale and translation;
    UVs as uint16 standing for 0..1, undone by the texture's KHR_texture_transform."""
    import pygltflib

    document = pygltflib.GLTF2().load(str(plain))
    blob = bytearray(document.binary_blob())
    attributes = document.meshes[0].primitives[0].attributes

    def requantize(index, dtype, low, span):
        accessor = document.accessors[index]
        view = document.bufferViews[accessor.bufferView]
        width = {"VEC2": 2, "VEC3": 3}[accessor.type]
        start = (view.byteOffset or 0) + (accessor.byteOffset or 0)
        values = np.frombuffer(bytes(blob), "<f4", accessor.count * width, start).reshape(-1, width)
        top = np.iinfo(dtype).max
        quantized = np.round((values - low) / span * top).astype(dtype)
        blob.extend(b"\0" * (-len(blob) % 4))
        document.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=quantized.nbytes))
        blob.extend(quantized.tobytes())
        accessor.bufferView, accessor.byteOffset, accessor.normalized = len(document.bufferViews) - 1, 0, True
        accessor.componentType = {np.int16: pygltflib.SHORT, np.uint16: pygltflib.UNSIGNED_SHORT}[dtype]
        accessor.min, accessor.max = quantized.min(0).tolist(), quantized.max(0).tolist()
        return values

    positions = np.asarray(document.accessors[attributes.POSITION].max) + document.accessors[attributes.POSITION].min
    centre = positions / 2
    span = float(np.max(np.asarray(document.accessors[attributes.POSITION].max) - centre))
    requantize(attributes.POSITION, np.int16, centre, span)
    node = next(n for n in document.nodes if n.mesh is not None)
    node.matrix, node.translation, node.scale = None, centre.tolist(), [span] * 3
    uv = np.asarray(document.accessors[attributes.TEXCOORD_0].min, float)
    uv_span = float(np.max(np.asarray(document.accessors[attributes.TEXCOORD_0].max) - uv))
    requantize(attributes.TEXCOORD_0, np.uint16, uv, uv_span)
    texture = document.materials[0].pbrMetallicRoughness.baseColorTexture
    texture.extensions = {"KHR_texture_transform": {"offset": uv.tolist(), "scale": [uv_span, uv_span]}}
    document.extensionsUsed = ["KHR_mesh_quantization", "KHR_texture_transform"]
    document.extensionsRequired = ["KHR_mesh_quantization"]
    document.buffers[0].byteLength = len(blob)
    document.set_binary_blob(bytes(blob))
    document.save(str(path))


def test_quantized_and_compressed_gltf_load_as_the_plain_file(tmp_path, body):
    import pygltflib

    textured = _textured(body)
    textured.export(tmp_path / "plain.glb")
    plain = load_scan(tmp_path / "plain.glb")
    _quantized(tmp_path / "plain.glb", tmp_path / "quantized.glb")
    quantized = load_scan(tmp_path / "quantized.glb")
    assert np.allclose(quantized.vertices, plain.vertices, atol=1e-4)  # 2 m over 65,535 steps
    assert np.allclose(quantized.original.visual.uv, plain.original.visual.uv, atol=1e-4)
    # Draco (decoded by DracoPy) within its default 14 bits
    textured.export(tmp_path / "draco.glb", extension_draco=True)
    assert "KHR_draco_mesh_compression" in pygltflib.GLTF2().load(str(tmp_path / "draco.glb")).extensionsRequired
    draco = load_scan(tmp_path / "draco.glb")
    assert len(draco.faces) == len(plain.faces)
    assert cKDTree(plain.vertices).query(draco.vertices)[0].max() < 1e-3
    # meshopt has no reader here: refused by name
    document = pygltflib.GLTF2().load(str(tmp_path / "plain.glb"))
    document.extensionsUsed = document.extensionsRequired = ["EXT_meshopt_compression"]
    document.save(str(tmp_path / "meshopt.glb"))
    with pytest.raises(ScanError, match=r"meshopt-compressed \(EXT_meshopt_compression\), which scanrig cannot read"):
        load_scan(tmp_path / "meshopt.glb")


def test_collinear_and_planar():
    t = np.linspace(0, 1.7, 500)
    with pytest.raises(ScanError, match="on a line"):
        load_scan(np.column_stack([t, 2 * t, 3 * t]))
    grid = np.random.default_rng(0).random((500, 2)) * 1.7
    with pytest.raises(ScanError, match="in a plane"):
        load_scan(np.column_stack([grid, np.zeros(500)]))


def test_not_human_sized(ball):
    with pytest.raises(ScanError, match="not a human's"):
        load_scan((ball.vertices * 10, ball.faces))  # 10 units across: 10 m, 10 cm or 1 cm


def test_size_limit(tmp_path, body):
    with pytest.raises(ScanError, match="over the limit of 1,000"):
        load_scan(body, limits=ScanLimits(max_faces=1000))
    body.export(tmp_path / "big.ply")
    with pytest.raises(ScanError, match="over the limit of 1,000"):
        load_scan(tmp_path / "big.ply", limits=ScanLimits(max_faces=1000))


@pytest.mark.parametrize("suffix", [".ply", ".npy", ".xyz", ".laz", ".e57"])
def test_point_and_byte_limits(tmp_path, body, suffix):
    """A point cloud over max_points is refused (a PLY's, an .npy's, a LAS's and an
    E57's from their headers), and any file over max_bytes before it is read."""
    points = np.asarray(body.vertices)
    path = tmp_path / f"cloud{suffix}"
    if suffix == ".ply":
        write_points_ply(path, points)
    elif suffix == ".npy":
        np.save(path, points)
    elif suffix == ".laz":
        import laspy

        las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
        las.header.scales = [1e-5] * 3
        las.x, las.y, las.z = points.T
        las.write(path)
    elif suffix == ".e57":
        import pye57

        e57 = pye57.E57(str(path), mode="w")
        e57.write_scan_raw(dict(zip(("cartesianX", "cartesianY", "cartesianZ"), points.T)))
        e57.close()
    else:
        np.savetxt(path, points)
    count = f"{len(points):,} points is over the limit of 1,000"
    with pytest.raises(ScanError, match=count):
        load_scan(path, limits=ScanLimits(max_points=1000))
    with pytest.raises(ScanError, match="over the limit of 1 KB"):
        load_scan(path, limits=ScanLimits(max_bytes=1024))
    assert len(load_scan(path, limits=ScanLimits(max_points=len(points))).vertices) > 1000


def test_faces_pointing_at_missing_vertices(body):
    faces = body.faces.copy()
    faces[0, 0] = len(body.vertices) + 5
    with pytest.raises(ScanError, match="missing vertices"):
        load_scan((body.vertices, faces))


# ---------------------------------------------------------------- cleaning

def test_cleaning_drops_bad_geometry(body):
    v = np.vstack([body.vertices, [[np.nan, 0, 0], [5, 5, 5]]])  # a NaN and an unused vertex
    nan = len(body.vertices)
    f = np.vstack([body.faces,
                   [[nan, 0, 1]],               # touches a NaN vertex
                   [[0, 0, 1]],                 # repeated index
                   body.faces[:10, [1, 2, 0]],  # duplicates (rotated order)
                   [[0, 1, 0]]])
    scan = load_scan((v, f))
    assert len(scan.faces) == len(body.faces)
    assert len(scan.vertices) == len(body.vertices)
    assert np.isfinite(scan.vertices).all()


def test_cleaning_drops_debris_and_floor_keeps_body(body):
    debris = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    debris.apply_translation([1.0, 1.0, 0.8])
    floor = trimesh.creation.box(extents=[2.0, 0.01, 2.0])
    floor.apply_translation([0, -0.05, 0])
    scan = load_scan(trimesh.util.concatenate([body, debris, floor]))
    assert len(scan.faces) == len(body.faces)
    assert np.allclose(np.ptp(scan.vertices, axis=0), body.extents)


def test_cleaning_drops_a_pole_beside_the_body_but_not_a_limb_shaped_piece(body):
    """A scanner's pole (a straight rod, big enough to pass for part of the body) is
    dropped; a piece of the same size that tapers, as a limb cut off would, is kept."""
    def beside(piece):
        piece.apply_translation([0.6, 0.7, 0.0])
        return piece

    pole = beside(trimesh.creation.cylinder(radius=0.04, height=1.2, sections=16))
    assert pole.area > 0.1 * body.area  # not dropped as debris
    scan = load_scan(trimesh.util.concatenate([body, pole]))
    assert len(scan.faces) == len(body.faces)
    assert np.allclose(np.ptp(scan.vertices, axis=0), body.extents)
    limb = beside(trimesh.creation.revolve([[0, 0], [0.07, 0], [0.03, 1.0], [0, 1.0]], sections=16))  # 7 -> 3 cm
    assert limb.area > 0.1 * body.area
    assert len(load_scan(trimesh.util.concatenate([body, limb])).faces) == len(body.faces) + len(limb.faces)


def test_cleaning_keeps_a_hand_cut_off_by_a_hole(body):
    # a 2 cm band of missing faces across the left forearm leaves the hand on its own
    x = body.triangles_center[:, 0]
    band = (x > 0.38) & (x < 0.40)
    faces = body.faces[~band]
    scan = load_scan((body.vertices, faces))
    assert len(scan.faces) == len(faces)
    assert scan.vertices[:, 0].max() > 0.5


def test_cleaning_keeps_a_head_or_forearm_a_bite_cut_loose_but_not_floor_fragments(body):
    """A bite out of the surface can leave a forearm or the lower legs 8 to 10 cm from
    the rest; they are the body's. A floor's fragments as near, even thick ones, and a
    blob of debris are not."""
    y, x = body.triangles_center[:, 1], body.triangles_center[:, 0]
    top = body.vertices[:, 1].max()
    for gone in ((y > 0.25) & (y < 0.33),   # the shins: both lower legs
                 (x > 0.32) & (x < 0.42)):  # the left elbow: the forearm
        faces = body.faces[~gone]
        scan = load_scan((body.vertices, faces))
        assert len(scan.faces) == len(faces)
    low = body.vertices[:, 1].min()
    fragments = []
    for k, extents in enumerate(([0.06, 0.03, 0.25], [0.3, 0.02, 0.2], [0.08, 0.03, 0.12])):
        box = trimesh.creation.box(extents=extents)
        box.apply_translation([0.35 * (k - 1), low - 0.03, 0.25])
        fragments.append(box)
    debris = trimesh.creation.icosphere(subdivisions=1, radius=0.04)
    debris.apply_translation([0.0, top + 0.12, 0.0])
    scan = load_scan(trimesh.util.concatenate([body] + fragments + [debris]))
    assert len(scan.faces) == len(body.faces)


def test_cleaning_keeps_an_avatar_made_of_pieces_and_drops_what_is_inside_or_flat(body):
    # an avatar's face, hair and clothes are separate pieces, each with its own vertex
    # copies along the seams (a hair's breadth apart, so welding does not join them)
    rng = np.random.default_rng(0)
    band = np.digitize(body.triangles_center[:, 1], [0.3, 0.6, 0.9, 1.2, 1.4])
    pieces = []
    for k in np.unique(band):
        piece = trimesh.Trimesh(body.vertices, body.faces[band == k], process=False)
        piece.remove_unreferenced_vertices()
        piece.vertices = piece.vertices + rng.normal(scale=2e-4, size=piece.vertices.shape)
        pieces.append(piece)
    kept_faces = sum(len(p.faces) for p in pieces)
    eye = trimesh.creation.icosphere(subdivisions=2, radius=0.012)  # inside the head
    eye.apply_translation(body.vertices[body.vertices[:, 1].argmax()] - [0, 0.1, 0])
    slab = trimesh.creation.box(extents=[0.8, 0.03, 0.8])            # a thick floor
    slab.apply_translation([0, body.vertices[:, 1].min() - 0.015, 0])
    scan = load_scan(trimesh.util.concatenate(pieces + [eye, slab]))
    assert len(scan.faces) == kept_faces
    assert np.allclose(np.ptp(scan.vertices, axis=0), body.extents, atol=2e-3)


def _turned(mesh, rotation):
    out = mesh.copy()
    out.vertices = out.vertices @ rotation.T
    return out


def test_a_dropped_floor_gives_the_up(body):
    """A slab or a few thick fragments of floor under the feet, dropped by the
    cleaning, give the body's up exactly (to 0.01 deg), in the scan's own rotation; a
    fragment that touches a foot goes with the rest. A body with no floor, or lying on
    one, gets none."""
    from conftest import random_rotation

    foot = body.vertices[:, 1].min()
    slab = trimesh.creation.box(extents=[1.2, 0.02, 1.0])
    slab.apply_translation([0.1, foot - 0.012, 0.0])
    fragments = []
    for k, (x, z, size) in enumerate([(-0.3, 0.2, 0.12), (0.35, -0.1, 0.08), (0.05, 0.45, 0.1)]):
        piece = trimesh.creation.box(extents=[size, 0.025, size * 1.3])  # 2.5 cm thick, as wide as 8 cm
        piece.apply_translation([x, foot - 0.0125 - 0.002 * k, z])
        fragments.append(piece)
    for floor in ([slab], fragments):
        rotation = random_rotation(len(floor))
        scan = load_scan(_turned(trimesh.util.concatenate([body, *floor]), rotation))
        assert len(scan.faces) == len(body.faces)
        assert scan.floor_up is not None
        assert np.degrees(np.arccos(np.clip(scan.floor_up @ rotation[:, 1], -1, 1))) < 0.01
    assert load_scan(body).floor_up is None
    lying = _turned(body, trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])[:3, :3])
    bed = trimesh.creation.box(extents=[1.0, 0.02, 2.2])
    bed.apply_translation([0, lying.vertices[:, 1].min() - 0.011, 0])
    assert load_scan(trimesh.util.concatenate([lying, bed])).floor_up is None


def test_a_dropped_pole_gives_the_up_axis(body):
    """A scanner's pole beside the body, dropped as debris (small) or as a rod (big),
    gives the up axis (sign left to the networks); a bent, tapered piece does not."""
    from conftest import random_rotation

    for radius, height in ((0.02, 0.6), (0.04, 1.2)):
        pole = trimesh.creation.cylinder(radius=radius, height=height, sections=16)
        pole.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        pole.apply_translation([0.7, height / 2 + 0.1, 0.2])
        rotation = random_rotation(int(100 * radius))
        scan = load_scan(_turned(trimesh.util.concatenate([body, pole]), rotation))
        assert len(scan.faces) == len(body.faces) and scan.floor_up is None
        assert abs(scan.pole_axis @ rotation[:, 1]) > np.cos(np.radians(0.01))
    cone = trimesh.creation.cone(radius=0.05, height=0.6, sections=16)
    cone.apply_translation([0.7, 0.3, 0.2])
    assert load_scan(trimesh.util.concatenate([body, cone])).pole_axis is None


def test_a_rod_hanging_from_the_avatars_gear_is_not_a_pole(body):
    """A baton hanging from a holster at the back of the hips, too far from the body to
    touch it (so dropped with the debris) but touching the holster, gives no up: a
    scanner's pole stands apart from every piece of the body."""
    from conftest import random_rotation

    v = body.vertices
    hips = v[(v[:, 1] > 0.95) & (v[:, 1] < 1.0) & (np.abs(v[:, 0]) < 0.1)]
    back = hips[hips[:, 2].argmin()]
    holster = trimesh.creation.box(extents=[0.06, 0.14, 0.08]).subdivide().subdivide().subdivide()
    holster.apply_translation(back + [0, -0.06, -0.04])
    tilt = np.radians(25)
    baton = trimesh.creation.cylinder(radius=0.015, height=0.5, sections=16)
    baton.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2 + tilt, [1, 0, 0]))
    baton.apply_translation(back + [0, -0.13, -0.085] + 0.25 * np.array([0, -np.cos(tilt), -np.sin(tilt)]))
    gap_to_body = cKDTree(body.vertices).query(baton.vertices)[0].min()
    assert cKDTree(holster.vertices).query(baton.vertices)[0].min() < 0.01 < 0.03 < gap_to_body
    for seed in range(3):
        scan = load_scan(_turned(trimesh.util.concatenate([body, holster, baton]), random_rotation(seed)))
        assert len(scan.faces) == len(body.faces) + len(holster.faces)
        assert scan.pole_axis is None


def test_point_cloud_cleaning_drops_debris_and_nan(body):
    points = np.asarray(body.vertices)
    rng = np.random.default_rng(0)
    junk = rng.normal(scale=0.01, size=(20, 3)) + [1.5, 1.5, 1.5]
    scan = load_scan(np.vstack([points, junk, [[np.inf, 0, 0]], points[:50]]))
    assert len(scan.vertices) == len(np.unique(points, axis=0))


# ---------------------------------------------------------------- writing

def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with atomic_write(target, "w") as file:
            file.write("{half")
            raise RuntimeError("crash")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_write(target, "w") as file:
        json.dump({"ok": 1}, file)
    assert json.loads(target.read_text()) == {"ok": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]
    # the permissions a plain open() gives (mkstemp's 0600 would hide outputs from others)
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask


@pytest.mark.parametrize("with_nan", [False, True])  # a repeated NaN takes the lexical sort's way
def test_copies_of_a_point_are_one_position_and_the_rest_are_not(with_nan):
    """same_position groups exact copies only (0.0 and -0.0 alike; a NaN is never a
    copy), numbered by first copy."""
    from scanrig.geometry import same_position

    rng = np.random.default_rng(0)
    points = rng.random((20_000, 3))
    points[:10, 0] = np.nextafter(points[10:20, 0], 2.0)  # next to other points, not copies
    extra = [[0.0, -0.0, 2.0], [-0.0, 0.0, 2.0]] + ([[np.nan, 0, 0], [np.nan, 0, 0]] if with_nan else [])
    points = np.vstack([points, points[rng.integers(0, 20_000, 5_000)], extra])
    index = same_position(points)
    rows = [tuple(np.where(np.isnan(p), -1 - i, p)) for i, p in enumerate(points)]  # each NaN row apart
    firsts = {}
    expected = np.array([firsts.setdefault(r, len(firsts)) for r in rows])
    assert np.array_equal(index, expected)


def test_an_obj_names_its_material_libraries_on_their_own_lines(tmp_path):
    obj = tmp_path / "scan.obj"
    obj.write_bytes(b"# mtllib commented.mtl\nmtllib first.mtl\n\t mtllib  with space.mtl  \r\n"
                    b"v 0 0 0\nusemtl skin\nnotmtllib word.mtl\nmtllib sub\\second.mtl")
    assert referenced_files(obj) == ["first.mtl", "with space.mtl", "sub/second.mtl"]
