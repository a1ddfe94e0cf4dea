"""A self-contained Blender script that rebuilds a flight as a 3D scene, as the report did.

The project does not depend on bpy (it pins numpy < 2 and lives in its own environment). The
script embeds all data as JSON and needs nothing but Blender, or the `bpy` module:

    blender --background --python scene_blender.py -- --save scene.blend [--render frame.png]
    python scene_blender.py --save scene.blend          # with `pip install bpy` in that Python

    python scene_blender.py --render still.png [--camera top] [--engine eevee] [--resolution W H]

It builds: the boundary as a thin frame over a floor, the blocks in the map's colours
(bpy.ops.mesh.primitive_cube_add, as the report), the path in red and the flown trajectory in
orange (tubes sized to the map), the drone (the robot cuboid with four rotor discs) keyframed
along the flight and shown at the goal, the explored tree as thin lines when it was written
(`p2a fly --blender-tree`), the configuration-space blocks as wireframes on request
(`--inflated`), and two cameras that frame the whole map: an oblique one (every corner of the
boundary box in the frame) and an orthographic top one. `--render` renders a still with Workbench
(studio light; `--engine eevee` for EEVEE) at 1280 x 720 by default.
"""

from __future__ import annotations

import json

import numpy as np

from p2a_jax.world.model import World

_TEMPLATE = r'''"""Blender scene written by p2a-jax (`p2a fly --blender`). Run with Blender or the bpy module:

    blender --background --python scene_blender.py -- --save scene.blend [--render frame.png]
    python scene_blender.py --render frame.png [--camera top] [--engine eevee] [--resolution W H]
"""
import itertools
import json
import math
import os
import sys

import bpy

DATA = json.loads(r"""__DATA__""")


def material(name, rgba, alpha_blend=False):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes.get("Principled BSDF")
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = rgba
        bsdf.inputs["Alpha"].default_value = rgba[3]
    mat.diffuse_color = rgba
    if alpha_blend:
        for attr, value in (("surface_render_method", "BLENDED"), ("blend_method", "BLEND")):
            if hasattr(mat, attr):
                setattr(mat, attr, value)
    return mat


def box(name, bounds, mat, wire=False):
    lo, hi = bounds[:3], bounds[3:]
    centre = [(a + b) / 2 for a, b in zip(lo, hi)]
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=centre)
    obj = bpy.context.active_object
    obj.name = name
    obj.scale = [(b - a) / 2 for a, b in zip(lo, hi)]
    obj.data.materials.append(mat)
    if wire:
        mod = obj.modifiers.new("wire", "WIREFRAME")
        mod.thickness = 0.02
    return obj


def polyline(name, polylines, mat, radius):
    curve = bpy.data.curves.new(name, "CURVE")
    curve.dimensions = "3D"
    curve.bevel_depth = radius
    for points in polylines:
        spline = curve.splines.new("POLY")
        spline.points.add(len(points) - 1)
        for p, q in zip(spline.points, points):
            p.co = (q[0], q[1], q[2], 1.0)
    obj = bpy.data.objects.new(name, curve)
    obj.data.materials.append(mat)
    bpy.context.collection.objects.link(obj)
    return obj


def drone(mat_body, mat_rotor):
    hx, hy, hz = DATA["robot_half_extents"]
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=(0, 0, 0))
    body = bpy.context.active_object
    body.name = "drone"
    body.scale = (hx, hy, hz * 0.3)
    body.data.materials.append(mat_body)
    for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, -1), (-1, 1)]):
        bpy.ops.mesh.primitive_cylinder_add(radius=0.05, depth=0.01, location=(sx * hx, sy * hy, hz * 0.35))
        rotor = bpy.context.active_object
        rotor.name = f"rotor{i}"
        rotor.data.materials.append(mat_rotor)
        rotor.parent = body
        rotor.matrix_parent_inverse = body.matrix_world.inverted()
    body.rotation_mode = "QUATERNION"
    return body


def camera(name, location, target):
    cam_data = bpy.data.cameras.new(name)
    cam = bpy.data.objects.new(name, cam_data)
    bpy.context.collection.objects.link(cam)
    cam.location = location
    cam_data.clip_end = 10000.0
    if target is None:
        return cam
    aim = bpy.data.objects.new(name + "_target", None)
    aim.location = target
    bpy.context.collection.objects.link(aim)
    track = cam.constraints.new("TRACK_TO")
    track.target = aim
    track.track_axis = "TRACK_NEGATIVE_Z"
    track.up_axis = "UP_Y"
    return cam


def dot(a, b):
    return sum(x * y for x, y in zip(a, b))


def cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def unit(a):
    n = math.sqrt(dot(a, a))
    return [x / n for x in a]


def polylines_radius(fraction):
    """A curve radius that reads at the whole map's scale: `fraction` of its largest extent."""
    lo, hi = DATA["boundary"][:3], DATA["boundary"][3:]
    return fraction * max(b - a for a, b in zip(lo, hi))


def frame_cameras(scene, aspect):
    """An oblique camera that sees the whole boundary box (the nearest distance at which every
    corner is in the frame) and an orthographic top camera over it, the map's long side across."""
    lo, hi = DATA["boundary"][:3], DATA["boundary"][3:]
    centre = [(a + b) / 2 for a, b in zip(lo, hi)]
    size = [b - a for a, b in zip(lo, hi)]
    radius = 0.5 * math.sqrt(sum(s * s for s in size))
    oblique = camera("camera_oblique", (0, 0, 0), centre)
    data = oblique.data
    data.sensor_fit = "HORIZONTAL"
    tan_x = 0.5 * data.sensor_width / data.lens
    tan_y = tan_x / aspect
    # From the south-west, 45 degrees up: the nearest distance at which every corner of the
    # boundary box is in the frame (in the camera's frame: right r, up u, forward f).
    back = unit([-0.6, -0.8, 1.0])
    f = [-b for b in back]
    r = unit(cross(f, [0.0, 0.0, 1.0]))
    u = cross(r, f)
    distance = 0.0
    for corner in itertools.product(*zip(lo, hi)):
        c = [a - b for a, b in zip(corner, centre)]
        depth = dot(c, f)
        distance = max(distance, abs(dot(c, r)) / tan_x - depth, abs(dot(c, u)) / tan_y - depth)
    distance *= 1.04
    oblique.location = [c + distance * b for c, b in zip(centre, back)]
    top = camera("camera_top", (centre[0], centre[1], hi[2] + radius + 1.0), None)
    top.data.type = "ORTHO"
    top.data.sensor_fit = "HORIZONTAL"
    across, along = (size[0], size[1]) if size[0] >= size[1] else (size[1], size[0])
    top.data.ortho_scale = 1.08 * max(across, along * aspect)
    # Straight down (a camera looks along its -z), the map's long side across the frame.
    top.rotation_euler = (0.0, 0.0, 0.0 if size[0] >= size[1] else math.pi / 2)
    return oblique, top


def lights(scene, engine):
    """Soft light: Workbench's studio lighting (no cast shadows, cavity shading on the edges), or
    a large sun for EEVEE."""
    scene.render.engine = engine
    scene.view_settings.view_transform = "Standard"  # the map's colours as they are
    if engine == "BLENDER_WORKBENCH":
        shading = scene.display.shading
        shading.light = "STUDIO"
        shading.color_type = "MATERIAL"
        for attr, value in (
            ("show_shadows", False),
            ("show_cavity", True),
            ("show_specular_highlight", False),
        ):
            if hasattr(shading, attr):
                setattr(shading, attr, value)
    else:
        sun = bpy.data.lights.new("sun", "SUN")
        sun.energy, sun.angle = 3.0, 0.5
        light = bpy.data.objects.new("sun", sun)
        bpy.context.collection.objects.link(light)
        light.rotation_euler = (0.6, 0.2, 0.8)


def build(options):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    world = bpy.data.worlds.new("background")
    world.color = (0.96, 0.96, 0.96)
    scene.world = world
    lo, hi = DATA["boundary"][:3], DATA["boundary"][3:]
    frame = material("boundary", (0.35, 0.35, 0.35, 1.0))
    box("boundary", DATA["boundary"], frame, wire=True).modifiers["wire"].thickness = (
        polylines_radius(0.002)
    )
    floor = [lo[0], lo[1], lo[2] - 0.01, hi[0], hi[1], lo[2]]
    box("floor", floor, material("floor", (0.85, 0.85, 0.83, 1.0)))
    for i, (bounds, rgb) in enumerate(zip(DATA["blocks"], DATA["colors"])):
        box(f"block{i}", bounds, material(f"block{i}", (*[c / 255 for c in rgb], 1.0)))
    if options["inflated"]:
        grey = material("inflated", (0.3, 0.3, 0.3, 1.0))
        for i, bounds in enumerate(DATA["inflated"]):
            box(f"inflated{i}", bounds, grey, wire=True)
    if DATA["tree"]:
        tree = material("tree", (0.45, 0.55, 0.8, 1.0))
        polyline("tree", DATA["tree"], tree, polylines_radius(0.0006))
    if DATA["path"]:
        path = material("path", (0.9, 0.05, 0.05, 1.0))
        polyline("path", [DATA["path"]], path, polylines_radius(0.005))
    if DATA["flown"]:
        flown = material("flown", (1.0, 0.55, 0.0, 1.0))
        polyline("flown", [DATA["flown"]], flown, polylines_radius(0.004))
        body = drone(material("drone", (0.1, 0.1, 0.1, 1.0)), material("rotor", (0.9, 0.9, 0.9, 1.0)))
        fps = DATA["fps"]
        scene.render.fps = fps
        for frame, (p, q) in enumerate(zip(DATA["flown"], DATA["quat_wxyz"]), start=1):
            body.location = p
            body.rotation_quaternion = q
            body.keyframe_insert("location", frame=frame)
            body.keyframe_insert("rotation_quaternion", frame=frame)
        scene.frame_start, scene.frame_end = 1, len(DATA["flown"])
        scene.frame_set(len(DATA["flown"]))  # the still shows the drone at the goal
    width, height = options["resolution"]
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    oblique, top = frame_cameras(scene, width / height)
    scene.camera = top if options["camera"] == "top" else oblique
    lights(scene, options["engine"])
    return scene


def options_of(argv):
    """The script's options: --save FILE, --render FILE, --camera oblique|top, --engine
    workbench|eevee, --resolution W H, --inflated (the configuration-space blocks as wireframes)."""
    def value(flag, default, count=1):
        if flag not in argv:
            return default
        i = argv.index(flag)
        return argv[i + 1] if count == 1 else argv[i + 1 : i + 1 + count]

    engines = {"workbench": "BLENDER_WORKBENCH", "eevee": "BLENDER_EEVEE_NEXT"}
    engine = engines.get(value("--engine", "workbench"), "BLENDER_WORKBENCH")
    if engine == "BLENDER_EEVEE_NEXT" and "BLENDER_EEVEE_NEXT" not in {
        e.identifier for e in bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items
    }:
        engine = "BLENDER_EEVEE"
    return {
        "save": None if value("--save", None) is None else os.path.abspath(value("--save", None)),
        "render": value("--render", None),
        "camera": value("--camera", "oblique"),
        "engine": engine,
        "resolution": [int(v) for v in value("--resolution", [1280, 720], 2)],
        "inflated": "--inflated" in argv,
    }


def main(argv):
    argv = argv[argv.index("--") + 1:] if "--" in argv else argv[1:]
    options = options_of(argv)
    scene = build(options)
    if options["save"]:
        bpy.ops.wm.save_as_mainfile(filepath=options["save"])
    if options["render"]:
        scene.render.filepath = os.path.abspath(options["render"])  # Blender's own base else
        bpy.ops.render.render(write_still=True)
    print(f"p2a scene: {len(DATA['blocks'])} blocks, {len(DATA['flown'])} keyframes")


main(sys.argv)
'''


def scene_script(
    world: World,
    inflated: World,
    path=None,
    tree_edges=None,
    flown_pos=None,
    flown_quat=None,
    fps: int = 25,
    robot_half_extents=(0.15, 0.15, 0.25),
) -> str:
    """The Python source of a Blender script that builds the scene.

    Args:
      world: the map as flown (blocks drawn solid in their colours).
      inflated: the configuration-space world (blocks drawn as wireframes).
      path: (P, 3) m, the path the flight follows (drawn red: the kept candidate's waypoints),
        or None.
      tree_edges: (E, 2, 3) m, explored tree edges (drawn thin), or None (not drawn).
      flown_pos: (F, 3) m, flown positions at `fps` frames per second, or None.
      flown_quat: (F, 4) scalar-first unit quaternions of the flight, or None for level.
      fps: frames per second of the keyframes.
    """
    flown = [] if flown_pos is None else np.asarray(flown_pos, float).round(4).tolist()
    if flown_quat is None:
        quat = [[1.0, 0.0, 0.0, 0.0]] * len(flown)
    else:
        quat = np.asarray(flown_quat, float).round(5).tolist()
    data = {
        "boundary": np.asarray(world.boundary, float).tolist(),
        "blocks": np.asarray(world.blocks, float).tolist(),
        "colors": np.asarray(world.colors, float).tolist(),
        "inflated": np.asarray(inflated.blocks, float).round(5).tolist(),
        "tree": [] if tree_edges is None else np.asarray(tree_edges, float).round(4).tolist(),
        "path": [] if path is None else np.asarray(path, float).round(5).tolist(),
        "flown": flown,
        "quat_wxyz": quat,
        "fps": int(fps),
        "robot_half_extents": list(map(float, robot_half_extents)),
    }
    return _TEMPLATE.replace("__DATA__", json.dumps(data, separators=(",", ":")))
