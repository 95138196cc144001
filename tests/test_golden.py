"""Golden-reference regression test of the native co-simulation (guards the performance work).

Short runs of the built-in scenarios through ``cosim.builder.build_system`` + ``cosim.master.Master``
(plant, leader, outer and inner loop; no logging) are compared at a few dozen communication points with
references stored in ``tests/data/golden_<case>.npz``: the plant state ``[p, v, Q, w]`` and **every**
output of every component (the controllers' commands and all their internals, the integer ``branch``
flags exactly). The cases cover each method (AFTNTSC, CCFC, FTC), both actuation modes (Mode D force,
Mode C thrust with the attitude-command shaper), an active obstacle band with the barrier clamp, the
inter-vehicle repulsion band (active from t = 0 in Simulation I: followers 1 and 6 start 2.29 m apart),
a start on the formation (every surface patch in its "all inside" branch), the singular-strip options
and the connectivity barrier.

Tolerance 1e-12, relative and absolute, on each recorded fleet array as a whole
(``max |a - r| <= 1e-12 max |r| + 1e-12`` per key and point), not bit-identity: the small matrix products
of the plant and the controllers go through BLAS, whose kernels (SIMD width, blocking, FMA) OpenBLAS
picks per CPU, and numpy's ``power`` / ``arctan`` loops are dispatched per CPU too (AVX-512 SVML, AVX2,
baseline), so the order of floating-point summation and the last bit of those functions, and with them
the last bits of the results, differ between machines. Element-wise relative comparison would not
survive that: a one-ulp change grows to ~1e-13 relative in 1 s of closed-loop sliding-mode control, and
``rate_desired_dot`` (a difference quotient over one step, ``/h``) and the small components of a large
thrust vector magnify it further. Measured by forcing other kernels on the reference machine
(``OPENBLAS_CORETYPE=Haswell|SandyBridge|Nehalem|SkylakeX|Zen``, ``NPY_DISABLE_CPU_FEATURES`` down to
the SSE baseline): every case passes, the largest deviation is 0.28 of this tolerance, while an
element-wise 1e-12 check fails there. On the machine that wrote the references the results are
bit-identical (``QUADFLEET_GOLDEN_EXACT=1`` requires that).

Regenerate the references (only after a deliberate change of the results, with the reason in the commit)::

    QUADFLEET_REGENERATE_GOLDEN=1 python -m pytest tests/test_golden.py
"""

from __future__ import annotations

import contextlib
import os
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
import pytest

import quadfleet.components
from quadfleet.components import avoidance, jit
from quadfleet.components.ccfc import OuterCcfc
from quadfleet.cosim.builder import build_system, internals
from quadfleet.cosim.master import Master
from quadfleet.errors import ScenarioError
from quadfleet.runlog import foxglove
from quadfleet.runlog.recorder import RunLog
from quadfleet.scenarios.loader import load_scenario

DATA = Path(__file__).parent / "data"
REGENERATE = os.environ.get("QUADFLEET_REGENERATE_GOLDEN") == "1"
EXACT = os.environ.get("QUADFLEET_GOLDEN_EXACT") == "1"
RTOL = ATOL = 1e-12

#: spec §4.2 offsets D_j (paper-sim1), used to place the fleet on or near its formation
OFFSETS = np.array(
    [[0.5, 6.0, 3.0], [0.5, 3.0, 6.0], [-0.75, -6.0, -2.0], [-0.25, -3.0, 4.0], [-0.2, 6.0, -3.0], [0.2, -2.0, -7.0]]
)
LEADER_V = [-0.1 / (2.0 * np.pi), 2.5, 0.5]  # v0(0) of the default leader (spec §1.4)


def _toml(a) -> str:
    """A --set value for an array."""
    return str(np.asarray(a, dtype=float).tolist())


def _obstacle_window() -> list[str]:
    """Fleet in formation around obstacle 1 ([0.004, 50, 10], band 1.5-2.5 m), moving with the leader.

    Leader origin [0, 44, 7]: follower 1's formation point is 0.5 m from the obstacle centre (inside the
    inner radius, so the clamp acts when it gets there); follower 1 starts 2.0 m and follower 5 1.8 m from
    the centre (inside the band), 2.69 m apart (inside the repulsion band); as the fleet moves at 2.5 m/s
    pairs enter and leave the bands during the window.
    """
    origin = np.array([0.0, 44.0, 7.0])
    p = origin + OFFSETS
    p[0] = [0.004079005, 48.0, 10.0]
    p[4] = [0.004079005, 50.0, 11.8]
    return [
        f"leader.origin={_toml(origin)}",
        f"fleet.initial_position={_toml(p)}",
        f"fleet.initial_velocity={_toml([LEADER_V] * 6)}",
    ]


def _on_formation() -> list[str]:
    """Start exactly on the formation with the leader's velocity, level: e_p = e_v = 0 at t = 0."""
    return [
        f"fleet.initial_position={_toml(OFFSETS)}",
        f"fleet.initial_velocity={_toml([LEADER_V] * 6)}",
        f"fleet.initial_quaternion={_toml([[0.0, 0.0, 0.0, 1.0]] * 6)}",
    ]


@dataclass(frozen=True)
class Case:
    scenario: str
    overrides: tuple[str, ...]
    duration: float  # s
    every: int  # record every k-th communication point


CASES: dict[str, Case] = {
    "sim1": Case("paper-sim1", (), 1.0, 50),
    "ccfc": Case("paper-sim1-ccfc", (), 1.0, 50),
    "ftc": Case("paper-sim1-ftc", (), 1.0, 50),
    "physical": Case("physical", (), 0.5, 25),
    "obstacle": Case("paper-sim1", tuple(_obstacle_window()), 1.0, 50),
    "obstacle_ftc": Case("paper-sim1-ftc", tuple(_obstacle_window()), 0.5, 25),
    "ccfc_thrust": Case("paper-sim1-ccfc", ("actuation=thrust",), 0.5, 25),
    "on_formation": Case("paper-sim1", tuple(_on_formation()), 0.5, 25),
    "strip": Case(
        "paper-sim1",
        (
            "outer.singular_mode=strip",
            "outer.y_initial=on_manifold",
            "inner.singular_mode=strip",
            "inner.strip_literal_sign=true",
        ),
        0.5,
        25,
    ),
    "attraction_literal": Case(
        "paper-sim1",
        (
            "outer.attraction_weight=[0.001, 0.0015, 0.0015]",
            "outer.lump_gravity=true",
            "inner.lump_known=true",
            "avoidance.repulsion_pairs=neighbours",
        ),
        0.5,
        25,
    ),
}


@contextlib.contextmanager
def step_path(compiled: bool):
    """Components initialised inside use the numba kernels (``compiled``) or the numpy path (see ``jit``)."""
    old = os.environ.get("QUADFLEET_NUMBA")
    os.environ["QUADFLEET_NUMBA"] = "1" if compiled else "0"
    jit.reset()
    try:
        yield
    finally:
        if old is None:
            del os.environ["QUADFLEET_NUMBA"]
        else:
            os.environ["QUADFLEET_NUMBA"] = old
        jit.reset()


def simulate(case: Case, compiled: bool = False) -> dict[str, np.ndarray]:
    """Run ``case`` natively; return the recorded arrays (leading axis: the recorded points).

    Keys: ``t`` (s), ``plant.state`` (the (N, 13) plant state) and ``<component>.<output>`` for every
    output of every component, recorded after initialisation and after every ``every``-th step.
    ``compiled``: the numba kernels of ``jit_kernels`` instead of the numpy reference path.
    """
    sc = load_scenario(case.scenario, [f"duration={case.duration}", *case.overrides])
    with step_path(compiled):
        system = build_system(sc)
        master = Master(system)
        master.initialize(0.0)
    comps = system.components
    n_steps = int(round(case.duration / system.step))
    rows: dict[str, list[np.ndarray]] = {}

    def record() -> None:
        rows.setdefault("t", []).append(np.array(master.time))
        rows.setdefault("plant.state", []).append(comps["plant"].state_vector())
        for name in sorted(comps):
            for key, value in comps[name].outputs.items():
                rows.setdefault(f"{name}.{key}", []).append(np.array(value, copy=True))

    record()
    for k in range(1, n_steps + 1):
        master.step()
        if k % case.every == 0:
            record()
    master.terminate()
    return {k: np.stack(v) for k, v in rows.items()}


def golden_path(name: str) -> Path:
    return DATA / f"golden_{name}.npz"


def regenerate(names: list[str] | None = None) -> None:
    """Write the reference files for ``names`` (default: every case) with the code as it is now."""
    DATA.mkdir(exist_ok=True)
    for name in names or list(CASES):
        np.savez_compressed(golden_path(name), **simulate(CASES[name]))


def compare(actual: dict[str, np.ndarray], reference: dict[str, np.ndarray], exact: bool = False) -> list[str]:
    """Every mismatch (beyond the tolerance, or any bit if ``exact``) as a message naming key, time and size."""
    problems = []
    missing = sorted(set(reference) ^ set(actual))
    if missing:
        problems.append(f"keys differ: {missing}")
    t = reference["t"]
    for key in sorted(set(reference) & set(actual)):
        a, r = actual[key], reference[key]
        if a.shape != r.shape:
            problems.append(f"{key}: shape {a.shape} != reference {r.shape}")
            continue
        if r.dtype.kind in "iub" or exact:
            bad = (a != r).reshape(len(r), -1).any(axis=1)
        else:
            # per recorded point, on the whole fleet array: max |a - r| <= RTOL max |r| + ATOL
            diff = np.abs(a - r).reshape(len(r), -1).max(axis=1, initial=0.0)
            bad = diff > RTOL * np.abs(r).reshape(len(r), -1).max(axis=1, initial=0.0) + ATOL
        if np.any(bad):
            first = int(np.argmax(bad))
            err = np.abs(a.astype(float) - r.astype(float)).max()
            problems.append(f"{key}: differs from t = {t[first]:.3f} s on (max |diff| = {err:.3e})")
    return problems


@pytest.mark.parametrize("name", list(CASES))
def test_matches_golden_reference(name: str) -> None:
    """Plant states and every component output agree with the stored reference (1e-12)."""
    if REGENERATE:
        regenerate([name])
    path = golden_path(name)
    if not path.exists():
        pytest.fail(f"missing {path}: run with QUADFLEET_REGENERATE_GOLDEN=1 on the reference code")
    with np.load(path) as f:
        reference = {k: f[k] for k in f.files}
    actual = simulate(CASES[name])
    problems = compare(actual, reference, exact=EXACT)
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("name", list(CASES))
def test_numba_path_matches_golden_reference(name: str) -> None:
    """The optional numba kernels (``jit``) stay within the same tolerance of the references."""
    pytest.importorskip("numba")
    with np.load(golden_path(name)) as f:
        reference = {k: f[k] for k in f.files}
    problems = compare(simulate(CASES[name], compiled=True), reference)
    assert not problems, "\n".join(problems)


#: one-step comparison points: (case, steps before the compared step)
ONE_STEP = [("sim1", 300), ("sim1", 900), ("physical", 200), ("obstacle", 150), ("attraction_literal", 100)]


@pytest.mark.parametrize(("name", "warm"), ONE_STEP)
def test_numba_kernels_agree_with_numpy_on_one_step(name: str, warm: int) -> None:
    """From the same state, one step on each path: every output and state agrees to rounding (1e-13).

    The states come from a numpy-path run; the second system is initialised on the compiled path and then
    restored to them (``get_state`` / ``set_state``), so the compared step starts from identical bits.
    """
    pytest.importorskip("numba")
    case = CASES[name]
    sc = load_scenario(case.scenario, [f"duration={case.duration}", *case.overrides])
    systems = {}
    for compiled in (False, True):
        with step_path(compiled):
            system = build_system(sc)
            master = Master(system)
            master.initialize(0.0)
        systems[compiled] = (system, master)
    ref_system, ref_master = systems[False]
    for _ in range(warm):
        ref_master.step()
    jit_system, jit_master = systems[True]
    for name_c, comp in ref_system.components.items():
        jit_system.components[name_c].set_state(comp.get_state())
    jit_master.k = ref_master.k
    assert jit_system.components["inner"]._kernels is not None
    ref_master.step()
    jit_master.step()
    for name_c, comp in ref_system.components.items():
        other = jit_system.components[name_c]
        values = {f"out.{k}": (v, other.outputs[k]) for k, v in comp.outputs.items()}
        values.update({f"state.{k}": (getattr(comp, k), getattr(other, k)) for k in comp.STATE if k != "_command"})
        for key, (want, got) in values.items():
            want, got = np.asarray(want, dtype=float), np.asarray(got, dtype=float)
            scale = np.abs(want).max(initial=0.0)
            assert np.abs(got - want).max(initial=0.0) <= 1e-13 * scale + 1e-15, f"{name_c}.{key}"


def test_numpy_path_without_numba(monkeypatch) -> None:
    """Without numba the components take the numpy path, unless QUADFLEET_NUMBA=1 demands the kernels."""
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba -> ImportError
    monkeypatch.delitem(sys.modules, "quadfleet.components.jit_kernels", raising=False)
    monkeypatch.delattr(quadfleet.components, "jit_kernels", raising=False)
    for flag, expect in (("", None), ("0", None), ("auto", None), ("1", ImportError)):
        monkeypatch.setenv("QUADFLEET_NUMBA", flag)
        jit.reset()
        if expect is ImportError:
            with pytest.raises(ImportError):
                jit.kernels()
        else:
            assert jit.kernels() is None
    monkeypatch.setenv("QUADFLEET_NUMBA", "auto")
    jit.reset()
    sc = load_scenario("paper-sim1", ["duration=0.01"])
    system = build_system(sc)
    Master(system).initialize(0.0)
    assert all(system.components[n]._kernels is None for n in ("outer", "inner", "plant"))
    jit.reset()


def test_kernels_are_the_default_step_path(monkeypatch) -> None:
    """Unset or ``auto`` (numba installed): the kernels, recorded as such; ``0`` numpy; a typo a clear error."""
    pytest.importorskip("numba")
    import numba

    for flag, want in (("", f"numba {numba.__version__} kernels"), ("auto", None), ("0", "numpy"), ("off", "numpy")):
        monkeypatch.setenv("QUADFLEET_NUMBA", flag)
        jit.reset()
        assert jit.describe() == (want or f"numba {numba.__version__} kernels")
    monkeypatch.delenv("QUADFLEET_NUMBA")
    jit.reset()
    sc = load_scenario("paper-sim1", ["duration=0.01"])
    system = build_system(sc)
    Master(system).initialize(0.0)
    assert all(system.components[n]._kernels is not None for n in ("outer", "inner", "plant"))
    monkeypatch.setenv("QUADFLEET_NUMBA", "yes please")
    jit.reset()
    with pytest.raises(ScenarioError, match="QUADFLEET_NUMBA.*yes please"):
        jit.kernels()
    jit.reset()


@pytest.mark.parametrize(("n", "clamp", "pairs"), [(6, 0.1, "all"), (12, 0.1, "all"), (12, 0.0, "neighbours")])
def test_gated_avoidance_equals_the_full_evaluation_bit_for_bit(n: int, clamp: float, pairs: str) -> None:
    """OuterSetup.avoidance (gate, then only the active pairs) == obstacle_apf + vehicle_apf, every bit."""
    rng = np.random.default_rng(n)
    centers = rng.uniform(-3.0, 3.0, size=(4, 3))
    ring = np.roll(np.eye(n), 1, axis=1)
    params = {
        "n_agents": n,
        "adjacency": (ring + ring.T) * rng.uniform(0.5, 2.0),
        "pinning": np.r_[1.0, np.zeros(n - 1)],
        "offsets": np.zeros((n, 3)),
        "mass": np.ones(n),
        "obstacle_centers": centers,
        "obstacle_inner_radius": np.full(4, 0.8),
        "obstacle_outer_radius": np.full(4, 2.0),
        "barrier_clamp": clamp,
        "repulsion_pairs": pairs,
    }
    setup = OuterCcfc("x", params)._setup
    checked = 0
    for _ in range(40):
        p = rng.uniform(-4.0, 4.0, size=(n, 3))
        v = rng.normal(size=(n, 3))
        a_obs, ad_obs = avoidance.obstacle_apf(
            p, v, centers, setup.obstacle_inner, setup.obstacle_outer, setup.obstacle_weight, clamp
        )
        a_veh, ad_veh = avoidance.vehicle_apf(
            p, v, setup.pair_weights, setup.repulsion_inner, setup.repulsion_outer, setup.repulsion_weight, clamp
        )
        A, A_dot = setup.avoidance(p, v)
        np.testing.assert_array_equal(A, np.zeros((n, 3)) + a_obs + a_veh)
        np.testing.assert_array_equal(A_dot, np.zeros((n, 3)) + ad_obs + ad_veh)
        checked += np.count_nonzero(A)
    assert checked > 0


def test_cases_exercise_the_branches_they_are_meant_to() -> None:
    """The references really contain the situations the cases are named after (else they guard nothing)."""
    with np.load(golden_path("obstacle")) as f:
        A = f["outer.avoidance"]
        p = f["plant.state"][:, :, :3]
    d = np.sqrt(np.sum((p - np.array([0.004079005, 50.0, 10.0])) ** 2, axis=-1))
    assert np.any((d > 1.5) & (d < 2.5)), "no follower in obstacle 1's band"
    assert np.any(np.abs(A) > 0.0) and np.any(np.all(A == 0.0, axis=-1)), "avoidance never or always active"
    with np.load(golden_path("strip")) as f:
        assert np.any(f["outer.branch"] == 1) or np.any(f["inner.branch"] == 1), "strip branch never taken"
    with np.load(golden_path("physical")) as f:
        assert np.any(f["outer.rate_desired"] != 0.0), "Mode C shaper produced no desired rate"
    with np.load(golden_path("on_formation")) as f:
        y0 = f["outer.rho"][0]
        assert np.all(np.abs(y0) < 0.01), "on_formation does not start on the formation"


def test_comparison_detects_a_change() -> None:
    """The comparison itself fails on a perturbation above the tolerance and on a flipped branch flag."""
    with np.load(golden_path("sim1")) as f:
        ref = {k: f[k] for k in f.files}
    same = {k: v.copy() for k, v in ref.items()}
    assert compare(same, ref, exact=True) == []
    nudged = {k: v.copy() for k, v in ref.items()}
    nudged["inner.torque"][-1, 2, 1] *= 1.0 + 1e-10
    assert any("inner.torque" in p for p in compare(nudged, ref))
    tiny = {k: v.copy() for k, v in ref.items()}
    tiny["inner.torque"][-1, 2, 1] *= 1.0 + 1e-14
    assert compare(tiny, ref) == [] and compare(tiny, ref, exact=True) != []
    flipped = {k: v.copy() for k, v in ref.items()}
    flipped["outer.branch"][3, 0] += 1
    assert any("outer.branch" in p for p in compare(flipped, ref))


# --- the run log: the cached message building gives the bytes of building every message from scratch ------
def _cdr_payload(t: float, values: list) -> bytes:
    """A CDR payload built plainly: the little-endian header, t, then every value's 8-byte words in order."""
    words = [struct.pack("<d", t)]
    for v in values:
        a = np.asarray(v)
        words.append(a.astype("<i8" if a.dtype.kind in "iub" else "<f8").tobytes())
    return b"\x00\x01\x00\x00" + b"".join(words)


def _reference_vehicle_messages(comp, names: list[str], t: float) -> list[bytes]:
    """``/vehicles/<j>`` payloads built plainly: t, then each internal's row (per-agent scalars as numbers)."""
    return [_cdr_payload(t, [comp.outputs[name][j] for name in names]) for j in range(comp.outputs[names[0]].shape[0])]


def _reference_scene_messages(log, trails: list[list[dict]], t, positions, quaternions, leader, first) -> list[bytes]:
    """``/scene/static`` (the first update only), ``/tf`` and ``/scene`` payloads of one scene update, every
    entity built from scratch (positions rounded to 0.1 mm, rotations to 1e-6, in the ``ned`` frame)."""
    out, entities = [], []
    if first:
        static = []
        for k, ob in enumerate(log._obstacles, start=1):
            c = ob["center"]
            spheres = [
                foxglove.sphere(c, 2 * ob["body_radius"], (0.35, 0.35, 0.35, 1.0)),
                foxglove.sphere(c, 2 * ob["inner_radius"], (0.9, 0.2, 0.1, 0.25)),
                foxglove.sphere(c, 2 * ob["outer_radius"], (1.0, 0.8, 0.1, 0.10)),
            ]
            static.append(foxglove.entity(t, f"obstacle{k}", spheres=spheres))
        out.append(orjson.dumps({"deletions": [], "entities": static}))
    r4 = lambda p: [round(float(v), 4) for v in p]  # noqa: E731
    lead = r4(leader)
    entities.append(foxglove.entity(t, "leader", spheres=[foxglove.sphere(lead, 0.4, (1.0, 1.0, 1.0, 0.9))]))
    tfs = [
        {
            "timestamp": foxglove.stamp(t),
            "parent_frame_id": "world",
            "child_frame_id": "ned",
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": foxglove.NED_IN_WORLD,
        }
    ]
    for j in range(len(positions)):
        r, g, b = foxglove.PALETTE[j % len(foxglove.PALETTE)]
        p = r4(positions[j])
        trails[j] = (trails[j] + [foxglove.xyz(p)])[-log._trail_length :]
        text = {
            "pose": {
                "position": {"x": p[0], "y": p[1], "z": round(p[2] - 0.5, 4)},
                "orientation": foxglove.IDENTITY_POSE["orientation"],
            },
            "billboard": True,
            "font_size": 14.0,
            "scale_invariant": True,
            "color": {"r": r, "g": g, "b": b, "a": 1.0},
            "text": f"{j + 1}",
        }
        line = {
            "type": 0,
            "pose": foxglove.IDENTITY_POSE,
            "thickness": 2.0,
            "scale_invariant": True,
            "points": list(trails[j]),
            "color": {"r": r, "g": g, "b": b, "a": 0.8},
            "colors": [],
            "indices": [],
        }
        sphere = foxglove.sphere(p, log._vehicle_diameter, (r, g, b, 1.0))
        entities.append(foxglove.entity(t, f"quad{j + 1}", spheres=[sphere], texts=[text], lines=[line]))
        q = [round(float(v), 6) for v in quaternions[j]]
        tfs.append(
            {
                "timestamp": foxglove.stamp(t),
                "parent_frame_id": "ned",
                "child_frame_id": f"quad{j + 1}",
                "translation": foxglove.xyz(p),
                "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
            }
        )
    return out + [orjson.dumps({"transforms": tfs}), orjson.dumps({"deletions": [], "entities": entities})]


def test_log_messages_equal_plainly_built_messages(tmp_path) -> None:
    """Signals, per-vehicle (staged CDR) and scene payloads of ``RunLog`` equal plainly built ones."""
    sc = load_scenario("paper-sim1", ["duration=0.1", "log.trail_length=3"])
    system = build_system(sc)
    master = Master(system)
    master.initialize(0.0)
    comps = system.components
    log = RunLog(tmp_path / "run.mcap", "", {})
    written: list[bytes] = []
    log._write = lambda ch, t, data: written.append(data)
    blocks: list[tuple] = []
    log.writer.add_message_block = lambda ch, times, payloads, seq, prefix=b"": blocks.append(
        (ch, times.copy(), [prefix + bytes(row) for row in payloads], seq)
    )
    for name in system.order:
        log.add_component(comps[name], internals(comps[name], name) if name in ("outer", "inner") else None)
    log.setup_scene(sc["obstacles"], 6, 3, 0.2)
    trails: list[list[dict]] = [[] for _ in range(6)]
    plant, leader = comps["plant"].outputs, comps["leader"].outputs
    positions = plant["position"].copy()
    positions[0, 0] = -0.0  # the label offset must not turn -0.0 into 0.0 differently
    for k in range(5):
        master.step()
        t = master.time
        p = positions if k == 0 else plant["position"]
        written.clear()
        log.log_scene(t, p, plant["quaternion"], leader["leader_position"])
        assert written == _reference_scene_messages(
            log, trails, t, p, plant["quaternion"], leader["leader_position"], k == 0
        ), k
        for name in ("outer", "inner"):
            blocks.clear()
            log.log_vehicles(comps[name], t)
            log.write_staged()
            got = [bytes(row) for _ch, _times, payloads, _seq in blocks for row in payloads]
            assert got == _reference_vehicle_messages(comps[name], internals(comps[name], name), t), (k, name)
        blocks.clear()
        log.log_signals("outer", t)
        log.write_staged()
        outs = [comps["outer"].outputs[v.name] for v in comps["outer"].variables if v.causality == "output"]
        ((_ch, times, payloads, seq),) = blocks
        assert [bytes(row) for row in payloads] == [_cdr_payload(t, outs)]
        assert times.tolist() == [round(t * 1e9)] and seq == k  # the channel's own message counter
    blocks.clear()
    log.finish("completed", "", master.time)


if __name__ == "__main__":
    regenerate()


def test_kernels_that_cannot_load_fall_back_or_fail_in_one_line(monkeypatch, capsys) -> None:
    """numba unable to place its cache (read-only site-packages and home): ``auto`` numpy, ``1`` a clear error."""

    def cannot_cache():
        raise RuntimeError("cannot cache function '_sign': no locator available for file 'jit_kernels.py'")

    monkeypatch.setattr(jit, "_import_kernels", cannot_cache)
    monkeypatch.setenv("QUADFLEET_NUMBA", "auto")
    jit.reset()
    assert jit.kernels() is None and jit.describe() == "numpy"
    assert capsys.readouterr().err.count("numba kernels cannot be used") == 1  # said once
    monkeypatch.setenv("QUADFLEET_NUMBA", "1")
    jit.reset()
    with pytest.raises(jit.KernelsUnavailable, match="QUADFLEET_NUMBA.*no locator") as info:
        jit.kernels()
    assert isinstance(info.value, ScenarioError) and isinstance(info.value, ImportError)
    jit.reset()
