"""Export quadfleet components as co-simulation FMUs (FMI 2.0 and 3.0) with quadfleet's own FMU library.

:func:`build_fmu` writes an FMU from:

- the model description (``fmus/model_description.py``), derived from the component's variable table;
- the shared library (``fmus/library.py``: ``fmus/native/*.c`` compiled with the system compiler, once
  per source change) as ``binaries/<platform>/<modelIdentifier>.so``;
- ``resources/``: ``quadfleet_boot.py`` (``boot.py``, the runtime check), ``quadfleet_adapter.py``
  (``adapter.py``, the slave), the configuration ``quadfleet_fmu.json``, the declared runtime
  ``quadfleet_runtime.json`` (:data:`RUNTIME_PACKAGES`), the interpreter record ``quadfleet_python.txt``
  (for native hosts) and a copy of every ``.py`` of ``core/`` (but the Python API, :data:`NOT_BUNDLED`)
  as ``quadfleet/`` and of ``components/`` as ``quadfleet/components/``;
- ``documentation/index.html``: the component, its variables and its runtime, for people.

No sources of the library are shipped (it needs the exporting interpreter's headers), so there is no
``buildDescription.xml``. The result goes into a cache folder (default ``build/fmus/`` of the
repository, which git ignores); the file name carries a hash of every input (bundled sources, adapter,
library sources, configuration, interpreter), so a repeated build with unchanged inputs returns the
cached file at once and a changed source can never be served a stale FMU; the default cache keeps the
``KEEP_PER_STEM`` newest builds of each component/version/structure. Builds go to a private temporary
folder first and are renamed into place, so concurrent builds (pytest-xdist) do not collide.

Structural parameters (``n_agents``, ``actuation``, where the component has them) fix the shapes of
the variable table and are constants of the FMU; ``parameters`` optionally gives export-time values
of the others (the FMU's start values, and the shapes of variable-length arrays such as the obstacle
list), e.g. the per-vehicle arrays when ``n_agents`` differs from the defaults' six.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

import quadfleet
import quadfleet.components
from quadfleet.components import registry
from quadfleet.errors import ScenarioError
from quadfleet.fmus import adapter

#: component name -> "module:Class" (the registry's exportable components)
COMPONENTS: dict[str, str] = registry.COMPONENTS
STRUCTURAL = ("n_agents", "actuation")
FMI_VERSIONS = (2, 3)
ACTUATIONS = ("force", "thrust")
_HERE = Path(__file__).resolve().parent
#: files of this package that go into every FMU's resources (source -> name in resources/)
_RESOURCES = {"boot.py": adapter.BOOT_FILE, "adapter.py": adapter.ADAPTER_FILE}

#: The declared runtime: what the bundled code imports beyond the standard library (checked by
#: tests/test_fmu_native.py against the bundled sources). (distribution, import name, requirement,
#: optional, purpose); the versions present at export are recorded next to them.
RUNTIME_PYTHON = ">=3.10"
RUNTIME_PACKAGES = (
    ("numpy", "numpy", ">=1.24", False, "arrays: every component's state and arithmetic"),
    (
        "numba",
        "numba",
        ">=0.60",
        True,
        "accelerator: compiled step kernels, used when installed (QUADFLEET_NUMBA=auto|0|1 as for quadfleet "
        "itself); without it the components run their numpy path",
    ),
    (
        "scipy",
        "scipy",
        ">=1.10",
        True,
        "imported on first use by the code paths that need it (sparse neighbour structures of large fleets, "
        "the thrust-actuation command filter's matrix exponential); such a step without it fails with "
        "fmi2Error/fmi3Error naming scipy",
    ),
)


role_of = registry.role_of
component_class = registry.component_class


def unavailable_components() -> dict[str, str]:
    """Components whose classes do not import, with the reason (a module still being written)."""
    out = {}
    for name in COMPONENTS:
        try:
            component_class(name)
        except Exception as exc:  # noqa: BLE001 - any import-time failure makes it unavailable
            out[name] = f"{type(exc).__name__}: {exc}"
    return out


def available_components() -> list[str]:
    """The components whose classes import."""
    missing = unavailable_components()
    return [name for name in COMPONENTS if name not in missing]


def default_build_dir() -> Path:
    """``$QUADFLEET_FMU_DIR``, else ``build/fmus`` of the source checkout, else ``~/.cache/quadfleet/fmus``."""
    env = os.environ.get("QUADFLEET_FMU_DIR")
    if env:
        return Path(env)
    root = _HERE.parent
    if (root / "pyproject.toml").is_file():
        return root / "build" / "fmus"
    return Path.home() / ".cache" / "quadfleet" / "fmus"


#: files of ``core/`` an FMU does not carry: the Python API (``quadfleet.run``, ``load``, ...) runs whole
#: scenarios and reads logs (mcap, pandas); a component never imports it (``quadfleet.__init__`` only on use)
NOT_BUNDLED = ("api.py",)


def _bundle_sources() -> list[tuple[str, Path]]:
    """(path inside resources, source file) for the bundled package: core/ and components/."""
    core = Path(quadfleet.__file__).resolve().parent
    comps = Path(quadfleet.components.__file__).resolve().parent
    files = [(f"quadfleet/{p.name}", p) for p in sorted(core.glob("*.py")) if p.name not in NOT_BUNDLED]
    files += [(f"quadfleet/components/{p.name}", p) for p in sorted(comps.glob("*.py"))]
    return files


def _installed(module: str) -> str | None:
    try:
        return str(importlib.import_module(module).__version__)
    except Exception:  # noqa: BLE001 - not installed (or broken): recorded as absent
        return None


def runtime_declaration() -> dict:
    """``quadfleet_runtime.json``: the interpreter and packages an FMU needs, and what it was built with."""
    from quadfleet.fmus.library import interpreter_record

    record = interpreter_record()
    return {
        "format": 1,
        "python": {
            "implementation": "cpython",
            "requires": RUNTIME_PYTHON,
            "built_with": ".".join(str(v) for v in sys.version_info[:3]),
            "library": record["library"],
            "executable": record["executable"],
        },
        "packages": [
            {
                "name": name,
                "module": module,
                "requires": requirement,
                "optional": optional,
                "purpose": purpose,
                "built_with": _installed(module),
            }
            for name, module, requirement, optional, purpose in RUNTIME_PACKAGES
        ],
    }


def fmu_config(
    component: str,
    fmi_version: int = 2,
    n_agents: int = 6,
    actuation: str = "force",
    parameters: dict[str, Any] | None = None,
) -> dict:
    """The JSON configuration an FMU carries; validates the arguments and the export-time parameters.

    Raises :class:`ScenarioError` for a bad argument or a parameter the component rejects (named
    ``<role>.<parameter>``, as in a scenario).
    """
    cls = component_class(component)
    if fmi_version not in FMI_VERSIONS:
        raise ScenarioError("fmi_version", fmi_version, "must be 2 or 3")
    if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) or n_agents < 1:
        raise ScenarioError("n_agents", n_agents, "must be an integer >= 1")
    if actuation not in ACTUATIONS:
        raise ScenarioError("actuation", actuation, f"must be one of {', '.join(ACTUATIONS)}")
    role = role_of(component)
    names = {p.name for p in cls.PARAMETERS}
    structural = {k: v for k, v in (("n_agents", int(n_agents)), ("actuation", actuation)) if k in names}
    given = adapter.plain_value(dict(parameters or {}))
    for key in STRUCTURAL:
        if key in given and key in structural and given[key] != structural[key]:
            raise ScenarioError(
                f"{role}.{key}", given[key], f"conflicts with the export argument {key} = {structural[key]!r}"
            )
        given.pop(key, None)
    comp = cls(role, {**given, **structural})  # ScenarioError names role.parameter
    again = cls(role, dict(comp.params))
    for key, value in comp.params.items():
        if not np.array_equal(np.asarray(value, dtype=object), np.asarray(again.params[key], dtype=object)):
            raise RuntimeError(
                f"{cls.__name__}: parameter {key} is not idempotent under validation; it cannot be an FMU parameter"
            )
    # arrays exported with no entries (e.g. no obstacles) have no FMI variable: the importer finds them here
    empty = {
        spec.name: list(np.shape(comp.params[spec.name]))
        for spec in cls.PARAMETERS
        if spec.kind == "array" and np.size(comp.params[spec.name]) == 0
    }
    doc = (cls.__doc__ or cls.__name__).strip().splitlines()[0]
    return {
        "format": adapter.CONFIG_FORMAT,
        "component": component,
        "class": COMPONENTS[component],
        "role": role,
        "kind": cls.KIND,
        "fmi_version": int(fmi_version),
        "model_identifier": f"quadfleet_{component}",
        "description": f"quadfleet {cls.__name__}: {doc}",
        "quadfleet_version": quadfleet.__version__,
        "structural": structural,
        "parameters": given,
        "empty_parameters": empty,
        "feedthrough": bool(cls.FEEDTHROUGH),
        "outputs_at": cls.OUTPUTS_AT,
        # inputs that may stay unconnected (they keep their start value): the importer marks them so
        "optional_inputs": [v.name for v in comp.variables if v.causality == "input" and not v.required],
        "step_size": 0.001,
    }


def source_hash(config: dict) -> str:
    """Hash of the configuration and of every file that goes into the FMU (12 hex digits)."""
    from quadfleet.fmus.library import HEADERS, NATIVE, SOURCES, interpreter_record

    h = hashlib.sha256()
    h.update(json.dumps({k: v for k, v in config.items() if k != "guid"}, sort_keys=True).encode())
    h.update(json.dumps(interpreter_record(), sort_keys=True).encode())
    native = [(f"native/{n}", NATIVE / n) for n in sorted({*SOURCES[config["fmi_version"]], *HEADERS})]
    own = [(name, _HERE / name) for name in (*_RESOURCES, "model_description.py", "library.py")]
    for arcname, path in [*own, *native, *_bundle_sources()]:
        h.update(arcname.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def fmu_guid(config: dict, digest: str) -> str:
    """The FMU's GUID (FMI 2.0) / instantiation token (FMI 3.0): a UUID from its content hash."""
    import uuid

    return "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, f"urn:quadfleet:fmu:{config['model_identifier']}:{digest}")) + "}"


def fmu_file_stem(config: dict) -> str:
    """``quadfleet_<component>_fmi<v>[_n<N>][_<actuation>]``: the cache name without the hash."""
    parts = [config["model_identifier"], f"fmi{config['fmi_version']}"]
    structural = config["structural"]
    if "n_agents" in structural:
        parts.append(f"n{structural['n_agents']}")
    if "actuation" in structural:
        parts.append(structural["actuation"])
    return "_".join(parts)


def fmu_file_name(config: dict, digest: str) -> str:
    return f"{fmu_file_stem(config)}_{digest}.fmu"


#: cached builds kept per file stem in the default cache (older ones are from older sources or values)
KEEP_PER_STEM = 4


def prune_cache(folder: Path, stem: str, keep: int = KEEP_PER_STEM) -> list[Path]:
    """Delete all but the ``keep`` newest cached FMUs named ``<stem>_<12 hex>.fmu``; return the deleted."""
    return keep_newest(folder.glob(f"{stem}_{'?' * 12}.fmu"), keep)


def keep_newest(paths: Iterable[Path], keep: int) -> list[Path]:
    """Delete all but the ``keep`` most recently modified of ``paths`` (files or folders); return the deleted.

    The cache policy of the FMU build cache and of the FMU extraction cache (``cosim/fmu_component.py``).
    """
    ordered = sorted(paths, key=lambda p: p.stat().st_mtime_ns, reverse=True)
    removed = []
    for old in ordered[keep:]:
        try:
            if old.is_dir():
                shutil.rmtree(old)
            else:
                old.unlink()
            removed.append(old)
        except OSError:  # removed concurrently, or a read-only cache
            pass
    return removed


def build_fmu(
    component: str,
    fmi_version: int = 2,
    n_agents: int = 6,
    actuation: str = "force",
    out_dir: str | Path | None = None,
    parameters: dict[str, Any] | None = None,
) -> Path:
    """Build (or find in the cache) the FMU of ``component``; return its path.

    ``component``: one of :data:`COMPONENTS`; ``fmi_version``: 2 or 3; ``n_agents`` / ``actuation``:
    structural parameters, used by the components that have them; ``out_dir``: where the FMU goes
    (default :func:`default_build_dir`); ``parameters``: export-time parameter values (start values of
    the FMU parameters; they also fix the lengths of arrays such as the obstacle list).
    """
    config = fmu_config(component, fmi_version, n_agents, actuation, parameters)
    digest = source_hash(config)
    config["guid"] = fmu_guid(config, digest)
    out = Path(out_dir) if out_dir is not None else default_build_dir()
    target = out / fmu_file_name(config, digest)
    if target.is_file():
        return target
    try:
        out.mkdir(parents=True, exist_ok=True)
        staging = tempfile.TemporaryDirectory(prefix=".build-", dir=out)
    except OSError as exc:
        field = "QUADFLEET_FMU_DIR" if out_dir is None else "out_dir"
        raise ScenarioError(field, str(out), f"cannot build the FMU there ({exc.strerror})") from None
    library_cache = default_build_dir() if out_dir is None else out
    with staging as tmp:
        built = _write_fmu(config, Path(tmp), library_cache)
        os.replace(built, target)
    if out_dir is None:
        prune_cache(out, fmu_file_stem(config))
    return target


def _bundle_files() -> dict[str, bytes]:
    return {arcname: path.read_bytes() for arcname, path in _bundle_sources()}


def _documentation(config: dict, layout: adapter.Layout, runtime: dict) -> str:
    """``documentation/index.html``: what the FMU is, its variables, and the runtime it needs."""
    import html

    rows = []
    for s in layout.slots:
        shape = "x".join(str(n) for n in s.shape) or "scalar"
        rows.append(
            f"<tr><td>{html.escape(s.name)}</td><td>{s.role}</td><td>{s.fmi_type}</td><td>{shape}</td>"
            f"<td>{html.escape(s.unit or '')}</td><td>{html.escape(s.description)}</td></tr>"
        )
    packages = "".join(
        f"<li><b>{p['name']} {html.escape(p['requires'])}</b>{' (optional)' if p['optional'] else ''}: "
        f"{html.escape(p['purpose'])}; built with {p['built_with'] or 'none installed'}</li>"
        for p in runtime["packages"]
    )
    py = runtime["python"]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(config["model_identifier"])}</title></head>
<body>
<h1>{html.escape(config["model_identifier"])} (FMI {config["fmi_version"]}.0 co-simulation)</h1>
<p>{html.escape(config["description"])}</p>
<h2>Runtime</h2>
<p>The model runs in CPython {html.escape(py["requires"])} (built with {py["built_with"]}) with these packages
(also in <code>resources/quadfleet_runtime.json</code> and the model description's runtime annotation):</p>
<ul>{packages}</ul>
<p>In a Python host (fmpy, quadfleet) the FMU runs in the host's interpreter, whose environment must have the
packages above. In any other host the FMU's library loads <code>{html.escape(py["library"] or "(none recorded)")}</code>
and starts it for the environment of <code>{html.escape(py["executable"])}</code>; set
<code>QUADFLEET_FMU_PYTHON</code> (a python executable: its environment) and <code>QUADFLEET_FMU_LIBPYTHON</code>
(its shared library) to use another installation of the same Python version. The runtime is checked when
the FMU is instantiated: a missing piece is one log line with fmi2Error / fmi3Error, and instantiation fails.</p>
<h2>Status codes</h2>
<ul>
<li>A rejected parameter: Error when initialisation is entered, the log names the parameter and its value.</li>
<li>A NaN or infinite input: Error from doStep, the log names the inputs; the step is not taken.</li>
<li>A failing step (divergence, a component error): Error; restore a saved FMU state or reset.</li>
<li>Fatal is never returned: a failed call leaves the instance usable.</li>
</ul>
<h2>Variables</h2>
<table><tr><th>name</th><th>role</th><th>type</th><th>shape</th><th>unit</th><th>description</th></tr>
{"".join(rows)}
</table>
</body></html>
"""


def _write_fmu(config: dict, staging: Path, library_cache: Path) -> Path:
    """Write the FMU of ``config`` into ``staging``; return its path."""
    import zipfile

    from quadfleet.fmus import model_description
    from quadfleet.fmus.library import build_library, interpreter_record, platform_folder

    version = config["fmi_version"]
    cls = component_class(config["component"])
    template = cls(config["role"], {**config["parameters"], **config["structural"]})
    layout = adapter.Layout.from_component(template, config["structural"])
    runtime = runtime_declaration()
    writer = model_description.fmi2_description if version == 2 else model_description.fmi3_description
    md = model_description.to_bytes(writer(config, layout, runtime, config["guid"]))
    record = interpreter_record()
    python_txt = (
        "# quadfleet FMU: the Python this FMU starts when its host is not a Python process\n"
        "# (QUADFLEET_FMU_LIBPYTHON / QUADFLEET_FMU_PYTHON override the library / the environment)\n"
        f"library={record['library']}\nexecutable={record['executable']}\nversion={record['version']}\n"
    )
    library = build_library(version, library_cache)
    files: dict[str, bytes] = {
        "modelDescription.xml": md,
        f"binaries/{platform_folder(version)}/{config['model_identifier']}.so": library.read_bytes(),
        f"resources/{adapter.CONFIG_FILE}": json.dumps(config, indent=2, sort_keys=True).encode(),
        f"resources/{adapter.RUNTIME_FILE}": json.dumps(runtime, indent=2).encode(),
        f"resources/{adapter.PYTHON_FILE}": python_txt.encode(),
        "documentation/index.html": _documentation(config, layout, runtime).encode(),
    }
    for source, name in _RESOURCES.items():
        files[f"resources/{name}"] = (_HERE / source).read_bytes()
    for arcname, data in _bundle_files().items():
        files[f"resources/{arcname}"] = data
    path = staging / f"{config['model_identifier']}.fmu"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for arcname, data in files.items():
            info = zipfile.ZipInfo(arcname, date_time=(2020, 1, 1, 0, 0, 0))
            info.external_attr = (0o755 if arcname.endswith(".so") else 0o644) << 16
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, data)
    return path


def validate(fmu: str | Path) -> list[str]:
    """``fmpy.validate_fmu``: the problems found in the FMU (empty if none)."""
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(fmu)))
