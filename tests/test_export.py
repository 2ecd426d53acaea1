"""Skinning weights, the skinned GLB (checked by the Khronos glTF Validator), BVH, and
animation that moves the right vertices."""
from pathlib import Path

import numpy as np
import pytest
import trimesh

import scanrig
from scanrig.animate import accessor_array, animate, load_rig_glb, posed_vertices
from scanrig.bvh import read_bvh
from scanrig.skeleton import JOINT_INDEX, JOINT_NAMES, PARENTS
from scanrig.skin import NEIGHBOURHOOD

ROOT = Path(__file__).resolve().parents[1]
from scanrig.animate import MOTIONS  # noqa: E402  (the bundled clips)
EXAMPLE = ROOT / "examples" / "scan.ply"


@pytest.fixture(scope="module")
def example():
    return scanrig.rig(EXAMPLE)


def test_weight_invariants(example):
    w = example.weights
    assert w.shape == (len(example.scan.vertices), 21)
    assert (w >= 0).all() and np.allclose(w.sum(1), 1, atol=1e-5)
    assert ((w > 0).sum(1) <= 4).all()
    # every vertex's joints lie in one joint's neighbourhood (itself, parent, children,
    # grandparent) ...
    used = w > 0
    fits = np.stack([~(used & ~NEIGHBOURHOOD[j]).any(1) for j in range(21)], axis=1)
    assert fits.any(1).all()
    # ... so no vertex follows two limbs (the pelvis may blend in both thighs a little,
    # the upper chest both clavicles)
    limbs = [[k for k in range(21) if JOINT_NAMES[k].startswith(side) and JOINT_NAMES[k][2:] in part]
             for side in ("l_", "r_") for part in (("knee", "ankle", "toe"), ("shoulder", "elbow", "hand"))]
    on = np.stack([used[:, limb].any(1) for limb in limbs], axis=1)
    assert (on.sum(1) <= 1).all()


def test_the_skin_is_smoothed_over_one_length_whatever_the_meshs_resolution(body):
    """A seam between two joints' weights (at waist height) smoothed on the test body and
    on it subdivided twice (16 times the faces) blends over the same height on both, a
    few centimetres (averaging over the mesh's edges blended over 3.8 cm on the body and
    0.9 cm on its subdivision); the weights still sum to 1."""
    from scanrig.skin import SkinOptions, smoothed

    vertices, faces = np.asarray(body.vertices), np.asarray(body.faces)
    fine_vertices, fine_faces = trimesh.remesh.subdivide(*trimesh.remesh.subdivide(vertices, faces))
    assert np.allclose(fine_vertices[:len(vertices)], vertices)  # subdivision keeps the vertices first
    blends, widths = [], []
    for v, f in ((vertices, faces), (fine_vertices, fine_faces)):
        upper = (v[:, 1] > 1.0).astype(float)
        weights = smoothed(v, f, np.stack([upper, 1 - upper], axis=1), SkinOptions().smoothing_m)
        assert np.allclose(weights.sum(axis=1), 1.0)
        blends.append(weights[:len(vertices), 0])
        widths.append(np.ptp(vertices[(blends[-1] > 0.1) & (blends[-1] < 0.9), 1]))
    assert 0.02 < widths[0] < 0.08 and widths[1] == pytest.approx(widths[0], rel=0.25)
    assert np.percentile(np.abs(blends[0] - blends[1]), 99) < 0.1


def _rest_local(document, node):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(document.nodes[node].rotation).as_matrix()


def test_glb_is_valid_and_skinned(tmp_path, example, validator):
    """DESIGN.md 3b: metres, +Y up, facing +Z, feet on the floor at the origin, no
    scaled or rotated node above the joints, every bone's +Y along its bone."""
    from scanrig.export.glb import upright_matrix
    from scanrig.skeleton import bone_directions

    path = example.save(tmp_path / "scan.rig.glb")
    issues = validator(path)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]
    rig = load_rig_glb(path)
    assert np.allclose(rig.to_upright, np.eye(4))
    matrix = upright_matrix(example)
    assert np.allclose(rig.joints, example.joints @ matrix[:3, :3].T + matrix[:3, 3], atol=1e-5)
    assert np.allclose(rig.joints @ rig.to_input[:3, :3].T + rig.to_input[:3, 3], example.joints, atol=1e-3)  # mm
    j = JOINT_INDEX
    assert rig.joints[j["head"], 1] > rig.joints[j["hips"], 1] > rig.joints[j["l_ankle"], 1]
    assert 1.2 < rig.joints[j["head"], 1] - rig.joints[j["l_ankle"], 1] < 2.0  # metres
    assert rig.joints[j["l_hip"], 0] > rig.joints[j["r_hip"], 0]  # its left on +X: it faces +Z
    vertices = accessor_array(rig.document, rig.document.meshes[0].primitives[0].attributes.POSITION)
    assert abs(vertices[:, 1].min()) < 1e-4  # feet on the floor
    assert np.allclose(rig.rotations[:, :, 1], bone_directions(rig.joints), atol=1e-5)
    assert np.allclose(np.linalg.det(rig.rotations), 1.0, atol=1e-5)
    for node in rig.document.nodes:
        assert node.matrix is None and node.scale is None
    skeleton_root = next(n for n in rig.document.nodes if n.children == [rig.joint_nodes[0]])
    assert skeleton_root.rotation is None and skeleton_root.translation is None


def test_millimetre_and_metre_scans_give_one_glb_and_keep_frame_gives_the_input_frame(tmp_path, example):
    from scanrig.export import ExportOptions

    in_metres = scanrig.rig((example.scan.vertices * example.scan.scale, example.scan.faces), units="m")
    a = load_rig_glb(example.save(tmp_path / "mm.rig.glb"))
    b = load_rig_glb(in_metres.save(tmp_path / "m.rig.glb"))
    assert np.abs(a.joints - b.joints).max() < 0.01
    kept = load_rig_glb(example.save(tmp_path / "kept.rig.glb", ExportOptions(keep_frame=True)))
    assert np.allclose(kept.joints, example.joints, atol=1e-3) and np.allclose(kept.to_input, np.eye(4))
    assert np.allclose(kept.upright_joints(), a.joints, atol=1e-5)
    for node in kept.document.nodes:
        assert node.matrix is None and node.scale is None


def test_the_glb_is_named_after_the_input(tmp_path, example):
    import dataclasses

    import pygltflib

    path = dataclasses.replace(example, source="/scans/alice_0042.ply").save(tmp_path / "out.glb")
    document = pygltflib.GLTF2().load(str(path))
    mesh_node = next(n for n in document.nodes if n.mesh is not None)
    assert mesh_node.name == document.meshes[0].name == "alice_0042"
    assert document.skins[0].name == "alice_0042_skeleton"


def test_point_cloud_glb_is_valid(tmp_path, validator, body):
    points = trimesh.sample.sample_surface(body, 20000, seed=0)[0] * 100.0  # cm, no normals
    rig = scanrig.rig(points, units="cm")
    assert rig.weights.shape == (len(rig.scan.vertices), 21)
    path = rig.save(tmp_path / "cloud.rig.glb")
    assert validator(path)["numErrors"] == 0


def test_bvh_round_trip(tmp_path, example):
    from scanrig.export import ExportOptions

    path = example.save(tmp_path / "scan.rig.bvh")
    motion = read_bvh(path)
    names = [n for n in motion.names if not n.endswith("/end")]
    assert sorted(names) == sorted(JOINT_NAMES) and names[0] == "hips"
    for name, parent in zip(motion.names, motion.parents):  # the hierarchy is ours
        if not name.endswith("/end") and name != "hips":
            assert motion.names[parent] == JOINT_NAMES[PARENTS[JOINT_NAMES.index(name)]]
    # offsets: parent to child lengths are the rig's bone lengths, in centimetres (the
    # example is in millimetres), or metres when asked
    index = {n: i for i, n in enumerate(motion.names)}
    in_metres = read_bvh(example.save(tmp_path / "m.rig.bvh", ExportOptions(bvh_units="m")))
    for k, parent in enumerate(PARENTS):
        if parent >= 0:
            bone = np.linalg.norm(example.joints[k] - example.joints[parent]) * example.scan.scale  # metres
            assert np.isclose(np.linalg.norm(motion.offsets[index[JOINT_NAMES[k]]]), 100 * bone, rtol=1e-4)
            assert np.isclose(np.linalg.norm(in_metres.offsets[index[JOINT_NAMES[k]]]), bone, rtol=1e-4)
    rest = motion.world_positions()[0][[index[n] for n in JOINT_NAMES]]
    assert rest[JOINT_INDEX["head"], 1] > rest[JOINT_INDEX["l_knee"], 1]  # upright, +Y up


def test_animation_moves_the_posed_limbs_only(tmp_path, example, validator):
    rig_path = example.save(tmp_path / "scan.rig.glb")
    out = tmp_path / "walk.glb"
    frames, seconds = animate(rig_path, MOTIONS / "cmu_mb_02_01_walk.bvh", out)
    assert frames > 10 and seconds > 1
    assert validator(out)["numErrors"] == 0
    rig = load_rig_glb(out)
    weights = example.weights
    first, later = posed_vertices(rig, 0), posed_vertices(rig, frames // 2)
    assert np.isfinite(later).all()
    # the body stays in one piece: no vertex leaves the body's reach
    assert np.linalg.norm(later - later.mean(0), axis=1).max() < 1.5
    # feet swing in a walk more than the head moves relative to the hips
    j = JOINT_INDEX
    feet = weights[:, [j["l_ankle"], j["r_ankle"]]].sum(1) > 0.9
    head = weights[:, j["head"]] > 0.9
    hips_shift = (later - first)[weights[:, j["hips"]] > 0.5].mean(0)  # (the pelvis blends)
    foot_move = np.linalg.norm((later - first)[feet] - hips_shift, axis=1).mean()
    head_move = np.linalg.norm((later - first)[head] - hips_shift, axis=1).mean()
    assert foot_move > head_move


def _twist(matrices):
    """Degrees about +Y of each (.., 3, 3) rotation (the twist of a swing-twist split)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(matrices.reshape(-1, 3, 3)).as_quat()
    return np.degrees(2 * np.arctan2(q[:, 1], q[:, 3]))


def _wrapped(degrees):
    return (np.asarray(degrees) + 180) % 360 - 180


@pytest.mark.parametrize("clip", ["cmu_mb_02_01_walk", "mh_pose_fight01"])
def test_the_torso_turns_with_the_clip_and_never_flips(tmp_path, example, clip):
    """The chest follows the clip's shoulder line about the spine, the neck and head the
    clip's own turn relative to its chest, frame after frame (the walk's clip puts its
    shoulders at its chest, which once left the chest's turn to chance: up to 180 deg)."""
    from scanrig.animate import retarget, upright_clip

    rig = load_rig_glb(example.save(tmp_path / "scan.rig.glb"))
    turns, positions, clip_rest = upright_clip(MOTIONS / f"{clip}.bvh")
    rest = rig.upright_joints()
    world = retarget(rest, positions, turns, clip_rest)
    posed = np.zeros_like(positions)
    for k, parent in enumerate(PARENTS):
        posed[:, k] = positions[:, 0] if parent < 0 else \
            posed[:, parent] + np.einsum("fij,j->fi", world[:, parent], rest[k] - rest[parent])
    j = JOINT_INDEX

    def line_turn(x):  # the shoulder line's turn from the hip line, about +Y
        shoulders, hips = x[:, j["l_shoulder"]] - x[:, j["r_shoulder"]], x[:, j["l_hip"]] - x[:, j["r_hip"]]
        return np.degrees(np.arctan2(shoulders[:, 2], shoulders[:, 0]) - np.arctan2(hips[:, 2], hips[:, 0]))

    assert np.abs(_wrapped(line_turn(posed) - line_turn(positions))).max() < 5
    for name in ("neck", "head"):
        ours = _twist(np.swapaxes(world[:, j["chest"]], -1, -2) @ world[:, j[name]])
        theirs = _twist(np.swapaxes(turns[:, j["chest"]], -1, -2) @ turns[:, j[name]])
        assert np.abs(_wrapped(ours - theirs)).max() < 5
    for name in ("chest", "neck", "head"):
        turn = _twist(np.swapaxes(world[:, 0], -1, -2) @ world[:, j[name]])
        assert np.abs(_wrapped(np.diff(turn))).max(initial=0) < 10  # no flip from one frame to the next


def test_a_clip_at_its_rest_pose_leaves_the_rigs_torso_as_it_was(tmp_path, example):
    """The torso turns as the clip's turns from its rest: a rig whose spine joint sits far
    behind its hips (a skeleton convention, or a stoop) is not pitched to point that bone
    where the clip's points."""
    from scanrig.animate import retarget, upright_clip

    rest = load_rig_glb(example.save(tmp_path / "scan.rig.glb")).upright_joints()
    rest[JOINT_INDEX["spine"]] += [0.0, -0.05, -0.1]
    _, _, clip_rest = upright_clip(MOTIONS / "cmu_mb_02_01_walk.bvh")
    world = retarget(rest, clip_rest[None], np.eye(3)[None, None].repeat(len(PARENTS), axis=1), clip_rest)
    for name in ("hips", "spine", "chest", "neck", "head"):
        np.testing.assert_allclose(world[0, JOINT_INDEX[name]], np.eye(3), atol=1e-9)


def test_a_z_up_pose_is_stood_upright(tmp_path, example):
    rig_path = example.save(tmp_path / "scan.rig.glb")
    out = tmp_path / "fight.glb"
    assert animate(rig_path, MOTIONS / "mh_pose_fight01.bvh", out)[0] == 1
    posed = posed_vertices(load_rig_glb(out), 0)
    rest = example.frame.to_canonical(example.scan.vertices)
    # still standing: about as tall as at rest (metres, +Y up), not lying on its side
    assert np.ptp(posed[:, 1]) > 0.8 * np.ptp(rest[:, 1])


def test_animate_command_refuses_a_non_rig(tmp_path, capsys):
    from scanrig.cli import main

    plain = tmp_path / "box.glb"
    trimesh.creation.box().export(plain)
    assert main(["animate", str(plain), str(MOTIONS / "cmu_mb_02_01_walk.bvh"), "-o", str(tmp_path / "o.glb")]) == 2
    assert "not a skinned glTF" in capsys.readouterr().err
    assert not (tmp_path / "o.glb").exists()


@pytest.mark.parametrize("content", [b"not a motion\n", (MOTIONS / "cmu_mb_02_01_walk.bvh").read_bytes()[:2000]])
def test_animate_command_names_a_bad_clip(tmp_path, example, capsys, content):
    """A file that is no BVH, or a BVH cut short: one line naming the clip, not the rig."""
    from scanrig.cli import main

    rig, clip = example.save(tmp_path / "scan.rig.glb"), tmp_path / "clip.bvh"
    clip.write_bytes(content)
    assert main(["animate", str(rig), str(clip), "-o", str(tmp_path / "o.glb")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"scanrig: error: {clip}: ") and err.count("\n") == 1 and str(rig) not in err
    assert not (tmp_path / "o.glb").exists()


def test_glb_keeps_texture_and_colours(tmp_path, body, validator):
    from PIL import Image

    import pygltflib

    v = np.asarray(body.vertices)
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0)
    image = Image.fromarray((np.random.default_rng(0).uniform(0, 255, (32, 32, 3))).astype(np.uint8))
    textured = trimesh.Trimesh(v, body.faces, visual=trimesh.visual.TextureVisuals(uv=uv, image=image),
                               process=False)
    coloured = trimesh.Trimesh(v, body.faces, vertex_colors=np.tile([200, 120, 90, 255], (len(v), 1)),
                               process=False)
    for name, mesh, attribute in (("textured", textured, "TEXCOORD_0"), ("coloured", coloured, "COLOR_0")):
        rig = scanrig.rig(mesh)
        assert rig.original_weights.shape == (len(v), 21)
        path = rig.save(tmp_path / f"{name}.rig.glb")
        issues = validator(path)
        assert issues["numErrors"] == 0, issues["messages"][:5]
        document = pygltflib.GLTF2().load(str(path))
        assert getattr(document.meshes[0].primitives[0].attributes, attribute) is not None
        if name == "textured":
            assert document.images and document.materials[0].pbrMetallicRoughness.baseColorTexture is not None


def test_a_textured_mesh_cut_at_its_uv_seams_keeps_its_seams_closed_when_animated(tmp_path, body):
    """A textured mesh repeats its vertices along its UV seams; the GLB keeps that mesh,
    and each copy of a vertex gets the weights of the cleaned scan's one vertex there, so
    no seam opens in a walk (skinned on the cut mesh, copies differed by up to 0.49 in
    weight and a walk opened seams up to 81 cm wide on a Rocketbox avatar)."""
    from PIL import Image

    v, f = np.asarray(body.vertices), np.asarray(body.faces)
    centre = v[f].mean(axis=1)
    chart = (centre[:, 0] > 0) * 4 + np.digitize(centre[:, 1], np.quantile(centre[:, 1], [0.25, 0.5, 0.75]))
    copies, index = np.unique((f * 8 + chart[:, None]).ravel(), return_inverse=True)
    vertices, faces = v[copies // 8], index.reshape(-1, 3)
    uv = np.column_stack([(copies % 8) / 8.0, vertices[:, 1] / vertices[:, 1].max()])
    cut = trimesh.Trimesh(vertices, faces, process=False,
                          visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (8, 8))))
    rig = scanrig.rig(cut)
    order = np.argsort(copies // 8, kind="stable")
    same = (copies // 8)[order][1:] == (copies // 8)[order][:-1]
    assert same.sum() > 300  # the seams' copies
    first, second = order[:-1][same], order[1:][same]
    assert np.array_equal(rig.original_weights[first], rig.original_weights[second])
    path = rig.save(tmp_path / "cut.rig.glb")
    animate(path, MOTIONS / "cmu_mb_02_01_walk.bvh", tmp_path / "walk.glb")
    walk = load_rig_glb(tmp_path / "walk.glb")
    for frame in (10, 40):
        posed = posed_vertices(walk, frame)
        assert np.abs(posed[first] - posed[second]).max() < 1e-5


def test_a_textured_scan_on_its_floor_gives_a_glb_of_the_body_alone(tmp_path, body, validator):
    """A photogrammetry mesh holds the floor the body stands on in one textured mesh: the
    GLB keeps the mesh as given for its look, less the floor the cleaning dropped (kept,
    the floor was skinned to the body and flew 3.6 m about in a walk), and the floor
    still gives the up."""
    from PIL import Image

    import pygltflib

    floor = trimesh.creation.box(extents=[1.2, 0.02, 1.2]).subdivide().subdivide()
    floor.apply_translation([0.0, body.vertices[:, 1].min() - 0.01, 0.0])
    both = trimesh.util.concatenate([body, floor])
    uv = (both.vertices[:, :2] - both.vertices[:, :2].min(0)) / np.ptp(both.vertices[:, :2], axis=0)
    scan = trimesh.Trimesh(both.vertices, both.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.new("RGB", (8, 8))))
    scan.export(tmp_path / "scan.obj")
    rig = scanrig.rig(tmp_path / "scan.obj")
    assert rig.up_from == "floor"
    assert len(rig.scan.original.vertices) == len(body.vertices) == len(rig.original_weights)
    assert len(rig.scan.original.faces) == len(body.faces)
    path = rig.save(tmp_path / "scan.rig.glb")
    assert validator(path)["numErrors"] == 0
    document = pygltflib.GLTF2().load(str(path))
    primitive = document.meshes[0].primitives[0]
    assert document.accessors[primitive.attributes.POSITION].count == len(body.vertices)
    assert primitive.attributes.TEXCOORD_0 is not None
    view = document.bufferViews[document.images[0].bufferView]  # the texture as the OBJ gives it
    given = next(p for p in tmp_path.glob("material*") if p.suffix != ".mtl").read_bytes()
    assert document.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength] == given


def test_a_coloured_point_cloud_keeps_each_points_colour_in_the_glb(tmp_path, body, validator):
    """A photogrammetry or scanner cloud's points carry colours: the GLB's points keep
    each one's own, through the cleaning (repeated points and debris dropped)."""
    import pygltflib

    points = trimesh.sample.sample_surface(body, 20000, seed=0)[0]
    debris = np.random.default_rng(0).normal([1.5, 0.3, 0.0], 0.02, (200, 3))
    points = np.vstack([points, points[:500], debris])  # 500 points twice, and debris

    def colour(p):  # a colour per point, from where it lies
        return np.column_stack([(p[:, :3] * 200.0 % 256).astype(np.uint8), np.full(len(p), 255, np.uint8)])

    trimesh.PointCloud(points, colors=colour(points)).export(tmp_path / "cloud.ply")
    rig = scanrig.rig(tmp_path / "cloud.ply")
    assert len(rig.scan.vertices) <= 20000 and rig.scan.vertices[:, 0].max() < 1.0  # no repeat, no debris
    assert np.array_equal(rig.scan.colours, colour(rig.scan.vertices))
    path = rig.save(tmp_path / "cloud.rig.glb")
    assert validator(path)["numErrors"] == 0
    document = pygltflib.GLTF2().load(str(path))
    written = accessor_array(document, document.meshes[0].primitives[0].attributes.COLOR_0)
    assert np.array_equal(written, rig.scan.colours)


def test_a_textures_own_jpeg_goes_into_the_glb_as_it_is(tmp_path, body, validator):
    """An OBJ's or a GLB's JPEG texture is written into the GLB byte for byte (a photogrammetry
    texture of 8k pixels written as PNG took 35 s more and made the GLB 83 MB, not 8);
    a texture made in memory is written as JPEG where it is opaque and as PNG where not."""
    import io

    from PIL import Image

    import pygltflib

    uv = (body.vertices[:, :2] - body.vertices[:, :2].min(0)) / np.ptp(body.vertices[:, :2], axis=0)
    pixels = np.random.default_rng(0).integers(0, 256, (64, 64, 4)).astype(np.uint8)
    Image.fromarray(pixels[..., :3]).save(tmp_path / "skin.jpg", quality=90)
    textured = trimesh.Trimesh(body.vertices, body.faces, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.open(tmp_path / "skin.jpg")))
    textured.export(tmp_path / "scan.obj")
    given = next(tmp_path.glob("material*.jp*g")).read_bytes()  # the texture the OBJ refers to

    def written(rig, name):
        path = rig.save(tmp_path / name)
        assert validator(path)["numErrors"] == 0
        document = pygltflib.GLTF2().load(str(path))
        view = document.bufferViews[document.images[0].bufferView]
        data = document.binary_blob()[view.byteOffset:view.byteOffset + view.byteLength]
        return data, document.images[0].mimeType

    assert written(scanrig.rig(tmp_path / "scan.obj"), "obj.rig.glb") == (given, "image/jpeg")
    assert written(scanrig.rig(tmp_path / "obj.rig.glb"), "glb.rig.glb") == (given, "image/jpeg")  # a GLB's too
    for mode, mime in (("RGB", "image/jpeg"), ("RGBA", "image/png")):
        image = Image.fromarray(pixels if mode == "RGBA" else pixels[..., :3], mode)
        mesh = trimesh.Trimesh(body.vertices, body.faces, process=False,
                               visual=trimesh.visual.TextureVisuals(uv=uv, image=image))
        data, kind = written(scanrig.rig(mesh), f"{mode}.rig.glb")
        assert kind == mime and Image.open(io.BytesIO(data)).size == (64, 64)


def test_a_scenes_materials_stay_apart_in_the_glb(tmp_path, body, validator):
    """An avatar as a glTF scene of several meshes, each with its material (body,
    clothes, hair cards with an alpha mode): the GLB has a primitive per material over
    the one skinned mesh, each texture as the file gave it and each alpha mode kept
    (packed into one atlas they were encoded again, and hair cards turned opaque)."""
    from PIL import Image

    import pygltflib

    v, f = np.asarray(body.vertices), np.asarray(body.faces)
    height = v[f].mean(axis=1)[:, 1]
    scene = trimesh.Scene()
    for k, (low, high) in enumerate([(-1, 0.9), (0.9, 1.45), (1.45, 9)]):
        part = body.submesh([np.flatnonzero((height >= low) & (height < high))], append=True)
        uv = (part.vertices[:, :2] - part.vertices[:, :2].min(0)) / np.ptp(part.vertices[:, :2], axis=0)
        pixels = np.full((16, 16, 4), [60 * k, 100, 200, 255 if k < 2 else 128], np.uint8)
        material = trimesh.visual.material.PBRMaterial(
            name=f"part{k}", baseColorTexture=Image.fromarray(pixels),
            alphaMode="BLEND" if k == 2 else None, doubleSided=k == 2)
        part.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        scene.add_geometry(part, node_name=f"part{k}")
    scene.export(tmp_path / "avatar.glb")
    rig = scanrig.rig(tmp_path / "avatar.glb")
    path = rig.save(tmp_path / "avatar.rig.glb")
    assert validator(path)["numErrors"] == 0

    def texture(document, material):  # the bytes of a material's base colour image
        image = document.images[document.textures[material.pbrMetallicRoughness.baseColorTexture.index].source]
        view = document.bufferViews[image.bufferView]
        return document.binary_blob()[(view.byteOffset or 0):(view.byteOffset or 0) + view.byteLength]

    source = pygltflib.GLTF2().load(str(tmp_path / "avatar.glb"))
    given = {m.name: texture(source, m) for m in source.materials}
    document = pygltflib.GLTF2().load(str(path))
    primitives = document.meshes[0].primitives
    assert len(primitives) == 3 and len({p.attributes.POSITION for p in primitives}) == 1
    assert sum(document.accessors[p.indices].count for p in primitives) == 3 * len(rig.scan.original.faces)
    names = [document.materials[p.material].name for p in primitives]
    assert sorted(names) == ["part0", "part1", "part2"]
    for primitive in primitives:
        material = document.materials[primitive.material]
        assert texture(document, material) == given[material.name]
        hair = material.name == "part2"
        assert (material.alphaMode == "BLEND") == hair and bool(material.doubleSided) == hair


def test_an_obj_materials_diffuse_colour_is_its_base_colour_without_a_texture():
    """An OBJ material's Kd gives the glTF base colour where it has no texture; with one,
    the texture alone (clients disagree whether Kd tints it: three.js does, Blender not)."""
    import pygltflib
    from PIL import Image

    from scanrig.export.glb import BufferWriter, _material

    document = pygltflib.GLTF2()
    document.textures, document.images, document.samplers = [], [], []
    plain = _material(document, BufferWriter(document), trimesh.visual.material.SimpleMaterial(
        diffuse=[102, 51, 0, 255]), "scan")
    assert np.allclose(plain.pbrMetallicRoughness.baseColorFactor, [0.4, 0.2, 0.0, 1.0])
    textured = _material(document, BufferWriter(document), trimesh.visual.material.SimpleMaterial(
        diffuse=[102, 102, 102, 255], image=Image.new("RGB", (4, 4))), "scan")
    assert textured.pbrMetallicRoughness.baseColorFactor in (None, [1.0, 1.0, 1.0, 1.0])
    assert textured.pbrMetallicRoughness.baseColorTexture is not None and len(document.images) == 1


def test_a_coloured_mesh_with_a_vertex_not_finite_is_rigged_without_its_colours(tmp_path, body, validator):
    """The mesh as given is kept for its look only when every vertex is finite: a NaN
    vertex could be neither skinned nor written (it stopped the skin with scipy's error)."""
    v = np.concatenate([np.asarray(body.vertices), [[np.nan, 0.0, 0.0]]])
    faces = np.concatenate([np.asarray(body.faces), [[len(v) - 1, 0, 1]]])
    mesh = trimesh.Trimesh(v, faces, vertex_colors=np.tile([200, 120, 90, 255], (len(v), 1)), process=False)
    rig = scanrig.rig(mesh)
    assert rig.original_weights is None and np.isfinite(rig.weights).all()
    issues = validator(rig.save(tmp_path / "nan.rig.glb"))
    assert issues["numErrors"] == 0, issues["messages"][:5]


def test_posing_one_bone_moves_only_its_vertices(tmp_path, example):
    from scipy.spatial.transform import Rotation

    from scanrig.animate import _append_animation

    rig = load_rig_glb(example.save(tmp_path / "scan.rig.glb"))
    k = JOINT_INDEX["l_elbow"]
    local = np.array([_rest_local(rig.document, n) for n in rig.joint_nodes])
    local[k] = local[k] @ Rotation.from_euler("x", 45, degrees=True).as_matrix()
    quaternions = Rotation.from_matrix(local).as_quat()[None]
    hips = rig.joints[None, 0]
    _append_animation(rig, "elbow", np.zeros(1), quaternions, hips)
    rest = example.frame.to_canonical(example.scan.vertices)  # upright metres, as posed_vertices
    lowest = rest[:, 1].min()
    posed = posed_vertices(rig, 0)
    moved = np.linalg.norm(posed - (rest - [0.0, lowest, 0.0]), axis=1)
    below = example.weights[:, [k, JOINT_INDEX["l_hand"]]].sum(1)
    assert (moved[below == 0] < 1e-5).all()        # nothing else moves
    assert np.median(moved[below > 0.9]) > 0.05    # the forearm and hand swing (metres)


@pytest.mark.parametrize("standard", ["mixamo", "unreal"])
def test_bone_names_follow_the_standard_asked_and_still_animate(tmp_path, example, validator, standard):
    from scanrig.bvh import JOINT_MAPS
    from scanrig.export import ExportOptions

    export = ExportOptions(bone_names=standard)
    path = example.save(tmp_path / "scan.rig.glb", export)
    rig = load_rig_glb(path)
    names = [rig.document.nodes[n].name for n in rig.joint_nodes]
    assert names == [JOINT_MAPS[standard][n] for n in JOINT_NAMES]
    assert read_bvh(example.save(tmp_path / "scan.rig.bvh", export)).names[0] == JOINT_MAPS[standard]["hips"]
    out = tmp_path / "walk.glb"
    assert animate(path, MOTIONS / "cmu_mb_02_01_walk.bvh", out)[0] > 10
    issues = validator(out)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]


@pytest.mark.parametrize("pose", ["t", "a"])
def test_a_rest_pose_turns_the_arms_and_leaves_the_rest(tmp_path, example, validator, pose):
    from scanrig.export import ExportOptions
    from scanrig.export.glb import REST_ARMS

    scan = load_rig_glb(example.save(tmp_path / "scan.rig.glb"))
    posed = load_rig_glb(example.save(tmp_path / f"{pose}.rig.glb", ExportOptions(rest_pose=pose)))
    issues = validator(tmp_path / f"{pose}.rig.glb")
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"][:5]
    j, x = JOINT_INDEX, posed.joints
    for side, sign in (("l", 1.0), ("r", -1.0)):
        want = REST_ARMS[pose] * [sign, 1.0, 1.0]
        for a, b in (("shoulder", "elbow"), ("elbow", "hand")):
            bone = x[j[f"{side}_{b}"]] - x[j[f"{side}_{a}"]]
            assert np.degrees(np.arccos(np.clip(bone @ want / np.linalg.norm(bone), -1, 1))) < 0.5
    still = [k for k in range(21) if not JOINT_NAMES[k][2:] in ("shoulder", "elbow", "hand")]
    assert np.allclose(x[still], scan.joints[still], atol=1e-6)
    # the mesh follows: a hand's own vertices move with the hand, the legs' stay
    weights = example.original_weights if example.original_weights is not None else example.weights
    position = posed.document.meshes[0].primitives[0].attributes.POSITION
    before, after = accessor_array(scan.document, position), accessor_array(posed.document, position)
    hand = weights[:, j["l_hand"]] > 0.99
    assert np.allclose(np.linalg.norm(after[hand] - x[j["l_hand"]], axis=1),
                       np.linalg.norm(before[hand] - scan.joints[j["l_hand"]], axis=1), atol=1e-4)
    legs = weights[:, [j[n] for n in ("l_knee", "l_ankle", "r_knee", "r_ankle")]].sum(1) > 0.999
    assert np.allclose(after[legs], before[legs], atol=1e-5)


def test_rig_command_writes_the_glb_and_bvh_as_asked(tmp_path, capsys):
    from scanrig.cli import main

    args = ["rig", str(EXAMPLE), "--out", str(tmp_path), "--format", "glb,bvh,json"]
    assert main(args + ["--bone-names", "mixamo", "--rest-pose", "a", "--keep-frame", "--bvh-units", "m"]) == 0
    rig = load_rig_glb(tmp_path / "scan.rig.glb")
    assert rig.document.nodes[rig.joint_nodes[0]].name == "mixamorig:Hips"
    assert not np.allclose(rig.to_upright, np.eye(4))  # the input's own frame
    bvh = read_bvh(tmp_path / "scan.rig.bvh")
    assert bvh.names[0] == "mixamorig:Hips" and 1.0 < np.ptp(bvh.world_positions()[0][:, 1]) < 2.5  # metres
    capsys.readouterr()
    with pytest.raises(SystemExit) as stopped:
        main(args + ["--bone-names", "maya"])
    assert stopped.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--bone-names" in err[0]


def test_a_kept_frame_animates_as_the_upright_glb(tmp_path, example):
    """animate works in the file's own frame: the same clip on the GLB in the input's
    frame and units moves the body exactly as on the upright one."""
    from scanrig.export import ExportOptions

    upright = example.save(tmp_path / "a.rig.glb")
    kept = example.save(tmp_path / "b.rig.glb", ExportOptions(keep_frame=True))
    clip = MOTIONS / "cmu_mb_02_01_walk.bvh"
    frames = animate(upright, clip, tmp_path / "a.glb")[0]
    animate(kept, clip, tmp_path / "b.glb")
    a, b = load_rig_glb(tmp_path / "a.glb"), load_rig_glb(tmp_path / "b.glb")
    for frame in (0, frames // 2):
        assert np.abs(posed_vertices(a, frame) - posed_vertices(b, frame)).max() < 1e-4
