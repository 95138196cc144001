"""The templated ``/scene``, ``/scene/static`` and ``/tf`` messages of ``RunLog.log_scene`` are the bytes of
building them plainly.

``OracleLog`` keeps the plain construction the templates replaced (every entity a fresh dict, the whole
message through ``orjson.dumps``; its helpers copied here, so a change of the module's helpers cannot
change the oracle with them). Both write a whole MCAP file from the same inputs, and the files must be
equal byte for byte: payloads, their order, log times, sequence numbers.
"""

from __future__ import annotations

import json
import math
import sys
from collections import deque

import numpy as np
import orjson
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadfleet.runlog import foxglove
from quadfleet.runlog.recorder import RunLog

# --- the oracle: the plain construction (the code before the templates) -------------------------------------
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


BASE_NS = 0  # the time base of the logs written here (set per test)


def _stamp(t: float) -> dict:
    ns = BASE_NS + int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _round(p, digits: int = 4) -> list:
    return [round(v, digits) for v in p]


def _entity(t: float, eid: str, frame: str = "ned", **prims: list) -> dict:
    ent = {
        "timestamp": _stamp(t),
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


def _xyz(p) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _sphere(center, diameter: float, rgba) -> dict:
    r, g, b, a = rgba
    return {
        "pose": {"position": _xyz(center), "orientation": IDENTITY_POSE["orientation"]},
        "size": {"x": diameter, "y": diameter, "z": diameter},
        "color": {"r": r, "g": g, "b": b, "a": a},
    }


def _links_entity(t: float, pos: list, leader: list, active: np.ndarray, leader_active: np.ndarray) -> dict:
    xyz = lambda p: {"x": p[0], "y": p[1], "z": p[2]}
    up = (np.asarray(active) > 0.0) | (np.asarray(active).T > 0.0)
    points = []
    for i, j in zip(*np.nonzero(np.triu(up, 1))):
        points += [xyz(pos[i]), xyz(pos[j])]
    for j in np.flatnonzero(np.asarray(leader_active) > 0.0):
        points += [xyz(leader), xyz(pos[j])]
    line = {
        "type": 2,
        "pose": IDENTITY_POSE,
        "thickness": 1.5,
        "scale_invariant": True,
        "points": points,
        "color": {"r": 0.6, "g": 0.9, "b": 1.0, "a": 0.7},
        "colors": [],
        "indices": [],
    }
    return _entity(t, "links", lines=[line])


class OracleLog(RunLog):
    """``RunLog`` with the plain scene construction (dicts built per call, ``orjson.dumps`` of the whole)."""

    def setup_scene(self, obstacles: list[dict], n_vehicles: int, trail_length: int, vehicle_radius: float) -> None:
        self._scene_ch = self._channel("/scene", foxglove.SCENE_UPDATE_SCHEMA)
        self._static_ch = self._channel("/scene/static", foxglove.SCENE_UPDATE_SCHEMA)
        self._tf_ch = self._channel("/tf", foxglove.FRAME_TRANSFORMS_SCHEMA)
        self._obstacles = obstacles
        self._first = True
        self._trails = [deque(maxlen=max(trail_length, 1)) for _ in range(n_vehicles)]
        self._trail_length = trail_length
        self._vehicle_diameter = max(2 * vehicle_radius, 0.3)

    def log_scene(self, t, positions, quaternions, leader, links=None) -> None:
        if self._first:  # the obstacles, once
            static = []
            for k, ob in enumerate(self._obstacles, start=1):
                c = ob["center"]
                spheres = [
                    _sphere(c, 2 * ob["body_radius"], (0.35, 0.35, 0.35, 1.0)),
                    _sphere(c, 2 * ob["inner_radius"], (0.9, 0.2, 0.1, 0.25)),
                    _sphere(c, 2 * ob["outer_radius"], (1.0, 0.8, 0.1, 0.10)),
                ]
                static.append(_entity(t, f"obstacle{k}", spheres=spheres))
            self._write(self._static_ch, t, orjson.dumps({"deletions": [], "entities": static}))
            self._first = False
        lead = _round([float(v) for v in np.asarray(leader).reshape(-1)[:3].tolist()])
        entities = [_entity(t, "leader", spheres=[_sphere(lead, 0.4, (1.0, 1.0, 1.0, 0.9))])]
        half = math.sqrt(0.5)
        transforms = [
            {
                "timestamp": _stamp(t),
                "parent_frame_id": "world",
                "child_frame_id": "ned",
                "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                "rotation": {"x": half, "y": half, "z": 0.0, "w": 0.0},
            }
        ]
        pos = [_round(p) for p in positions.tolist()]
        quat = [_round(q, 6) for q in quaternions.tolist()]
        for j, (p, q) in enumerate(zip(pos, quat)):
            r, g, b = PALETTE[j % len(PALETTE)]
            xyz = {"x": p[0], "y": p[1], "z": p[2]}
            self._trails[j].append(xyz)
            prims: dict[str, list] = {
                "spheres": [
                    {
                        "pose": {"position": xyz, "orientation": IDENTITY_POSE["orientation"]},
                        "size": {"x": self._vehicle_diameter, "y": self._vehicle_diameter, "z": self._vehicle_diameter},
                        "color": {"r": r, "g": g, "b": b, "a": 1.0},
                    }
                ],
                "texts": [
                    {
                        "pose": {
                            "position": {"x": p[0], "y": p[1], "z": round(p[2] - 0.5, 4)},
                            "orientation": IDENTITY_POSE["orientation"],
                        },
                        "billboard": True,
                        "font_size": 14.0,
                        "scale_invariant": True,
                        "color": {"r": r, "g": g, "b": b, "a": 1.0},
                        "text": f"{j + 1}",
                    }
                ],
            }
            if self._trail_length > 1:
                prims["lines"] = [
                    {
                        "type": 0,
                        "pose": IDENTITY_POSE,
                        "thickness": 2.0,
                        "scale_invariant": True,
                        "points": list(self._trails[j]),
                        "color": {"r": r, "g": g, "b": b, "a": 0.8},
                        "colors": [],
                        "indices": [],
                    }
                ]
            entities.append(_entity(t, f"quad{j + 1}", **prims))
            transforms.append(
                {
                    "timestamp": _stamp(t),
                    "parent_frame_id": "ned",
                    "child_frame_id": f"quad{j + 1}",
                    "translation": xyz,
                    "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
                }
            )
        if links is not None:
            entities.append(_links_entity(t, pos, lead, *links))
        self._write(self._tf_ch, t, orjson.dumps({"transforms": transforms}))
        self._write(self._scene_ch, t, orjson.dumps({"deletions": [], "entities": entities}))


START_TIME = foxglove.DEFAULT_START_TIME

# --- the comparison -------------------------------------------------------------------------------------------
OBSTACLES = [
    {"center": [0.00414942916985869, 50.0, 10.0], "inner_radius": 1.5, "outer_radius": 2.5, "body_radius": 0.5},
    {"center": [-0.008291710873238416, 106.0, 23.5], "inner_radius": 1.5, "outer_radius": 2.5, "body_radius": 0.5},
]


def _write_both(tmp_path, obstacles, n, trail_length, radius, calls) -> tuple[bytes, bytes, list[list[bytes]]]:
    """Both logs' file bytes for the same scene updates, and the fast log's payloads per call.

    ``calls``: (t, positions, quaternions, leader, links) tuples, given to both ``log_scene`` in turn.
    """
    files, payloads = [], []
    for cls in (OracleLog, RunLog):
        path = tmp_path / f"{cls.__name__}.mcap"
        log = cls(path, "", {})
        if BASE_NS:
            log.set_start_time(START_TIME)
        log.setup_scene(obstacles, n, trail_length, radius)
        if cls is RunLog:
            log._write = lambda ch, t, data, write=log._write: (payloads[-1].append(data), write(ch, t, data))
        for t, p, q, lead, links in calls:
            if cls is RunLog:
                payloads.append([])
            log.log_scene(t, p, q, lead, links)
        log.finish("completed", "", calls[-1][0] if calls else 0.0)
        files.append(path.read_bytes())
    return files[0], files[1], payloads


def _calls(n: int, count: int, seed: int = 0, dtype=np.float64, links: bool = False) -> list[tuple]:
    """``count`` scene updates of ``n`` followers at 20 Hz: random-walk positions, unit quaternions."""
    rng = np.random.default_rng(seed)
    out = []
    pos = rng.normal(size=(n, 3)) * 3.0
    for k in range(count):
        pos = pos + rng.normal(size=(n, 3)) * 0.05
        quat = rng.normal(size=(n, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        lead = rng.normal(size=3) + [0.0, 0.05 * k, 0.0]
        net = None
        if links:
            adjacency = np.ones((n, n)) - np.eye(n)
            net = (adjacency * (rng.random((n, n)) < 0.6), (rng.random(n) < 0.5).astype(float))
        out.append((0.05 * k, pos.astype(dtype), quat, lead, net))
    return out


@pytest.mark.parametrize(
    ("n", "trail_length", "count"),
    [
        (6, 100, 7),  # trails shorter than trail_length
        (6, 3, 9),  # trails longer than trail_length: the oldest points drop out
        (6, 2, 4),  # the shortest trail drawn
        (6, 1, 4),  # no trail line
        (6, 0, 4),  # no trail line
        (1, 5, 7),
        (13, 4, 6),  # more followers than colours in the palette
    ],
)
def test_scene_bytes_equal_plain_construction(tmp_path, n: int, trail_length: int, count: int) -> None:
    """Whole files equal over several calls, for trails shorter and longer than ``trail_length``."""
    ref, got, payloads = _write_both(tmp_path, OBSTACLES, n, trail_length, 0.2, _calls(n, count))
    assert got == ref
    scene = json.loads(payloads[-1][-1])
    quads = [e for e in scene["entities"] if e["id"].startswith("quad")]
    assert len(quads) == n and len(payloads[-1]) == 2  # /tf, then /scene
    assert len(payloads[0]) == 3  # the first call also writes /scene/static
    assert len(json.loads(payloads[-1][0])["transforms"]) == n + 1  # world -> ned, ned -> quad<j>
    lines = quads[0]["lines"]
    assert (len(lines[0]["points"]) == min(count, trail_length)) if trail_length > 1 else lines == []


def test_scene_bytes_with_link_graph(tmp_path) -> None:
    """The ``links`` entity: random active graphs, including one with no active edge or leader link."""
    calls = _calls(6, 6, seed=3, links=True)
    t, p, q, lead, _ = calls[2]
    calls[2] = (t, p, q, lead, (np.zeros((6, 6)), np.zeros(6)))
    t, p, q, lead, _ = calls[3]
    calls[3] = (t, p, q, lead, (np.ones((6, 6)) - np.eye(6), np.ones(6)))
    ref, got, payloads = _write_both(tmp_path, OBSTACLES, 6, 4, 0.2, calls)
    assert got == ref
    links = [[e for e in json.loads(call[-1])["entities"] if e["id"] == "links"] for call in payloads]
    assert [len(ent[0]["lines"][0]["points"]) for ent in links][2:4] == [0, 2 * (15 + 6)]


def test_scene_bytes_non_finite_and_negative_zero(tmp_path) -> None:
    """NaN and infinities are written as ``null`` (orjson's behaviour, kept); -0.0 stays ``-0.0``; the label
    sits 0.5 m above (z - 0.5 in NED)."""
    calls = _calls(6, 5, seed=1, links=True)
    specials = [math.nan, math.inf, -math.inf, -0.0]
    for k, (t, p, q, lead, links) in enumerate(calls):
        p, q, lead = p.copy(), q.copy(), lead.copy()
        p[k % 6, k % 3] = specials[k % 4]
        p[(k + 1) % 6] = [-0.0, -0.0, 0.5]  # label z: 0.5 + -0.5 = 0.0
        q[k % 6, 3] = specials[(k + 1) % 4]
        lead[k % 3] = specials[(k + 2) % 4]
        calls[k] = (t, p, q, lead, links)
    ref, got, payloads = _write_both(tmp_path, OBSTACLES, 6, 3, 0.2, calls)
    assert got == ref
    first = b"".join(payloads[0])
    assert b"null" in first and b"NaN" not in first and b"Infinity" not in first
    assert b'"x":-0.0,"y":-0.0,"z":0.5' in first and b'"x":0.0,"y":0.0,"z":0.0' in first


@pytest.mark.parametrize("dtype", [np.float32, np.int64, np.float16])
def test_scene_bytes_other_position_dtypes(tmp_path, dtype) -> None:
    """Positions not float64: ``tolist()``'s values, rounded as float64 ones."""
    ref, got, _ = _write_both(tmp_path, OBSTACLES, 6, 3, 0.2, _calls(6, 4, seed=2, dtype=dtype, links=True))
    assert got == ref


def test_scene_bytes_unusual_parameters(tmp_path) -> None:
    """Integer radii (diameters serialised as integers), a numpy obstacle centre, no obstacles."""
    obstacles = [
        {"center": np.array([1.0, 2.0, 3.0]), "inner_radius": 2, "outer_radius": 3, "body_radius": 1},
        {"center": (0.0, -0.0, 1e-7), "inner_radius": 1.5, "outer_radius": 2.5, "body_radius": 0.5},
    ]
    for obs, radius in ((obstacles, 1), ([], 0.2), (obstacles, 0.1)):
        ref, got, _ = _write_both(tmp_path, obs, 6, 3, radius, _calls(6, 3, seed=4))
        assert got == ref


def test_scene_bytes_on_a_time_base(tmp_path, monkeypatch) -> None:
    """With ``set_start_time`` every stamp and log time is on the time base (2024-01-01 by default)."""
    monkeypatch.setattr(sys.modules[__name__], "BASE_NS", foxglove.parse_start_time(START_TIME))
    ref, got, payloads = _write_both(tmp_path, OBSTACLES, 3, 3, 0.2, _calls(3, 4, seed=6, links=True))
    assert got == ref
    assert json.loads(payloads[0][0])["entities"][0]["timestamp"] == {"sec": 1704067200, "nsec": 0}
    assert json.loads(payloads[1][1])["entities"][0]["timestamp"] == {"sec": 1704067200, "nsec": 50_000_000}


def test_scene_bytes_large_and_odd_times(tmp_path) -> None:
    """Time stamps off the nanosecond grid, at 0, and beyond 2**32 s."""
    calls = _calls(3, 4, seed=5)
    times = [0.0, 1.2345678909, 2.0**33 + 0.5, 1e-10]
    calls = [(t, p, q, lead, links) for t, (_t, p, q, lead, links) in zip(times, calls)]
    ref, got, _ = _write_both(tmp_path, OBSTACLES, 3, 3, 0.2, calls)
    assert got == ref


_coordinate = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 0.5, -0.5, 1e-7, 1e16, 5e-324]),
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    values=st.lists(st.lists(_coordinate, min_size=10, max_size=10), min_size=1, max_size=4),
    trail_length=st.integers(0, 3),
)
def test_scene_bytes_any_floats(tmp_path, values: list[list[float]], trail_length: int) -> None:
    """Any floats as positions, quaternions and leader (one follower row per list of 10 values)."""
    n = 2
    calls = []
    for k, row in enumerate(values):
        p = np.array([row[0:3], row[3:6]])
        q = np.array([row[6:10], row[6:10][::-1]])
        calls.append((0.05 * k, p, q, np.array(row[1:4]), (np.ones((n, n)), np.array([1.0, 0.0]))))
    ref, got, _ = _write_both(tmp_path, OBSTACLES[:1], n, trail_length, 0.2, calls)
    assert got == ref


def test_template_counts_its_holes() -> None:
    """A template with another number of holes than declared is refused (a hole inside a constant string)."""
    assert foxglove.template({"a": [foxglove.HOLE], "b": "5%"}, 1) % (b"1,2",) == b'{"a":[1,2],"b":"5%"}'
    with pytest.raises(ValueError, match="holes"):
        foxglove.template({"a": foxglove.HOLE}, 2)
