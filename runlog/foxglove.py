"""Foxglove message schemas, frames, the log's time base and the byte templates of the 3D scene.

Frames (``/tf``, one ``foxglove.FrameTransforms`` message per scene update): the root ``world`` is
z-up (ENU: x east, y north, z up), as Foxglove's 3D panel draws it; ``ned`` (the simulation's frame,
x north, y east, z down) hangs under it through a constant rotation, and each follower's body frame
``quad<j>`` (front-right-down) under ``ned``. Every scene entity is in ``ned``, so the logged numbers
stay the simulation's NED coordinates while the scene is drawn the right way up.

Time base: a log time is ``start + round(t * 1e9)`` ns, ``t`` the simulation time in s and ``start``
the scenario's ``log.start_time`` (default :data:`DEFAULT_START_TIME`), a fixed instant, so Foxglove shows
a real date and the same scenario still gives the same bytes. The CDR messages keep ``t`` itself.

The scene (``/scene``: leader, quadrotors, trails, links; ``/scene/static``: the obstacles, sent once)
is JSON ``foxglove.SceneUpdate``; ``/events`` is ``foxglove.Log`` (Foxglove's Log panel). The templates
serialise the constant parts once so that a scene update costs one fill-in per number.
"""

from __future__ import annotations

import datetime as _dt
import math

import numpy as np
import orjson

#: the default ``log.start_time``: the instant simulation time 0 is logged at
DEFAULT_START_TIME = "2024-01-01T00:00:00Z"
#: the root frame (z-up, ENU), the simulation's frame (NED) and the followers' body frames
ROOT_FRAME = "world"
SIM_FRAME = "ned"
#: the rotation of ``ned`` in ``world`` (x_world = y_ned, y_world = x_ned, z_world = -z_ned): 180° about
#: the axis (1, 1, 0)/√2, as a foxglove quaternion
NED_IN_WORLD = {"x": math.sqrt(0.5), "y": math.sqrt(0.5), "z": 0.0, "w": 0.0}
#: decimals of the scene's positions (0.1 mm) and rotations: a picture needs no more, and shorter numbers
#: make the JSON scene several times smaller (docs/architecture.md, "Log size")
SCENE_POSITION_DECIMALS = 4
SCENE_ROTATION_DECIMALS = 6


def parse_start_time(text: str) -> int:
    """``YYYY-MM-DDTHH:MM:SS[.ffffff]Z`` (UTC, or with a ``+HH:MM`` offset) as ns since 1970-01-01 UTC.

    Raises ``ValueError`` for anything else (a time without an offset is ambiguous: refused).
    """
    if not isinstance(text, str):
        raise ValueError("expected an ISO 8601 date and time string such as 2024-01-01T00:00:00Z")
    value = text.strip()
    when = _dt.datetime.fromisoformat(value[:-1] + "+00:00" if value.endswith(("Z", "z")) else value)
    if when.tzinfo is None:
        raise ValueError("give the time zone, e.g. 2024-01-01T00:00:00Z (UTC)")
    delta = when - _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
    ns = (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000
    if ns < 0:
        raise ValueError("must not be before 1970-01-01T00:00:00Z")
    return ns


def log_time_ns(t: float) -> int:
    """Simulation time ``t`` in whole nanoseconds from the time base (the writer adds the base)."""
    return int(round(t * 1e9))


LOG_LEVELS = {"started": 2, "finished": 2, "interrupted": 3, "diverged": 4, "component_error": 4, "error": 4}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}, "required": list("xyz")}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}, "required": list("xyzw")}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}, "required": list("rgba")}
_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
    "required": ["sec", "nsec"],
}
_POSE = {
    "type": "object",
    "properties": {"position": _VEC3, "orientation": _QUAT},
    "required": ["position", "orientation"],
}

#: ``foxglove.Log`` (Foxglove's Log panel): ``name`` is the event kind (started, finished, diverged,
#: component_error, interrupted, error), ``level`` 2 INFO, 3 WARNING, 4 ERROR
EVENT_SCHEMA = {
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "level": {"type": "integer", "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},
        "message": {"type": "string"},
        "name": {"type": "string", "description": "the event: " + " | ".join(LOG_LEVELS)},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
}

FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VEC3,
        "rotation": _QUAT,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

FRAME_TRANSFORMS_SCHEMA = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": FRAME_TRANSFORM_SCHEMA}},
    "required": ["transforms"],
}

_SPHERE = {
    "type": "object",
    "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
    "required": ["pose", "size", "color"],
}
_LINE = {
    "type": "object",
    "properties": {
        "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
        "pose": _POSE,
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _VEC3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer"}},
    },
    "required": ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"],
}
_TEXT = {
    "type": "object",
    "properties": {
        "pose": _POSE,
        "billboard": {"type": "boolean"},
        "font_size": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "color": _COLOR,
        "text": {"type": "string"},
    },
    "required": ["pose", "billboard", "font_size", "scale_invariant", "color", "text"],
}
_ENTITY = {
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _TIME,
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": {"type": "object"}},
        "arrows": {"type": "array", "items": {"type": "object"}},
        "cubes": {"type": "array", "items": {"type": "object"}},
        "spheres": {"type": "array", "items": _SPHERE},
        "cylinders": {"type": "array", "items": {"type": "object"}},
        "lines": {"type": "array", "items": _LINE},
        "triangles": {"type": "array", "items": {"type": "object"}},
        "texts": {"type": "array", "items": _TEXT},
        "models": {"type": "array", "items": {"type": "object"}},
    },
    "required": [
        "timestamp",
        "frame_id",
        "id",
        "lifetime",
        "frame_locked",
        "metadata",
        "arrows",
        "cubes",
        "spheres",
        "cylinders",
        "lines",
        "triangles",
        "texts",
        "models",
    ],
}
SCENE_UPDATE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": _ENTITY},
    },
    "required": ["deletions", "entities"],
}

IDENTITY_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
ZERO_TIME = {"sec": 0, "nsec": 0}
PALETTE = [
    (0.12, 0.47, 0.71),
    (1.0, 0.5, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.4, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.5, 0.5, 0.5),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
]


#: stands for a value in a scene message template (:func:`template`); appears in no constant part
HOLE = "@quadfleet-scene-hole@"


def stamp(t: float, base_ns: int = 0) -> dict:
    """A foxglove ``Time`` of simulation time ``t`` on the time base ``base_ns`` (whole ns, as the log times)."""
    ns = base_ns + log_time_ns(t)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def entity(t: float, eid: str, frame: str = SIM_FRAME, base_ns: int = 0, **prims: list) -> dict:
    """A foxglove ``SceneEntity`` of time ``t`` holding ``prims`` (e.g. ``spheres=[...]``), the other lists empty."""
    return entity_at(stamp(t, base_ns), eid, frame, **prims)


def entity_at(stamp: dict | str, eid: str, frame: str = SIM_FRAME, **prims: list) -> dict:
    """:func:`entity` with the time stamp given (a ``stamp`` dict, or ``HOLE`` in a template).

    Entities live forever (``lifetime`` 0) until an update replaces them (same ``id``), and move with
    their frame (``frame_locked``).
    """
    ent = {
        "timestamp": stamp,
        "frame_id": frame,
        "id": eid,
        "lifetime": ZERO_TIME,
        "frame_locked": True,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }
    ent.update(prims)
    return ent


def xyz(p) -> dict:
    """A foxglove ``Vector3`` of the first three items of ``p`` as Python floats (orjson takes no numpy scalars)."""
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def rounded(values: list[float], decimals: int) -> list[float]:
    """``values`` rounded for the scene (NaN and infinities stay as they are; orjson writes them as null)."""
    return [round(v, decimals) for v in values]


def sphere(center, diameter: float, rgba) -> dict:
    """A foxglove ``SpherePrimitive`` at ``center`` (any 3-sequence), axis-aligned."""
    return sphere_at(xyz(center), diameter, rgba)


def sphere_at(position: dict | str, diameter: float, rgba) -> dict:
    """:func:`sphere` with the position given (an ``xyz`` dict, or ``HOLE`` in a template)."""
    r, g, b, a = rgba
    return {
        "pose": {"position": position, "orientation": IDENTITY_POSE["orientation"]},
        "size": {"x": diameter, "y": diameter, "z": diameter},
        "color": {"r": r, "g": g, "b": b, "a": a},
    }


def template(obj: dict, holes: int) -> bytes:
    """``orjson.dumps(obj)`` as a bytes ``%``-format: each ``HOLE`` value becomes ``%b``.

    ``template(obj, n) % (b1, ..., bn)``, ``bk`` the orjson bytes of a value ``vk``, equals
    ``orjson.dumps`` of ``obj`` with ``v1, ..., vn`` in place of the holes (in order of appearance in the
    output). Why: orjson writes compact JSON (no whitespace, keys in insertion order), and a container's
    bytes are its members' bytes joined by constant punctuation, so a member's bytes do not depend on
    its neighbours and can be replaced by those of another value. A hole as the only item of a list,
    ``[HOLE]``, becomes ``[%b]``: filled with ``b",".join`` of the items' bytes, that is the list of
    those items (``[]`` for none). A ``%`` of the constant text is escaped as ``%%``. This is how the scene
    messages are built cheaply: the constant parts are serialised once, each number once per call.
    """
    hole = orjson.dumps(HOLE)
    data = orjson.dumps(obj).replace(b"%", b"%%")
    if data.count(hole) != holes:
        raise ValueError(f"template has {data.count(hole)} holes, expected {holes}")
    return data.replace(hole, b"%b")


def quad_templates(j: int, diameter: float, trail: bool) -> tuple[bytes, bytes]:
    """The ``/scene`` entity and the ``/tf`` transform templates (:func:`template`) of follower ``j`` (0-based).

    Entity holes: time stamp, sphere centre, the trail's points (only if ``trail``), label position;
    transform holes: time stamp, translation, rotation (``ned`` to ``quad<j+1>``). The label floats
    0.5 m above the sphere (NED z - 0.5); the trail is a LINE_STRIP of the last positions.
    """
    r, g, b = PALETTE[j % len(PALETTE)]
    prims: dict[str, list] = {
        "spheres": [sphere_at(HOLE, diameter, (r, g, b, 1.0))],
        "texts": [
            {
                "pose": {"position": HOLE, "orientation": IDENTITY_POSE["orientation"]},
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": {"r": r, "g": g, "b": b, "a": 1.0},
                "text": f"{j + 1}",
            }
        ],
    }
    if trail:
        prims["lines"] = [
            {
                "type": 0,
                "pose": IDENTITY_POSE,
                "thickness": 2.0,
                "scale_invariant": True,
                "points": [HOLE],
                "color": {"r": r, "g": g, "b": b, "a": 0.8},
                "colors": [],
                "indices": [],
            }
        ]
    entity = template(entity_at(HOLE, f"quad{j + 1}", **prims), 4 if trail else 3)
    return entity, template(transform(HOLE, SIM_FRAME, f"quad{j + 1}", HOLE, HOLE), 3)


def transform(stamp: dict | str, parent: str, child: str, translation: dict | str, rotation: dict | str) -> dict:
    """A ``foxglove.FrameTransform``: ``child``'s pose in ``parent`` (parent coordinates = R child + t)."""
    return {
        "timestamp": stamp,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": translation,
        "rotation": rotation,
    }


#: the ``world`` to ``ned`` transform (hole: the time stamp); the first of every ``/tf`` message
ROOT_TRANSFORM_TEMPLATE = template(
    transform(HOLE, ROOT_FRAME, SIM_FRAME, {"x": 0.0, "y": 0.0, "z": 0.0}, NED_IN_WORLD), 1
)
#: the ``/tf`` message around its transforms
TRANSFORMS_TEMPLATE = template({"transforms": [HOLE]}, 1)


def static_scene(obstacles: list[dict], stamp: dict) -> bytes:
    """The ``/scene/static`` message: every obstacle as three concentric spheres (its body, the inner
    and the outer avoidance radius), written once at the start of the log (the obstacles do not move)."""
    entities = []
    for k, ob in enumerate(obstacles, start=1):
        c = ob["center"]
        spheres = [
            sphere(c, 2 * ob["body_radius"], (0.35, 0.35, 0.35, 1.0)),
            sphere(c, 2 * ob["inner_radius"], (0.9, 0.2, 0.1, 0.25)),
            sphere(c, 2 * ob["outer_radius"], (1.0, 0.8, 0.1, 0.10)),
        ]
        entities.append(entity_at(stamp, f"obstacle{k}", spheres=spheres))
    return orjson.dumps({"deletions": [], "entities": entities})


def leader_template() -> bytes:
    """The leader's entity as a :func:`template`; holes: the time stamp, the centre."""
    return template(entity_at(HOLE, "leader", spheres=[sphere_at(HOLE, 0.4, (1.0, 1.0, 1.0, 0.9))]), 2)


def links_template() -> bytes:
    """The ``links`` entity (the active communication graph, a LINE_LIST) as a :func:`template`.

    Holes: time stamp, the points (two per segment).
    """
    line = {
        "type": 2,
        "pose": IDENTITY_POSE,
        "thickness": 1.5,
        "scale_invariant": True,
        "points": [HOLE],
        "color": {"r": 0.6, "g": 0.9, "b": 1.0, "a": 0.7},
        "colors": [],
        "indices": [],
    }
    return template(entity_at(HOLE, "links", lines=[line]), 2)


#: the ``/scene`` message around its entities
SCENE_TEMPLATE = template({"deletions": [], "entities": [HOLE]}, 1)


def link_points(centres: list[bytes], leader_at: bytes, active: np.ndarray, leader_active: np.ndarray) -> bytes:
    """The points of the active communication graph's LINE_LIST (type 2), comma-joined orjson bytes.

    One segment per active undirected edge (i < j, either direction active), then one per active leader
    link (leader to follower); ``centres`` and ``leader_at`` are the orjson bytes of the followers' and
    the leader's positions as the scene gives them.
    """
    up = np.asarray(active) > 0.0
    rows, cols = np.nonzero(np.triu(up | up.T, 1))
    points: list[bytes] = []
    for i, j in zip(rows.tolist(), cols.tolist()):
        points += (centres[i], centres[j])
    for j in np.flatnonzero(np.asarray(leader_active) > 0.0).tolist():
        points += (leader_at, centres[j])
    return b",".join(points)


def event_message(stamp: dict, kind: str, message: str) -> bytes:
    """One ``/events`` message (``foxglove.Log``): the event ``kind`` as ``name``, its level, the text."""
    return orjson.dumps(
        {"timestamp": stamp, "level": LOG_LEVELS.get(kind, 2), "message": message, "name": kind, "file": "", "line": 0}
    )


def event_fields(msg: dict, base_ns: int = 0) -> tuple[float | None, str, str]:
    """(simulation time in s, kind, text) of an ``/events`` message: ``foxglove.Log`` on the time base
    ``base_ns``, or the ``{"t", "kind", "message"}`` objects of logs written before it."""
    if "kind" in msg or "t" in msg:
        t = msg.get("t")
        t = float(t) if isinstance(t, (int, float)) else None
        return t, str(msg.get("kind", "")), str(msg.get("message", ""))
    ts = msg.get("timestamp")
    t = None
    if isinstance(ts, dict) and isinstance(ts.get("sec"), int) and isinstance(ts.get("nsec"), int):
        t = (ts["sec"] * 1_000_000_000 + ts["nsec"] - base_ns) / 1e9
    return t, str(msg.get("name", "")), str(msg.get("message", ""))
