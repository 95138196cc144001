"""The first Python an exported quadfleet FMU runs (``resources/quadfleet_boot.py``): its runtime check.

The FMU's library (``fmus/native/qf_core.c``) loads this file by path in whatever interpreter it runs in
(the host's, or the one recorded in ``quadfleet_python.txt``) and calls :func:`instantiate`, which

1. reads the FMU's configuration and its declared runtime (``quadfleet_runtime.json``, written at export:
   the Python version and the packages the bundled code imports, with the versions it was built with);
2. checks the instantiation token (the FMU's GUID) and the runtime: the interpreter's implementation and
   version, each required package installed at a version the declaration allows (optional ones: a
   warning when present at an older version);
3. only then loads the adapter (``quadfleet_adapter.py``, which imports numpy) and creates the slave.

It returns ``(1, slave)``, or ``(0, message)`` with one line naming what is missing or wrong, which the
library logs with ``fmi2Error`` / ``fmi3Error`` before ``fmi2Instantiate`` / ``fmi3InstantiateCoSimulation``
returns NULL. Standard library only, so that it can report on any Python 3.6 or later.
"""

import hashlib
import importlib.util
import json
import os
import re
import sys

CONFIG_FILE = "quadfleet_fmu.json"
RUNTIME_FILE = "quadfleet_runtime.json"
ADAPTER_FILE = "quadfleet_adapter.py"
RUNTIME_FORMAT = 1
CONFIG_FORMAT = 2  # (adapter.CONFIG_FORMAT)
_ADAPTERS = {}


def version_tuple(text):
    """(3, 11, 7) for "3.11.7", "3.11.7rc1", "2.4.6.post1"; () if it does not start with a number."""
    m = re.match(r"\s*(\d+(?:\.\d+)*)", str(text))
    return tuple(int(p) for p in m.group(1).split(".")) if m else ()


def satisfies(version, requirement):
    """Does ``version`` meet ``requirement``: comma-separated ``>=``, ``>``, ``<``, ``<=``, ``==`` clauses."""
    have = version_tuple(version)
    for clause in [c.strip() for c in str(requirement).split(",") if c.strip()]:
        m = re.match(r"(>=|<=|==|>|<)\s*(.+)", clause)
        if not m:
            return False
        op, want = m.group(1), version_tuple(m.group(2))
        width = max(len(have), len(want))
        a, b = have + (0,) * (width - len(have)), want + (0,) * (width - len(want))
        ok = {">=": a >= b, "<=": a <= b, "==": a == b, ">": a > b, "<": a < b}[op]
        if not ok:
            return False
    return True


def installed_version(distribution, module):
    """The installed version of ``distribution`` (importable as ``module``), or None if it is not importable."""
    if importlib.util.find_spec(module) is None:
        return None
    try:
        from importlib import metadata

        return metadata.version(distribution)
    except Exception:  # noqa: BLE001 - importable without metadata (a source tree): ask the module
        found = importlib.import_module(module)
        return str(getattr(found, "__version__", "0"))


def check_runtime(runtime):
    """(problem or None, warnings): the running interpreter and packages against the declaration."""
    where = f"the Python environment of {sys.executable or 'this process'} (Python {sys.version.split()[0]})"
    python = runtime.get("python", {})
    impl = python.get("implementation", "cpython")
    if sys.implementation.name != impl:
        return f"needs {impl}, runs in {sys.implementation.name} {where}", []
    version = ".".join(str(v) for v in sys.version_info[:3])
    if not satisfies(version, python.get("requires", "")):
        return f"needs Python {python.get('requires')}, runs in {where}", []
    warnings = []
    for package in runtime.get("packages", []):
        name, module = package["name"], package.get("module", package["name"])
        requires = package.get("requires", "")
        have = installed_version(name, module)
        if package.get("optional"):
            if have is not None and not satisfies(have, requires):
                purpose = package.get("purpose", "")
                warnings.append(f"optional package {name} {have} is older than declared ({requires}; {purpose})")
            continue
        if have is None:
            return f"needs the Python package {name} {requires}, which is not installed in {where}", warnings
        if not satisfies(have, requires):
            return f"needs the Python package {name} {requires}, {where} has {have}", warnings
    return None, warnings


def _read(resources, name):
    path = os.path.join(resources, name)
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except OSError as exc:
        raise RuntimeError(f"cannot read {path} ({exc.strerror})") from None
    except ValueError as exc:
        raise RuntimeError(f"{path} is damaged ({exc})") from None


def load_adapter(resources):
    """``quadfleet_adapter.py`` of this FMU, loaded by path under a name from its content (shared by equal FMUs)."""
    path = os.path.join(resources, ADAPTER_FILE)
    with open(path, "rb") as fh:
        key = "_quadfleet_fmu_adapter_" + hashlib.sha256(fh.read()).hexdigest()[:16]
    if key not in _ADAPTERS:
        module = sys.modules.get(key)
        if module is None:
            spec = importlib.util.spec_from_file_location(key, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[key] = module  # (dataclasses look their module up)
            try:
                spec.loader.exec_module(module)
            except BaseException:
                del sys.modules[key]
                raise
        _ADAPTERS[key] = module
    return _ADAPTERS[key]


def instantiate(resources, name, fmi_version, token, logging_on):
    """``(1, slave)`` or ``(0, one-line message)``; never raises for an expected problem."""
    label = f"quadfleet FMU {name}"
    try:
        config = _read(resources, CONFIG_FILE)
        runtime = _read(resources, RUNTIME_FILE)
    except RuntimeError as exc:
        return 0, f"{label}: {exc}"
    if config.get("format") != CONFIG_FORMAT:
        return 0, f"{label}: {CONFIG_FILE} has format {config.get('format')!r}, expected {CONFIG_FORMAT}"
    if runtime.get("format") != RUNTIME_FORMAT:
        return 0, f"{label}: {RUNTIME_FILE} has format {runtime.get('format')!r}, expected {RUNTIME_FORMAT}"
    if int(config.get("fmi_version", 0)) != int(fmi_version):
        return 0, f"{label}: an FMI {config.get('fmi_version')}.0 FMU, instantiated through FMI {fmi_version}.0"
    if token != config.get("guid"):
        return 0, (
            f"{label}: the instantiation token {token!r} is not this FMU's ({config.get('guid')}): "
            "the model description and the resources differ"
        )
    problem, warnings = check_runtime(runtime)
    if problem:
        return 0, f"{label}: {problem}"
    try:
        adapter = load_adapter(resources)
        messages = [(adapter.WARNING, "logStatusWarning", f"{label}: {w}") for w in warnings]
        return 1, adapter.Slave(resources, name, fmi_version, config, messages)
    except Exception as exc:  # noqa: BLE001 - one line for the host's log
        failure = getattr(exc, "report", None)
        text = str(exc) if failure is None else f"{failure.get('error')}: {failure.get('message')}"
        return 0, f"{label}: {type(exc).__name__}: {text}".replace("\n", " ")
