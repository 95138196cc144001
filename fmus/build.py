"""Export quadfleet components as co-simulation FMUs (FMI 2.0 via pythonfmu, FMI 3.0 via pythonfmu3).

:func:`build_fmu` stages the FMU resources (the generic slave script under a unique module name,
``adapter.py`` as ``quadfleet_adapter.py``, the JSON configuration, and a copy of ``core/*.py`` as
``quadfleet/`` and ``components/*.py`` as ``quadfleet/components/``), runs the pythonfmu / pythonfmu3
builder in-process, and moves the result into a cache folder (default ``build/fmus/`` of the
repository, which git ignores). The file name carries a hash of every bundled source file, the
configuration and the builder version, so a repeated build with unchanged inputs returns the cached
file at once and a changed source can never be served a stale FMU; the default cache keeps the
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
_SLAVES = {2: _HERE / "slave2.py", 3: _HERE / "slave3.py"}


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


def _bundle_sources() -> list[tuple[str, Path]]:
    """(path inside resources, source file) for the bundled package: core/ and components/."""
    core = Path(quadfleet.__file__).resolve().parent
    comps = Path(quadfleet.components.__file__).resolve().parent
    files = [(f"quadfleet/{p.name}", p) for p in sorted(core.glob("*.py"))]
    files += [(f"quadfleet/components/{p.name}", p) for p in sorted(comps.glob("*.py"))]
    return files


def _builder_version(fmi_version: int) -> str:
    module = importlib.import_module("pythonfmu" if fmi_version == 2 else "pythonfmu3")
    return f"{module.__name__} {module.__version__}"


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
        "builder": _builder_version(fmi_version),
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
    h = hashlib.sha256()
    h.update(json.dumps(config, sort_keys=True).encode())
    slave = _SLAVES[config["fmi_version"]]
    for arcname, path in [("slave", slave), ("adapter", _HERE / "adapter.py"), *_bundle_sources()]:
        h.update(arcname.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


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

    ``component``: one of :data:`COMPONENTS`; ``fmi_version``: 2 (pythonfmu) or 3 (pythonfmu3);
    ``n_agents`` / ``actuation``: structural parameters, used by the components that have them;
    ``out_dir``: where the FMU goes (default :func:`default_build_dir`); ``parameters``: export-time
    parameter values (start values of the FMU parameters; they also fix the lengths of arrays such as
    the obstacle list).
    """
    config = fmu_config(component, fmi_version, n_agents, actuation, parameters)
    digest = source_hash(config)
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
    with staging as tmp:
        built = _run_builder(config, digest, Path(tmp))
        os.replace(built, target)
    if out_dir is None:
        prune_cache(out, fmu_file_stem(config))
    return target


def _stage(config: dict, digest: str, staging: Path) -> tuple[Path, list[Path]]:
    """Write the slave script and the project files; return (script, project files)."""
    src = staging / "src"
    (src / "quadfleet" / "components").mkdir(parents=True)
    module = f"quadfleet_{config['component']}_fmi{config['fmi_version']}_{digest}"
    script = src / f"{module}.py"
    shutil.copyfile(_SLAVES[config["fmi_version"]], script)
    shutil.copyfile(_HERE / "adapter.py", src / adapter.ADAPTER_FILE)
    (src / adapter.CONFIG_FILE).write_text(json.dumps(config, indent=2, sort_keys=True), encoding="utf-8")
    for arcname, path in _bundle_sources():
        shutil.copyfile(path, src / arcname)
    return script, [src / "quadfleet", src / adapter.ADAPTER_FILE, src / adapter.CONFIG_FILE]


def _run_builder(config: dict, digest: str, staging: Path) -> Path:
    """Run the pythonfmu(3) builder in-process and undo its ``sys.path`` / ``sys.modules`` side effects."""
    script, project = _stage(config, digest, staging)
    dest = staging / "out"
    dest.mkdir()
    path_before = list(sys.path)
    try:
        if config["fmi_version"] == 2:
            from pythonfmu.builder import FmuBuilder

            return Path(
                FmuBuilder.build_FMU(
                    script,
                    dest=dest / f"{config['model_identifier']}.fmu",
                    project_files=project,
                    canGetAndSetFMUstate=True,
                )
            )
        from pythonfmu3.builder import FmuBuilder as Fmu3Builder

        return Path(Fmu3Builder.build_FMU(script, dest=dest, project_files=project, canGetAndSetFMUState=True))
    finally:
        sys.path[:] = path_before
        sys.modules.pop(script.stem, None)


def validate(fmu: str | Path) -> list[str]:
    """``fmpy.validate_fmu``: the problems found in the FMU (empty if none)."""
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(fmu)))
