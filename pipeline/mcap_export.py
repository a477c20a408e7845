"""The evaluation as an MCAP file that Foxglove shows in its 3D panel.

Topics, all ``foxglove.SceneUpdate`` in JSON encoding with the JSON schema in
the file:

* ``/environment`` (t = 0): obstacles as cubes and spheres, the start and
  goal regions as translucent cubes;
* ``/paths`` (t = i s for test pair i): the recalled path (blue, red where it
  collides), the repaired path (green) and the RRT path (orange) of that pair.

2D environments are drawn in the z = 0 plane.  Timestamps are synthetic
(pair index), so the file is byte-identical between runs.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from . import artifacts as art
from .geometry import Box, Sphere

SCHEMA_NAME = "foxglove.SceneUpdate"


def _obj(props, required=None, title=None):
    out = {"type": "object", "properties": props}
    if required:
        out["required"] = required
    if title:
        out["title"] = title
    return out


_NUM = {"type": "number"}
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM}, ["x", "y", "z"], "foxglove.Vector3")
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}, ["x", "y", "z", "w"], "foxglove.Quaternion")
_POSE = _obj({"position": _VEC3, "orientation": _QUAT}, ["position", "orientation"], "foxglove.Pose")
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}, ["r", "g", "b", "a"], "foxglove.Color")
_TIME = _obj({"sec": {"type": "integer", "minimum": 0},
              "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, ["sec", "nsec"], "time")
_DURATION = _obj({"sec": {"type": "integer"},
                  "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}, ["sec", "nsec"],
                 "duration")
_SHAPE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR}, ["pose", "size", "color"])
_LINE = _obj({
    "type": {"type": "integer", "enum": [0, 1, 2], "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
    "pose": _POSE,
    "thickness": _NUM,
    "scale_invariant": {"type": "boolean"},
    "points": {"type": "array", "items": _VEC3},
    "color": _COLOR,
    "colors": {"type": "array", "items": _COLOR},
    "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}},
}, ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"],
    "foxglove.LinePrimitive")
_ANY_ARRAY = {"type": "array"}
_ENTITY = _obj({
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
    "lifetime": _DURATION, "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array", "items": _obj({"key": {"type": "string"}, "value": {"type": "string"}},
                                                ["key", "value"])},
    "arrows": _ANY_ARRAY, "cubes": {"type": "array", "items": _SHAPE},
    "spheres": {"type": "array", "items": _SHAPE}, "cylinders": _ANY_ARRAY,
    "lines": {"type": "array", "items": _LINE}, "triangles": _ANY_ARRAY, "texts": _ANY_ARRAY,
    "models": _ANY_ARRAY,
}, ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
    "spheres", "cylinders", "lines", "triangles", "texts", "models"], "foxglove.SceneEntity")
SCENE_UPDATE_SCHEMA = {
    "title": SCHEMA_NAME,
    "description": "An update to the entities displayed in a 3D scene (the subset of Foxglove's "
                   "schema this pipeline writes: cubes, spheres and lines)",
    "type": "object",
    "properties": {"deletions": {"type": "array"}, "entities": {"type": "array", "items": _ENTITY}},
    "required": ["deletions", "entities"],
}

IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _v3(p) -> dict:
    p = [float(v) for v in p] + [0.0] * (3 - len(p))
    return {"x": p[0], "y": p[1], "z": p[2]}


def _color(r, g, b, a=1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def _pose(p) -> dict:
    return {"position": _v3(p), "orientation": dict(IDENTITY)}


def _entity(eid: str, t_ns: int, cubes=(), spheres=(), lines=(), metadata=None) -> dict:
    return {"timestamp": {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}, "frame_id": "world", "id": eid,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
            "arrows": [], "cubes": list(cubes), "spheres": list(spheres), "cylinders": [],
            "lines": list(lines), "triangles": [], "texts": [], "models": []}


def _line(points, color, thickness) -> dict:
    return {"type": 0, "pose": _pose([0, 0, 0]), "thickness": thickness, "scale_invariant": False,
            "points": [_v3(p) for p in points], "color": color, "colors": [], "indices": []}


def _box_cube(low, high, color, flat_height) -> dict:
    low, high = np.asarray(low, float), np.asarray(high, float)
    center = (low + high) / 2
    size = list(high - low) + [flat_height] * (3 - len(low))
    return {"pose": _pose(center), "size": _v3(size), "color": color}


def environment_update(env) -> dict:
    extent = float(np.max(np.subtract(env.bounds.high, env.bounds.low)))
    flat = extent * 0.02
    cubes, spheres = [], []
    grey = _color(0.35, 0.35, 0.4, 0.9)
    for o in env.obstacles:
        if isinstance(o, Box):
            cubes.append(_box_cube(o.low, o.high, grey, flat))
        elif isinstance(o, Sphere):
            d = 2 * o.radius
            size = [d] * min(env.dimension, 3) + [flat] * (3 - min(env.dimension, 3))
            spheres.append({"pose": _pose(o.center[:3]), "size": _v3(size), "color": grey})
    cubes.append(_box_cube(env.start_region.low[:3], env.start_region.high[:3],
                           _color(0.2, 0.7, 0.3, 0.25), flat / 2))
    cubes.append(_box_cube(env.goal_region.low[:3], env.goal_region.high[:3],
                           _color(0.85, 0.25, 0.25, 0.25), flat / 2))
    return {"deletions": [], "entities": [_entity("environment", 0, cubes=cubes, spheres=spheres,
                                                  metadata={"name": env.name})]}


def write_evaluation_mcap(target: Path, env, rows: list[dict]) -> None:
    """rows: per test pair, {pair_id, recalled, collided, repaired, rrt} with (m, dim) arrays."""
    from mcap.writer import Writer

    extent = float(np.max(np.subtract(env.bounds.high, env.bounds.low)))
    thick = extent * 0.004
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="", library="lmln-pipeline")
    sid = w.register_schema(SCHEMA_NAME, "jsonschema", json.dumps(SCENE_UPDATE_SCHEMA).encode())
    env_ch = w.register_channel("/environment", "json", sid)
    path_ch = w.register_channel("/paths", "json", sid)
    w.add_message(env_ch, log_time=0, publish_time=0, sequence=0,
                  data=json.dumps(environment_update(env)).encode())
    for i, row in enumerate(rows):
        t = (i + 1) * 10**9
        lines = []
        if len(row["rrt"]):
            lines.append(_line(row["rrt"][:, :3], _color(1.0, 0.55, 0.1), thick))
        if len(row["repaired"]) and row["collided"]:
            lines.append(_line(row["repaired"][:, :3], _color(0.2, 0.75, 0.3), thick))
        rc = _color(0.9, 0.15, 0.15) if row["collided"] else _color(0.15, 0.4, 0.95)
        lines.append(_line(row["recalled"][:, :3], rc, thick * 1.5))
        update = {"deletions": [], "entities": [_entity(
            "paths", t, lines=lines,
            metadata={"pair_id": row["pair_id"], "collided": row["collided"]})]}
        w.add_message(path_ch, log_time=t, publish_time=t, sequence=i + 1,
                      data=json.dumps(update).encode())
    w.finish()
    art.write_bytes(target, buf.getvalue())
