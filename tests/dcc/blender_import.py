"""Run inside Blender's Python (the `dcc` extra's bpy): import a USD file as a user would and record what Blender
shows at every frame: ``python blender_import.py IN.usd OUT.npz``.

OUT.npz holds, for every imported mesh or point-cloud object NAME, ``NAME.frames`` (F,), ``NAME.world``
(F, n, 3): its evaluated points in Blender's world space at each frame, and ``NAME.trackingError`` (F, n) where
the object carries that attribute; plus ``fps`` and the scene's frame range.
"""
import sys

import bpy
import numpy as np


def _points(obj, depsgraph):
    ev = obj.evaluated_get(depsgraph)
    data = ev.data
    items = data.vertices if obj.type == "MESH" else data.points
    co = np.zeros(len(items) * 3, np.float32)
    items.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    m = np.array(ev.matrix_world)
    world = co @ m[:3, :3].T + m[:3, 3]
    err = None
    if "trackingError" in data.attributes:
        a = data.attributes["trackingError"]
        err = np.zeros(len(a.data), np.float32)
        a.data.foreach_get("value", err)
    return world, err


def main(path, out):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.usd_import(filepath=path)
    scene = bpy.context.scene
    frames = list(range(scene.frame_start, scene.frame_end + 1))
    objs = [o for o in bpy.data.objects if o.type in ("MESH", "POINTCLOUD")]
    rec = {o.name: ([], []) for o in objs}
    for f in frames:
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        for o in objs:
            w, e = _points(o, dg)
            rec[o.name][0].append(w)
            rec[o.name][1].append(e)
    arrays = {"fps": np.array(scene.render.fps), "range": np.array([scene.frame_start, scene.frame_end])}
    for name, (ws, es) in rec.items():
        arrays[f"{name}.frames"] = np.array(frames)
        arrays[f"{name}.world"] = np.stack(ws)
        if all(e is not None for e in es):
            arrays[f"{name}.trackingError"] = np.stack(es)
    np.savez(out, **arrays)


if __name__ == "__main__":
    main(sys.argv[-2], sys.argv[-1])
