"""Render a frame's OpenVDB level set with Blender's Cycles, headless, to a PNG.

    python pipelines/examples/render_blender.py surface.vdb out.png [--samples 32] [--size 800 600]
                                                [--report report.json]

runs ``blender -b --python-exit-code 1 -P pipelines/examples/render_blender.py -- surface.vdb out.png ...``
(Blender 3.4, the Debian package ``blender``, is enough). Inside Blender the script

1. imports the VDB as a Volume object (its ``surface`` grid, a level set);
2. meshes the grid with the Volume to Mesh modifier (threshold 0 = the zero level,
   adaptivity 0), which calls OpenVDB's ``volumeToMesh`` like ``pyopenvdb``'s
   ``convertToPolygons`` does;
3. **removes the half-voxel offset** (see below) by moving the Volume object by
   ``-h/2`` on every axis;
4. renders it with Cycles (CPU) under a sun and a sky-ish world, camera framing the
   mesh, and writes the PNG; ``--report`` writes the mesh's vertex count and bounding
   box (before and after the correction) as JSON, which the slow test compares with
   OpenVDB's own ``volumeToMesh``.

Half-voxel convention. OpenVDB (and o3d_fluidsurf, and Houdini) put voxel ``ijk``'s
value at the point ``ijk · h`` of the grid's transform. Blender's volume code places
the values at the *cell centres* ``(ijk + ½) · h``, so every Blender mesh or render of
our VDB is shifted by ``+h/2`` on each axis. The example removes it with an object
offset of ``-h/2`` (``h`` read from the grid's transform) on the Volume object: the
modifier keeps its mesh aligned with the volume in world space (moving the mesh object
does nothing), and the same offset corrects volume rendering of the grid too.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("vdb", help="OpenVDB file with a 'surface' level-set grid (o3d-fluidsurf reconstruct -o)")
    ap.add_argument("png", help="PNG to write")
    ap.add_argument("--grid", default="surface", help="grid name (default: surface)")
    ap.add_argument("--samples", type=int, default=32, help="Cycles samples per pixel")
    ap.add_argument("--size", type=int, nargs=2, default=(800, 600), metavar=("W", "H"), help="image size in pixels")
    ap.add_argument("--report", help="write vertex count and bounding boxes (JSON) here")
    ap.add_argument("--keep-offset", action="store_true", help="do not remove Blender's +h/2 offset")
    ap.add_argument("--blender", default=os.environ.get("BLENDER", "blender"), help="Blender executable")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Outside Blender: start Blender in the background on this script."""
    args = _parse(sys.argv[1:] if argv is None else argv)
    exe = shutil.which(args.blender)
    if exe is None:
        print(f"render_blender: no Blender executable {args.blender!r} on PATH (apt-get install blender)")
        return 2
    cmd = [exe, "-b", "--factory-startup", "--python-exit-code", "1", "-P", os.path.abspath(__file__), "--"]
    cmd += sys.argv[1:] if argv is None else argv
    return subprocess.run(cmd).returncode


def _in_blender(argv: list[str]) -> None:  # pragma: no cover - runs inside Blender
    import bpy
    from mathutils import Vector

    args = _parse(argv)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    path = os.path.abspath(args.vdb)
    bpy.ops.object.volume_import(
        filepath=path, directory=os.path.dirname(path), files=[{"name": os.path.basename(path)}]
    )
    vol = bpy.context.selected_objects[0]
    vol.data.grids.load()
    grid = vol.data.grids.get(args.grid)
    if grid is None:
        raise SystemExit(f"render_blender: {args.vdb} has no grid {args.grid!r}")
    h = abs(grid.matrix_object[0][0])  # the voxel size of the grid's transform

    mesh_data = bpy.data.meshes.new("surface_mesh")
    obj = bpy.data.objects.new("surface_mesh", mesh_data)
    scene.collection.objects.link(obj)
    mod = obj.modifiers.new("volume_to_mesh", "VOLUME_TO_MESH")
    mod.object = vol
    mod.grid_name = args.grid
    mod.resolution_mode = "GRID"
    mod.threshold = 0.0
    mod.adaptivity = 0.0
    mod.use_smooth_shade = True
    vol.hide_render = True
    vol.hide_viewport = True

    def evaluated() -> tuple[int, list[float], list[float]]:
        deps = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(deps)
        m = ev.to_mesh()
        pts = [ev.matrix_world @ v.co for v in m.vertices]
        n = len(pts)
        lo = [min(p[i] for p in pts) for i in range(3)] if n else [0.0] * 3
        hi = [max(p[i] for p in pts) for i in range(3)] if n else [0.0] * 3
        ev.to_mesh_clear()
        return n, lo, hi

    n_raw, lo_raw, hi_raw = evaluated()
    if not args.keep_offset:
        # Blender: values at cell centres → back to ijk·h. The modifier keeps its mesh
        # aligned with the volume object in world space, so the volume object is moved.
        vol.location = (-h / 2, -h / 2, -h / 2)
        bpy.context.view_layer.update()
    n, lo, hi = evaluated()
    if args.report:
        with open(args.report, "w") as fh:
            json.dump(
                {"voxel_size": h, "vertices": n, "bbox_blender": [lo_raw, hi_raw], "bbox_corrected": [lo, hi]}, fh
            )
    if n == 0:
        raise SystemExit("render_blender: the Volume to Mesh modifier produced no vertices")

    # material: a water-like glossy blue
    mat = bpy.data.materials.new("water")
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = next((node for node in nodes if node.type == "BSDF_PRINCIPLED"), None) or nodes.new(
        "ShaderNodeBsdfPrincipled"
    )
    out = next((node for node in nodes if node.type == "OUTPUT_MATERIAL"), None) or nodes.new(
        "ShaderNodeOutputMaterial"
    )
    mat.node_tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    bsdf.inputs["Base Color"].default_value = (0.10, 0.35, 0.75, 1.0)
    bsdf.inputs["Roughness"].default_value = 0.15
    obj.data.materials.append(mat)
    # a floor under the mesh
    centre = Vector([(a + b) / 2 for a, b in zip(lo, hi)])
    extent = max(b - a for a, b in zip(lo, hi))
    bpy.ops.mesh.primitive_plane_add(size=extent * 6, location=(centre.x, centre.y, lo[2] - 1e-3 * extent))
    # light and world
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (math.radians(40), math.radians(10), math.radians(30))
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.8, 0.85, 0.9, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
    scene.world = world
    # camera looking at the centre from above and to the side
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam)
    cam.location = centre + Vector((1.4 * extent, -1.8 * extent, 1.2 * extent))
    cam.rotation_euler = (centre - cam.location).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_denoising = False  # Debian's Blender 3.4 is built without OpenImageDenoise
    scene.render.resolution_x, scene.render.resolution_y = args.size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = os.path.abspath(args.png)
    bpy.ops.render.render(write_still=True)
    print(
        f"render_blender: wrote {args.png} ({n:,} vertices, h = {h:g}, offset {'kept' if args.keep_offset else 'removed'})"
    )


if __name__ == "__main__":
    try:
        import bpy  # noqa: F401

        inside = True
    except ImportError:
        inside = False
    if inside:
        _in_blender(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else [])
    else:
        sys.exit(main())
