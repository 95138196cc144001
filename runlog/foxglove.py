"""Foxglove message schemas and the byte templates of the 3D scene (``/scene``, ``/tf``) and ``/events``.

The scene and transform messages are JSON ``foxglove.SceneUpdate`` / ``foxglove.FrameTransform``; the
templates serialise the constant parts once so that a scene update costs one fill-in per number.
"""

from __future__ import annotations

import numpy as np
import orjson


def log_time_ns(t: float) -> int:
    """The log time of simulation time ``t``: whole nanoseconds (the same scenario gives the same bytes)."""
    return int(round(t * 1e9))


EVENT_SCHEMA = {
    "title": "quadfleet.Event",
    "description": "Run status changes",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "simulation time [s]"},
        "kind": {"type": "string", "description": "started | finished | diverged | component_error | interrupted"},
        "message": {"type": "string"},
    },
    "required": ["t", "kind", "message"],
}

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


def stamp(t: float) -> dict:
    """A foxglove ``Time`` of simulation time ``t`` (whole nanoseconds, as the log times)."""
    ns = log_time_ns(t)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def entity(t: float, eid: str, frame: str = "world", **prims: list) -> dict:
    """A foxglove ``SceneEntity`` of time ``t`` holding ``prims`` (e.g. ``spheres=[...]``), the other lists empty."""
    return entity_at(stamp(t), eid, frame, **prims)


def entity_at(stamp: dict | str, eid: str, frame: str = "world", **prims: list) -> dict:
    """:func:`entity` with the time stamp given (a ``stamp`` dict, or ``HOLE`` in a template)."""
    ent = {
        "timestamp": stamp,
        "frame_id": frame,
        "id": eid,
        "lifetime": ZERO_TIME,
        "frame_locked": frame != "world",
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
    """The ``/scene`` entity and ``/tf`` message templates (:func:`template`) of follower ``j`` (0-based).

    Entity holes: time stamp, sphere centre, the trail's points (only if ``trail``), label position;
    ``/tf`` holes: time stamp, translation, rotation. The label floats 0.5 below the sphere; the trail is
    a LINE_STRIP of the last positions.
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
    tf = {
        "timestamp": HOLE,
        "parent_frame_id": "world",
        "child_frame_id": f"quad{j + 1}",
        "translation": HOLE,
        "rotation": HOLE,
    }
    return entity, template(tf, 3)


def obstacles_leader_template(obstacles: list[dict]) -> bytes:
    """The obstacle entities and the leader entity, comma-joined, as one :func:`template`.

    Holes: one time stamp per obstacle, then the leader's stamp and centre. An obstacle is three
    concentric spheres: its body, the inner and the outer avoidance radius.
    """
    entities = []
    for k, ob in enumerate(obstacles, start=1):
        c = ob["center"]
        spheres = [
            sphere(c, 2 * ob["body_radius"], (0.35, 0.35, 0.35, 1.0)),
            sphere(c, 2 * ob["inner_radius"], (0.9, 0.2, 0.1, 0.25)),
            sphere(c, 2 * ob["outer_radius"], (1.0, 0.8, 0.1, 0.10)),
        ]
        entities.append(template(entity_at(HOLE, f"obstacle{k}", spheres=spheres), 1))
    leader = entity_at(HOLE, "leader", spheres=[sphere_at(HOLE, 0.4, (1.0, 1.0, 1.0, 0.9))])
    entities.append(template(leader, 2))
    return b",".join(entities)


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
    the leader's positions as :func:`xyz` gives them.
    """
    up = np.asarray(active) > 0.0
    rows, cols = np.nonzero(np.triu(up | up.T, 1))
    points: list[bytes] = []
    for i, j in zip(rows.tolist(), cols.tolist()):
        points += (centres[i], centres[j])
    for j in np.flatnonzero(np.asarray(leader_active) > 0.0).tolist():
        points += (leader_at, centres[j])
    return b",".join(points)
