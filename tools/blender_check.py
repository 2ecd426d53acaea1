"""What Blender makes of a rigged or animated GLB: run inside Blender, headless.

    blender -b --factory-startup --python-exit-code 1 --python tools/blender_check.py -- IN.glb OUT.json [TIMES]

Imports IN.glb with the glTF importer's defaults (shading smooth: under Debian's numpy
the default shading fails) and writes OUT.json: the armatures and their bones, each
object's scale and rotation, every bone's angle to its limb (to its first child in the
file, or from its parent for an end bone), the scene's frame range and the action's,
and at some of the clip's keys (TIMES of them, evenly spread; default 40: "key" is the
key's index, "frame" Blender's frame) every bone's head and its turn from rest in
armature space, and the share of mesh edges stretched over 2x and 3x. Positions and turns are given in glTF's axes (+Y up), so a
caller compares them with the clip directly. It only reads what Blender evaluated.
"""
import json
import math
import struct
import sys

import bpy
from mathutils import Matrix

TO_GLTF = Matrix(((1, 0, 0), (0, 0, 1), (0, -1, 0)))  # Blender's Z-up axes -> glTF's Y-up


def gltf_json(path):
    with open(path, "rb") as f:
        head = f.read(20)
        length = struct.unpack("<I", head[12:16])[0]
        return json.loads(f.read(length))


def main():
    args = sys.argv[sys.argv.index("--") + 1:]
    path, out = args[0], args[1]
    wanted = int(args[2]) if len(args) > 2 else 40
    document = gltf_json(path)
    skin_nodes = document["skins"][0]["joints"]
    nodes = document["nodes"]
    main_child = {nodes[k]["name"]: nodes[nodes[k]["children"][0]]["name"] for k in skin_nodes if nodes[k].get("children")}
    parent = {nodes[c]["name"]: nodes[k]["name"] for k in skin_nodes for c in nodes[k].get("children", [])}

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=path, import_shading="SMOOTH")
    scene = bpy.context.scene
    armatures = [o for o in scene.objects if o.type == "ARMATURE"]
    meshes = [o for o in scene.objects if o.type == "MESH"]
    result = {"armatures": [o.name for o in armatures], "meshes": [o.name for o in meshes],
              "objects": {o.name: {"scale": list(o.matrix_world.to_scale()),
                                   "rotation_deg": math.degrees(o.matrix_world.to_quaternion().angle),
                                   "translation": list(o.matrix_world.to_translation())} for o in scene.objects},
              "frame_range": [scene.frame_start, scene.frame_end], "fps": scene.render.fps}
    armature, mesh = armatures[0], meshes[0]
    bones = armature.data.bones
    result["bones"] = [b.name for b in bones]
    limb = {}
    for bone in bones:
        if bone.name in main_child:
            along = bones[main_child[bone.name]].head_local - bone.head_local
        else:
            along = bone.head_local - bones[parent[bone.name]].head_local
        limb[bone.name] = math.degrees((bone.tail_local - bone.head_local).angle(along))
    result["bone_limb_deg"] = limb

    action = armature.animation_data.action if armature.animation_data else None
    if action is None:
        return json.dump(result, open(out, "w"))
    result["action"] = action.name
    result["action_range"] = list(action.frame_range)
    keys = sorted({round(k.co[0], 4) for c in action.fcurves for k in c.keyframe_points})
    picks = sorted({round(i * (len(keys) - 1) / max(wanted - 1, 1)) for i in range(min(wanted, len(keys)))})
    rest_world = [mesh.matrix_world @ v.co for v in mesh.data.vertices]
    edges = [tuple(e.vertices) for e in mesh.data.edges]
    rest_length = [(rest_world[a] - rest_world[b]).length for a, b in edges]
    frames = []
    for key in picks:
        frame = keys[key]
        scene.frame_set(int(math.floor(frame)), subframe=frame - math.floor(frame))
        depsgraph = bpy.context.evaluated_depsgraph_get()
        evaluated = mesh.evaluated_get(depsgraph)
        posed = evaluated.to_mesh()
        world = [mesh.matrix_world @ v.co for v in posed.vertices]
        ratio = [(world[a] - world[b]).length / max(r, 1e-12) for (a, b), r in zip(edges, rest_length)]
        evaluated.to_mesh_clear()
        heads, turns = {}, {}
        for pose_bone in armature.pose.bones:
            rest = pose_bone.bone.matrix_local.to_3x3()
            turn = TO_GLTF @ (pose_bone.matrix.to_3x3() @ rest.inverted()) @ TO_GLTF.transposed()
            heads[pose_bone.name] = list(TO_GLTF @ (armature.matrix_world @ pose_bone.head))
            turns[pose_bone.name] = [list(row) for row in turn]
        frames.append({"key": key, "frame": frame, "heads": heads, "turns": turns,
                       "over_2x": sum(r > 2 for r in ratio) / len(ratio), "over_3x": sum(r > 3 for r in ratio) / len(ratio)})
    result["frames"] = frames
    json.dump(result, open(out, "w"))


main()
