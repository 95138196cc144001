"""The FMUs' shared library: compiled from ``fmus/native/*.c`` with the system C compiler, cached.

One library per FMI version (``qf_core.c`` + ``qf_fmi2.c`` or ``qf_fmi3.c``), built against the FMI
headers that fmpy ships and the headers of the running Python (its ``PyConfig`` is used to start an
interpreter in native hosts), and copied into every FMU as ``binaries/<platform>/<modelIdentifier>.so``.
It is linked with ``-z nodelete`` (never unmapped, so nothing handed to Python can outlive its code) and
``--no-undefined`` (no symbol left for the host to provide: it loads in a C program). Python is not
linked: the library finds the host's interpreter or loads the one :func:`interpreter_record` names.

Built on first use (``quadfleet export-fmus``, or any FMU build) into ``<build cache>/native/<key>/``, where
the key hashes the sources, the headers, the compiler's version and the flags; nothing binary is kept in
the repository. ``$CC`` selects the compiler (default ``cc``).
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

from quadfleet.errors import ScenarioError

NATIVE = Path(__file__).resolve().parent / "native"
SOURCES = {2: ("qf_core.c", "qf_fmi2.c"), 3: ("qf_core.c", "qf_fmi3.c")}
HEADERS = ("qf_core.h",)
CFLAGS = ("-std=c11", "-O2", "-g", "-fPIC", "-fvisibility=hidden", "-Wall", "-Wextra", "-D_GNU_SOURCE")
LDFLAGS = ("-shared", "-Wl,-z,nodelete", "-Wl,--no-undefined", "-ldl", "-lpthread", "-lm")


def platform_folder(fmi_version: int) -> str:
    """The FMU's ``binaries/`` subfolder for this machine (FMI 2.0 and 3.0 name platforms differently)."""
    system, machine = platform.system(), platform.machine().lower()
    if system != "Linux":
        raise ScenarioError("platform", system, "quadfleet builds FMU libraries on Linux only")
    arch = {"x86_64": "x86_64", "amd64": "x86_64", "aarch64": "aarch64", "arm64": "aarch64"}.get(machine)
    if arch is None:
        raise ScenarioError("platform", machine, "quadfleet builds FMU libraries for x86_64 and aarch64 Linux")
    if fmi_version == 2:
        return "linux64"
    return f"{arch}-linux"


def fmi_headers() -> Path:
    """The FMI 2.0 and 3.0 headers shipped with fmpy (``fmpy/c-code``)."""
    import fmpy

    folder = Path(fmpy.__file__).resolve().parent / "c-code"
    if not (folder / "fmi2Functions.h").is_file() or not (folder / "fmi3Functions.h").is_file():
        raise ScenarioError("fmpy", str(folder), "has no FMI 2.0/3.0 headers (fmi2Functions.h, fmi3Functions.h)")
    return folder


def python_headers() -> Path:
    include = Path(sysconfig.get_paths()["include"])
    if not (include / "Python.h").is_file():
        raise ScenarioError(
            "python", sys.executable, f"has no C headers ({include}/Python.h): install the Python development files"
        )
    return include


def compiler() -> str:
    cc = os.environ.get("CC") or "cc"
    path = shutil.which(cc) or shutil.which("gcc")
    if path is None:
        raise ScenarioError("CC", cc, "no C compiler found: the FMU library is built from fmus/native/*.c")
    return path


def _compiler_version(cc: str) -> str:
    try:
        return subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=60).stdout.splitlines()[0]
    except (OSError, IndexError, subprocess.SubprocessError):
        return cc


def library_key(fmi_version: int) -> str:
    """16 hex digits over everything that goes into the library of ``fmi_version``."""
    cc = compiler()
    h = hashlib.sha256()
    for name in (*SOURCES[fmi_version], *HEADERS):
        h.update(name.encode() + b"\0" + (NATIVE / name).read_bytes() + b"\0")
    for name in (
        "fmi2Functions.h",
        "fmi2FunctionTypes.h",
        "fmi2TypesPlatform.h",
        "fmi3Functions.h",
        "fmi3FunctionTypes.h",
        "fmi3PlatformTypes.h",
    ):
        path = fmi_headers() / name
        h.update(name.encode() + b"\0" + (path.read_bytes() if path.is_file() else b"") + b"\0")
    h.update((python_headers() / "patchlevel.h").read_bytes())
    h.update("\0".join([_compiler_version(cc), *CFLAGS, *LDFLAGS, platform_folder(fmi_version)]).encode())
    return h.hexdigest()[:16]


def build_library(fmi_version: int, cache: Path) -> Path:
    """The compiled library for ``fmi_version`` in ``cache/native/<key>/`` (built if missing)."""
    key = library_key(fmi_version)
    folder = Path(cache) / "native" / key
    target = folder / f"quadfleet_fmi{fmi_version}.so"
    if target.is_file():
        return target
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".cc-", dir=folder) as tmp:
        out = Path(tmp) / target.name
        cmd = [
            compiler(),
            *CFLAGS,
            f"-I{fmi_headers()}",
            f"-I{python_headers()}",
            *(str(NATIVE / s) for s in SOURCES[fmi_version]),
            "-o",
            str(out),
            *LDFLAGS,
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if res.returncode != 0:
            raise RuntimeError(f"building the FMI {fmi_version}.0 library failed:\n{' '.join(cmd)}\n{res.stderr}")
        os.replace(out, target)
    return target


def interpreter_record() -> dict[str, str]:
    """The interpreter an FMU built now starts in a native host: its shared library and executable.

    ``library`` is empty when this Python has no shared libpython (a statically linked interpreter):
    such FMUs run in Python hosts only, and native hosts must name one (``QUADFLEET_FMU_LIBPYTHON``).
    """
    version = f"{sys.version_info[0]}.{sys.version_info[1]}"
    library = ""
    libdir = sysconfig.get_config_var("LIBDIR") or ""
    for name in (sysconfig.get_config_var("INSTSONAME"), sysconfig.get_config_var("LDLIBRARY")):
        if name and ".so" in name:
            candidate = Path(libdir) / name
            if candidate.is_file():
                library = str(candidate)
                break
    if not library and sysconfig.get_config_var("Py_ENABLE_SHARED"):
        import ctypes.util

        library = ctypes.util.find_library(f"python{version}") or ""
    return {"library": library, "executable": sys.executable, "version": version}
