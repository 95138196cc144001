"""Exported FMUs in hosts other than quadfleet: a C program, fmpy processes, failed instantiations, a bare runtime.

What an FMU user outside Python sees:

* the library has no undefined ``Py*`` symbol and no dependency on libpython, and exports the whole FMI
  API of its version;
* a C host (``tests/fmi_host.c``, compiled once per session with the system compiler) loads every
  exported FMU, runs 1 s, frees it, unloads the library and exits 0 with the native component's numbers;
  under valgrind (one short case) without an invalid memory access;
* 20 ``fmpy simulate`` processes per plant FMU, each with another environment, all exit 0;
* five failed instantiations and then a good one in one process: the good one runs, the process exits 0;
* in a virtual environment with only the declared runtime (numpy; no quadfleet, no numba, no scipy) the
  FMUs run and give the native numbers; in one without numpy instantiation fails with one error line
  naming numpy;
* status codes: a rejected parameter and a non-finite input are fmi2Error / fmi3Error with the parameter
  (or input) and value in the log, never Fatal and never OK;
* the model descriptions: every unit once, SI base units where they exist, the same capability flags in
  FMI 2.0 and 3.0, the runtime declared (annotation, ``resources/quadfleet_runtime.json``, documentation),
  no shipped sources; every third-party import of the bundled code is declared.
"""

from __future__ import annotations

import ast
import concurrent.futures
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest

from quadfleet.components import kernel
from quadfleet.fmus import adapter, boot
from quadfleet.fmus.build import COMPONENTS, RUNTIME_PACKAGES, build_fmu, component_class, role_of
from quadfleet.fmus.library import fmi_headers, platform_folder

REPO = Path(__file__).resolve().parents[1]
H = 0.001
ALL = [(c, v) for c in COMPONENTS for v in (2, 3)]


def host_env(**extra: str) -> dict[str, str]:
    """The environment of a host process: this one's, numpy step path, no Python path of ours."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["QUADFLEET_NUMBA"] = "0"
    env.update(extra)
    return env


@pytest.fixture(scope="session")
def c_host() -> Path:
    """tests/fmi_host.c compiled with the system compiler (once: cached in build/ by its content hash)."""
    cc = shutil.which(os.environ.get("CC") or "cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler (cc or gcc) on this machine: the native-host tests compile a C program")
    source = Path(__file__).with_name("fmi_host.c")
    key = hashlib.sha256(source.read_bytes() + str(fmi_headers()).encode()).hexdigest()[:12]
    target = REPO / "build" / "fmi-host" / f"fmi_host-{key}"
    if not target.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}")
        res = subprocess.run(
            [
                cc,
                "-std=c11",
                "-O1",
                "-g",
                "-Wall",
                "-Wextra",
                f"-I{fmi_headers()}",
                str(source),
                "-o",
                str(tmp),
                "-ldl",
            ],
            capture_output=True,
            text=True,
        )
        assert res.returncode == 0, res.stderr
        os.replace(tmp, target)
    return target


@pytest.fixture(scope="session")
def unpacked(tmp_path_factory):
    """(FMU path, unpacked folder) of the default export of a component, unpacked once per session."""
    root = tmp_path_factory.mktemp("unpacked")
    memo: dict = {}

    def get(component: str, version: int, **export):
        key = (component, version, tuple(sorted(export.items())))
        if key not in memo:
            path = build_fmu(component, version, **export)
            folder = root / f"{component}_{version}_{len(memo)}"
            fmpy.extract(str(path), str(folder))
            memo[key] = (path, folder)
        return memo[key]

    return get


def _reads(md, version: int) -> tuple[list[str], dict[str, tuple]]:
    """The host's READ arguments for every Real output, and how to put the printed values back together."""
    if version == 3:
        outs = [v for v in md.modelVariables if v.causality == "output" and v.type == "Float64"]
        args = [f"{v.valueReference}:{int(np.prod([int(s) for s in v.shape or ()]) or 1)}" for v in outs]
        return args, {str(v.valueReference): (v.name, tuple(int(s) for s in v.shape or ())) for v in outs}
    outs = [v for v in md.modelVariables if v.causality == "output" and v.type == "Real"]
    refs = [v.valueReference for v in outs]
    assert refs == list(range(refs[0], refs[-1] + 1))  # one block
    return [f"{refs[0]}-{refs[-1]}"], {str(v.valueReference): (v.name, ()) for v in outs}


def run_c_host(host: Path, fmu: Path, folder: Path, stop: float, env: dict, extra=(), wrapper=(), timeout=300):
    """Run the C host on an unpacked FMU; return (completed process, {output name: value array})."""
    md = fmpy.read_model_description(str(fmu))
    version = int(md.fmiVersion[0])
    reads, names = _reads(md, version)
    cmd = [*wrapper, str(host), str(version), str(folder), md.coSimulation.modelIdentifier, md.guid, repr(stop)]
    cmd += [repr(H), *extra, *reads]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    values: dict[str, list[float]] = {}
    for line in res.stdout.splitlines():
        vr, *numbers = line.split()
        name, _ = names[vr]
        values[name] = [float(x) for x in numbers]
    return res, values


_NATIVE_SCRIPT = """
import sys, numpy as np
from quadfleet.fmus.build import component_class, role_of
component, steps, h, out = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
comp = component_class(component)(role_of(component), {})
comp.enter_initialization_mode(0.0)
comp.exit_initialization_mode()
for k in range(steps):
    comp.do_step(k * h, h)
np.savez(out, **{k: v for k, v in comp.outputs.items() if v.dtype == np.float64})
"""


def native_outputs(component: str, steps: int, numpy_path: bool = True) -> dict[str, np.ndarray]:
    """The native component run as the host runs the FMU: default parameters, start-value inputs, fixed h.

    ``numpy_path``: on the numpy path, as the hosts of these tests run the FMU (``host_env``); the step
    path is fixed per process, so a compiled test process runs it in a child process.
    """
    if numpy_path == kernel.COMPILED:
        with tempfile.TemporaryDirectory() as folder:
            out = os.path.join(folder, "native.npz")
            env = dict(os.environ, QUADFLEET_NUMBA="0" if numpy_path else "1")
            argv = [sys.executable, "-c", _NATIVE_SCRIPT, component, str(steps), repr(H), out]
            subprocess.run(argv, env=env, check=True, capture_output=True)
            with np.load(out) as f:
                return {k: f[k] for k in f.files}
    comp = component_class(component)(role_of(component), {})
    comp.enter_initialization_mode(0.0)
    comp.exit_initialization_mode()
    for k in range(steps):
        comp.do_step(k * H, H)
    return {k: v for k, v in comp.outputs.items() if v.dtype == np.float64}


def _as_arrays(values: dict[str, list[float]], version: int) -> dict[str, np.ndarray]:
    if version == 3:
        return {k: np.array(v) for k, v in values.items()}
    grouped: dict[str, list[float]] = {}
    for name, v in values.items():  # FMI 2.0 scalars, in value-reference (C) order
        grouped.setdefault(name.split("[", 1)[0], []).extend(v)
    return {k: np.array(v) for k, v in grouped.items()}


# --- the library ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("version", [2, 3])
def test_library_needs_nothing_from_the_host(unpacked, version):
    """No undefined Py* symbol, libpython not linked (it is found or loaded at run time), whole API exported."""
    nm, readelf = shutil.which("nm"), shutil.which("readelf")
    if nm is None or readelf is None:
        pytest.skip("binutils (nm, readelf) not installed")
    _, folder = unpacked("leader", version)
    lib = folder / "binaries" / platform_folder(version) / "quadfleet_leader.so"
    undefined = subprocess.run([nm, "-D", "--undefined-only", str(lib)], capture_output=True, text=True).stdout
    assert not re.findall(r"\b_?Py\w+", undefined)
    needed = subprocess.run([readelf, "-d", str(lib)], capture_output=True, text=True).stdout
    assert "libpython" not in needed and "NODELETE" in needed  # -z nodelete: never unmapped under Python
    exported = set(
        subprocess.run([nm, "-D", "--defined-only", str(lib)], capture_output=True, text=True).stdout.split()
    )
    header = (fmi_headers() / f"fmi{version}Functions.h").read_text()
    declared = set(re.findall(rf"FMI{version}_Export\s+fmi{version}\w+TYPE\s+(fmi{version}\w+);", header))
    if version == 2:  # a co-simulation FMU: the common and co-simulation functions
        model_exchange = {"fmi2EnterEventMode", "fmi2NewDiscreteStates", "fmi2EnterContinuousTimeMode",
                          "fmi2CompletedIntegratorStep", "fmi2SetTime", "fmi2SetContinuousStates",
                          "fmi2GetDerivatives", "fmi2GetEventIndicators", "fmi2GetContinuousStates",
                          "fmi2GetNominalsOfContinuousStates"}  # fmt: skip
        declared -= model_exchange
    assert len(declared) > 30 and declared <= exported, sorted(declared - exported)


# --- a native host -------------------------------------------------------------------------------------
@pytest.mark.parametrize("component,version", ALL)
def test_c_host_runs_every_fmu_with_the_native_numbers(c_host, unpacked, component, version):
    fmu, folder = unpacked(component, version)
    res, values = run_c_host(c_host, fmu, folder, 1.0, host_env(), extra=["--repeat", "2"])
    assert res.returncode == 0, res.stderr[-2000:]
    got = _as_arrays(values, version)
    want = native_outputs(component, 1000)
    assert set(got) == set(want)
    for name, value in want.items():
        assert np.array_equal(got[name], value.ravel(), equal_nan=True), name  # bit for bit


def test_c_host_runs_the_numba_kernels_too(c_host, unpacked):
    """With numba in the recorded environment the FMU computes what the native kernels compute."""
    pytest.importorskip("numba")
    fmu, folder = unpacked("plant", 3)
    res, values = run_c_host(c_host, fmu, folder, 0.2, host_env(QUADFLEET_NUMBA="1"))
    assert res.returncode == 0, res.stderr[-2000:]
    want = native_outputs("plant", 200, numpy_path=False)
    for name, value in want.items():
        assert np.array_equal(np.array(values[name]), value.ravel()), name


VALGRIND_SUPPRESSIONS = """
{
   glibc-dynamic-loader-strncmp-reads-beyond-an-rpath-string
   Memcheck:Addr8
   fun:strncmp
   fun:is_dst
   ...
}
"""


def test_c_host_under_valgrind(c_host, unpacked, tmp_path):
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        pytest.skip("valgrind not installed")
    fmu, folder = unpacked("plant", 2)
    supp = tmp_path / "loader.supp"
    supp.write_text(VALGRIND_SUPPRESSIONS)
    log = tmp_path / "valgrind.log"
    wrapper = [valgrind, f"--suppressions={supp}", f"--log-file={log}", "--error-limit=no"]
    env = host_env(PYTHONMALLOC="malloc")  # (pymalloc's arenas confuse memcheck)
    res, values = run_c_host(c_host, fmu, folder, 0.01, env, wrapper=wrapper, timeout=900)
    text = log.read_text()
    assert res.returncode == 0, res.stderr[-2000:]
    assert len(values["position[1,1]"]) == 1
    # invalid accesses: reads or writes outside a block, double or mismatched frees, use of freed memory
    bad = re.findall(r"Invalid (?:read|write|free)|Mismatched free|free'd", text)
    assert not bad, text[:5000]


# --- Python hosts: many processes, failed instantiations -----------------------------------------------
def _varied_environment(k: int) -> dict[str, str]:
    """The k-th environment: this one's, with a padding variable of 13 k characters placed first (odd k) or
    last (even k), and the numpy step path for k not divisible by 3. (An exit-time use-after-free in an FMU
    library crashes a process or not depending on its environment, so the processes vary it.)"""
    base = {a: b for a, b in os.environ.items() if a not in ("PYTHONPATH", "PYTHONHOME", "QUADFLEET_NUMBA")}
    pad = {"QF_PAD": "y" * (13 * k)}
    env = {**pad, **base} if k % 2 else {**base, **pad}
    if k % 3:
        env["QUADFLEET_NUMBA"] = "0"
    return env


def test_twenty_fmpy_simulate_processes_per_plant_fmu_exit_cleanly(tmp_path):
    def simulate(version: int, k: int) -> tuple[int, str, str]:
        fmu = build_fmu("plant", version)
        out = tmp_path / f"plant{version}_{k}.csv"
        stop = k % 3 + 1
        cmd = [
            sys.executable,
            "-m",
            "fmpy.cli",
            "simulate",
            str(fmu),
            "--stop-time",
            str(stop),
            "--output-file",
            str(out),
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, env=_varied_environment(k), timeout=300, cwd=tmp_path)
        last = out.read_text().strip().splitlines()[-1] if out.exists() else ""
        return res.returncode, last, res.stderr[-500:]

    jobs = [(v, k) for v in (2, 3) for k in range(1, 21)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda job: simulate(*job), jobs))
    failed = [(v, k, rc, err) for (v, k), (rc, _, err) in zip(jobs, results) if rc != 0]
    assert not failed, failed[:3]
    for (_, k), (_, last, _) in zip(jobs, results):
        assert float(last.split(",")[0]) == pytest.approx(k % 3 + 1)  # ran to the stop time


FAILED_THEN_GOOD = textwrap.dedent(
    """
    import json, os, shutil, sys
    import fmpy, fmpy.fmi2, fmpy.fmi3
    path, version, work = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    md = fmpy.read_model_description(path)
    good = os.path.join(work, "good")
    fmpy.extract(path, good)
    cls = fmpy.fmi2.FMU2Slave if version == 2 else fmpy.fmi3.FMU3Slave
    ident = md.coSimulation.modelIdentifier

    def damaged(name, edit):
        folder = os.path.join(work, name)
        shutil.copytree(good, folder)
        edit(os.path.join(folder, "resources"))
        return folder

    def empty(res):
        shutil.rmtree(res); os.mkdir(res)

    def config(res):
        p = os.path.join(res, "quadfleet_fmu.json"); c = json.load(open(p)); c["format"] = 99
        json.dump(c, open(p, "w"))

    def runtime(requirement):
        def edit(res):
            p = os.path.join(res, "quadfleet_runtime.json")
            r = json.load(open(p)) if os.path.exists(p) else {"format": 1, "packages": []}
            r["packages"].append(requirement); json.dump(r, open(p, "w"))
        return edit

    cases = [
        ("empty resources", damaged("empty", empty), md.guid),
        ("wrong token", good, "{00000000-0000-0000-0000-000000000000}"),
        ("damaged config", damaged("config", config), md.guid),
        ("numpy too old", damaged("old", runtime({"name": "numpy", "requires": ">=99"})), md.guid),
        ("missing package", damaged("missing", runtime({"name": "quadfleet-no-such-package",
                                                       "module": "quadfleet_no_such_package",
                                                       "requires": ">=1"})), md.guid),
    ]
    messages, failed = [], 0
    for label, folder, token in cases:
        fmu = cls(guid=token, unzipDirectory=folder, modelIdentifier=ident, instanceName="bad")
        log = []
        try:
            if version == 2:
                fmu.instantiate(loggingOn=False)
            else:
                fmu.instantiate(logMessage=lambda env, st, cat, msg: log.append(msg.decode()))
        except Exception:
            failed += 1
        messages.append([label, log])
    fmu = cls(guid=md.guid, unzipDirectory=good, modelIdentifier=ident, instanceName="good")
    fmu.instantiate()
    if version == 2:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=0.0)
    fmu.exitInitializationMode()
    for k in range(100):
        fmu.doStep(k * 0.001, 0.001)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    z = fmu.getReal([vr["position[2,3]"]]) if version == 2 else fmu.getFloat64([vr["position"]], 18)[5:6]
    fmu.terminate()
    fmu.freeInstance()
    fmu.freeLibrary()
    print(json.dumps({"failed": failed, "messages": messages, "z": z[0]}), flush=True)
    """
)


@pytest.mark.parametrize("version", [2, 3])
def test_five_failed_instantiations_then_a_good_one(tmp_path, version):
    script = tmp_path / "failed.py"
    script.write_text(FAILED_THEN_GOOD)
    fmu = build_fmu("plant", version)
    res = subprocess.run(
        [sys.executable, str(script), str(fmu), str(version), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        env=host_env(),
    )
    assert res.returncode == 0, res.stderr[-3000:]  # (before: FMI 2.0 segfault at exit, FMI 3.0 hang)
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["failed"] == 5
    native = native_outputs("plant", 100)
    assert out["z"] == native["position"][1, 2]
    if version == 3:  # (fmpy prints the FMI 2.0 messages itself)
        log = dict(out["messages"])
        assert all(len(lines) == 1 for lines in log.values()), log  # one line each
        assert "cannot read" in log["empty resources"][0] and "quadfleet_boot.py" in log["empty resources"][0]
        assert "instantiation token" in log["wrong token"][0]
        assert "quadfleet_fmu.json has format 99, expected 2" in log["damaged config"][0]
        assert "numpy >=99" in log["numpy too old"][0]
        assert "quadfleet-no-such-package >=1, which is not installed" in log["missing package"][0]
    else:
        for text in ("instantiation token", "numpy >=99", "quadfleet_boot.py", "has format 99", "no-such-package"):
            assert text in res.stdout, text


# --- the declared runtime ---------------------------------------------------------------------------------
def _venv(folder: Path, packages: list[str]) -> Path:
    """A virtual environment with ``packages`` (pip, from the configured index); its python."""
    python = folder / "bin" / "python"
    done = folder / ".complete"
    if done.is_file():
        return python
    shutil.rmtree(folder, ignore_errors=True)
    tmp = folder.with_name(f".{folder.name}.{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    base = getattr(sys, "_base_executable", sys.executable)
    res = subprocess.run(
        [base, "-m", "venv", *([] if packages else ["--without-pip"]), str(tmp)], capture_output=True, text=True
    )
    if res.returncode != 0:
        pytest.skip(f"cannot make a virtual environment: {res.stderr.strip()[-300:]}")
    if packages:
        res = subprocess.run(
            [str(tmp / "bin" / "python"), "-m", "pip", "install", "--quiet", *packages],
            capture_output=True,
            text=True,
            timeout=900,
        )
        if res.returncode != 0:
            shutil.rmtree(tmp, ignore_errors=True)
            pytest.skip(
                f"cannot install {' '.join(packages)} into a fresh virtual environment: {res.stderr.strip()[-300:]}"
            )
    # the venv's scripts name their folder: move, then fix nothing (only bin/python is used, by path)
    try:
        os.rename(tmp, folder)
    except OSError:  # made concurrently by another worker
        shutil.rmtree(tmp, ignore_errors=True)
    (folder / ".complete").write_text("")
    return python


@pytest.fixture(scope="session")
def runtime_venv() -> Path:
    """The python of a virtual environment with the declared runtime only: the required packages, at this
    environment's versions (built once, kept in build/)."""
    required = [
        f"{name}=={__import__(module).__version__}" for name, module, _, optional, _ in RUNTIME_PACKAGES if not optional
    ]
    key = hashlib.sha256(" ".join([sys.version, *required]).encode()).hexdigest()[:12]
    return _venv(REPO / "build" / "venvs" / f"runtime-{key}", required)


@pytest.fixture(scope="session")
def bare_venv() -> Path:
    key = hashlib.sha256(sys.version.encode()).hexdigest()[:12]
    return _venv(REPO / "build" / "venvs" / f"bare-{key}", [])


@pytest.mark.parametrize("component,version", [("plant", 2), ("outer_aftntsc", 3), ("inner_ftc", 2), ("leader", 3)])
def test_fmu_runs_in_an_environment_with_only_its_declared_runtime(c_host, unpacked, runtime_venv, component, version):
    probe = subprocess.run(
        [str(runtime_venv), "-c", "import importlib.util as u; print([u.find_spec(m) is None for m in "
         "('quadfleet', 'numba', 'scipy', 'fmpy')])"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert probe.stdout.strip() == "[True, True, True, True]", probe  # nothing but the declared runtime
    fmu, folder = unpacked(component, version)
    env = host_env(QUADFLEET_FMU_PYTHON=str(runtime_venv))
    env.pop("QUADFLEET_NUMBA")  # (auto: numba is not there, so the numpy path)
    res, values = run_c_host(c_host, fmu, folder, 1.0, env)
    assert res.returncode == 0, res.stderr[-2000:]
    got = _as_arrays(values, version)
    for name, value in native_outputs(component, 1000).items():
        assert np.array_equal(got[name], value.ravel()), name


def test_a_missing_required_package_is_one_error_line(c_host, unpacked, bare_venv):
    fmu, folder = unpacked("plant", 3)
    res, values = run_c_host(c_host, fmu, folder, 0.01, host_env(QUADFLEET_FMU_PYTHON=str(bare_venv)))
    assert res.returncode == 1 and values == {}
    errors = [line for line in res.stderr.splitlines() if line.startswith("[fmi3 status=3")]
    assert len(errors) == 1, res.stderr
    assert "needs the Python package numpy >=1.24, which is not installed in the Python environment of" in errors[0]
    assert str(bare_venv) in errors[0]


def _guarded(tree: ast.AST) -> set[int]:
    """ids of import nodes inside ``try: ... except ImportError`` (they have a fallback: not a need)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try):
            caught = {getattr(h.type, "id", None) for h in node.handlers}
            if caught & {"ImportError", "ModuleNotFoundError"}:
                out |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    return out


def test_every_third_party_import_of_the_bundled_code_is_declared(unpacked):
    _, folder = unpacked("leader", 3)
    declared = {module for _, module, _, _, _ in RUNTIME_PACKAGES}
    found: dict[str, set[str]] = {}
    for path in sorted((folder / "resources" / "quadfleet").rglob("*.py")):
        tree = ast.parse(path.read_text())
        guarded = _guarded(tree)
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                top = name.split(".")[0]
                if top != "quadfleet" and top not in sys.stdlib_module_names and id(node) not in guarded:
                    found.setdefault(top, set()).add(path.name)
    assert "numpy" in found
    assert set(found) <= declared, {k: v for k, v in found.items() if k not in declared}
    runtime = json.loads((folder / "resources" / adapter.RUNTIME_FILE).read_text())
    required = [p["name"] for p in runtime["packages"] if not p["optional"]]
    assert required == ["numpy"] and runtime["python"]["requires"] == ">=3.10"
    assert boot.CONFIG_FORMAT == adapter.CONFIG_FORMAT


# --- status codes ----------------------------------------------------------------------------------------
def _instantiate(fmu: Path, log: list):
    import fmpy.fmi2
    import fmpy.fmi3

    md = fmpy.read_model_description(str(fmu))
    folder = fmpy.extract(str(fmu))
    version = int(md.fmiVersion[0])
    cls = fmpy.fmi2.FMU2Slave if version == 2 else fmpy.fmi3.FMU3Slave
    inst = cls(guid=md.guid, unzipDirectory=folder, modelIdentifier=md.coSimulation.modelIdentifier, instanceName="x")
    if version == 2:
        import fmpy.fmi2 as f2

        def on_log(env, name, status, category, message):
            log.append((int(status), (message or b"").decode()))

        callbacks = f2.fmi2CallbackFunctions()
        callbacks.logger = f2.fmi2CallbackLoggerTYPE(on_log)
        callbacks.allocateMemory = f2.fmi2CallbackAllocateMemoryTYPE(f2.calloc)
        callbacks.freeMemory = f2.fmi2CallbackFreeMemoryTYPE(f2.free)
        inst._callbacks_keep = callbacks
        inst.instantiate(callbacks=callbacks)
    else:
        inst.instantiate(logMessage=lambda env, st, cat, msg: log.append((int(st), msg.decode())))
    return inst, {v.name: v.valueReference for v in md.modelVariables}, version, folder


@pytest.mark.parametrize("version", [2, 3])
def test_a_rejected_parameter_is_an_error_naming_it(version):
    from fmpy.fmi1 import FMICallException

    log: list = []
    fmu, vr, _, folder = _instantiate(build_fmu("plant", version), log)
    try:
        if version == 2:
            fmu.setReal([vr["mass[3]"]], [-2.0])
            fmu.setupExperiment(startTime=0.0)
        else:
            fmu.setFloat64([vr["mass"]], [1.0, 1.0, -2.0, 1.0, 1.0, 1.0])
        with pytest.raises(FMICallException) as exc:
            fmu.enterInitializationMode() if version == 2 else fmu.enterInitializationMode(startTime=0.0)
        assert exc.value.status == 3  # Error, not Fatal (4): the instance, and the process, stay usable
        assert log[0] == (3, "x: ScenarioError: x.mass = [1.0, 1.0, -2.0, 1.0, 1.0, 1.0]: every entry must be > 0.0")
        report = adapter.parse_reports(log[1][1])[0]
        assert (report["field"], report["value"]) == ("x.mass", [1.0, 1.0, -2.0, 1.0, 1.0, 1.0])
        # the same instance takes a good value and runs
        if version == 2:
            fmu.setReal([vr["mass[3]"]], [1.0])
            fmu.enterInitializationMode()
        else:
            fmu.setFloat64([vr["mass"]], [1.0] * 6)
            fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()
        fmu.doStep(0.0, H)
        fmu.terminate()
    finally:
        fmu.freeInstance()
        shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.parametrize("version", [2, 3])
def test_a_non_finite_input_is_an_error_naming_it_and_the_step_is_not_taken(version):
    from fmpy.fmi1 import FMICallException

    log: list = []
    fmu, vr, _, folder = _instantiate(build_fmu("outer_aftntsc", version), log)
    names = [f"position[{i},{j}]" for i in range(1, 7) for j in range(1, 4)]
    try:
        if version == 2:
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            get = lambda: np.array(
                fmu.getReal([vr[f"thrust_vector[{i},{j}]"] for i in range(1, 7) for j in range(1, 4)])
            )
            p = np.array(fmu.getReal([vr[n] for n in names]))
        else:
            fmu.enterInitializationMode(startTime=0.0)
            get = lambda: np.array(fmu.getFloat64([vr["thrust_vector"]], 18))
            p = np.array(fmu.getFloat64([vr["position"]], 18))
        fmu.exitInitializationMode()
        fmu.doStep(0.0, H)
        bad = p.copy()
        bad[6] = np.nan

        def set_position(values):
            if version == 2:
                fmu.setReal([vr[n] for n in names], list(values))
            else:
                fmu.setFloat64([vr["position"]], list(values))

        set_position(bad)
        with pytest.raises(FMICallException) as exc:
            fmu.doStep(H, H)
        assert exc.value.status == 3
        assert log[-2] == (3, "x: non-finite input position[3,1] = nan at t = 0.001 s: the step was not taken")
        assert adapter.parse_reports(log[-1][1])[0]["error"] == "NonFiniteInput"
        set_position(p)  # the instance is unchanged: the step can be taken with good inputs
        fmu.doStep(H, H)
        after = get()
    finally:
        fmu.freeInstance()
        shutil.rmtree(folder, ignore_errors=True)
    native = component_class("outer_aftntsc")("x", {})
    native.enter_initialization_mode(0.0)
    native.set_input("position", p.reshape(6, 3))
    native.exit_initialization_mode()
    native.do_step(0.0, H)
    native.do_step(H, H)
    assert np.array_equal(after, native.outputs["thrust_vector"].ravel())


# --- model descriptions -------------------------------------------------------------------------------
@pytest.mark.parametrize("component", ["plant", "outer_aftntsc", "inner_aftntsc"])
def test_model_descriptions_are_clean_and_agree(unpacked, component):
    from xml.etree import ElementTree as ET

    roots = {}
    for version in (2, 3):
        fmu, folder = unpacked(component, version)
        root = ET.parse(folder / "modelDescription.xml").getroot()
        roots[version] = root
        units = [u.get("name") for u in root.iter("Unit")]
        assert len(units) == len(set(units)), units  # each unit once
        for u in root.iter("Unit"):
            has_base = u.find("BaseUnit") is not None
            assert has_base == (adapter.base_unit_attributes(u.get("name")) is not None), u.get("name")
        with zipfile.ZipFile(fmu) as zf:
            names = zf.namelist()
        assert not [n for n in names if n.startswith("sources/")] and "documentation/index.html" in names
        annotation = root.find(".//Runtime")
        assert annotation is not None and annotation.find("Package[@name='numpy']").get("optional") == "false"
    co2, co3 = roots[2].find("CoSimulation").attrib, roots[3].find("CoSimulation").attrib
    same = [
        ("needsExecutionTool", "needsExecutionTool"),
        ("canHandleVariableCommunicationStepSize", "canHandleVariableCommunicationStepSize"),
        ("canBeInstantiatedOnlyOncePerProcess", "canBeInstantiatedOnlyOncePerProcess"),
        ("canGetAndSetFMUstate", "canGetAndSetFMUState"),
        ("canSerializeFMUstate", "canSerializeFMUState"),
        ("providesDirectionalDerivative", "providesDirectionalDerivatives"),
        ("maxOutputDerivativeOrder", "maxOutputDerivativeOrder"),
    ]
    for a, b in same:
        assert co2[a] == co3[b], (a, co2[a], co3[b])
    assert co2["canHandleVariableCommunicationStepSize"] == "true"
    if component == "outer_aftntsc":  # the gain units: with base units where SI has them
        units = {u.get("name"): u.find("BaseUnit") for u in roots[3].iter("Unit")}
        assert units["1/(m s)"].attrib == {"m": "-1", "s": "-1"} and units["s/m2"].attrib == {"m": "-2", "s": "1"}
        assert units["m^0.5/s"] is None
