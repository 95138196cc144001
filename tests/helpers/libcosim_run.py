"""Run an SSP package of FMI 2.0 FMUs in libcosim (the Open Simulation Platform's C++ master), record outputs.

libcosim (``libcosimpy``) is a master independent of ours: it loads the package with its own SSP parser
(``CosimExecution.from_ssp_file``: components, connections, SSV parameter sets, the ``osp:`` fixed-step
annotation written by ``quadfleet.cosim.ssp``), runs the FMUs through its own FMI 2.0 importer, and we
only read values back with a last-value observer after each step.

Semantics of its fixed-step algorithm, and the quadfleet equivalent:

- initialisation: every FMU gets its start values, ``setupExperiment`` and ``enterInitializationMode``;
  then N rounds (N = number of FMUs) of "set inputs, get outputs, transfer"; then every FMU leaves
  initialisation mode and the outputs are transferred once more. quadfleet's master lets the plant and
  the leader (no direct feedthrough) leave initialisation first and then the controllers in dependency
  order. The difference is whether a controller sees another controller's outputs at t0 computed or as
  start values: in actuation ``force`` the only controller-to-controller signals (``attitude_desired``
  = [0, 0, 0, 1], zero desired rates) equal their start values, so both give the same initial state;
  in actuation ``thrust`` the inner loop's first torque can differ.
- each step: every FMU steps from t_k to t_k + h (in parallel worker threads) with the inputs set from
  the outputs of the previous communication point, then all outputs are transferred: quadfleet's
  ``timing.scheme = "jacobi"`` (one step of exchange delay on every connection from a controller;
  plant and leader outputs are the values at t_k). ``osp:StepSizeHint`` gives integer multi-rate like
  ``timing.rates``.
- time: libcosim counts in integer nanoseconds and passes t_k = k h as ``k * 1e6 / 1e9`` (s), quadfleet
  as ``k * 0.001``; the two doubles may differ in the last bit, so the leader's and the disturbances'
  arguments differ by ~1e-19 s: the trajectories agree to round-off, not bit for bit.

:func:`run_ssp_subprocess` runs libcosim in a child process (its FMUs then start or join that process's
Python; a crash of the tool cannot take the caller down), which writes the recording to an ``.npz`` file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def available() -> str | None:
    """None if libcosimpy imports, else the reason (for a skip message)."""
    try:
        import libcosimpy.CosimExecution  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure (missing wheel, missing shared library)
        return f"libcosimpy cannot be imported: {type(exc).__name__}: {exc}"
    return None


def _name(raw: bytes | str) -> str:
    return raw.decode() if isinstance(raw, bytes) else str(raw)


def run_ssp(ssp: str | Path, n_steps: int, step: float, record: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """Run the package for ``n_steps`` steps of ``step`` s in libcosim (in this process).

    ``record[component]`` lists array variables (FMI 2.0 Modelica names: ``position`` means
    ``position[1,1]`` ...); returns ``"<component>.<variable>"`` -> (n_steps, *shape) values after each step,
    and ``"t"`` (n_steps,) the times they refer to (k h, k = 1..n_steps).
    """
    import fmpy
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    from quadfleet.cosim.fmu_component import variable_table

    log_output_level(CosimLogLevel.ERROR)
    step_ns = int(round(step * 1e9))
    execution = CosimExecution.from_ssp_file(str(ssp), step_size=step_ns)
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    taps = []  # (key, slave index, value references, shape)
    import zipfile

    with zipfile.ZipFile(ssp) as zf, tempfile.TemporaryDirectory() as tmp:
        from xml.etree import ElementTree as ET

        from quadfleet.cosim.ssp import SSD_NAME, SSD_NS

        root = ET.fromstring(zf.read(SSD_NAME))
        sources = {c.get("name"): c.get("source") for c in root.iter(f"{{{SSD_NS}}}Component")}
        for comp, names in record.items():
            index = execution.slave_index_from_instance_name(comp)
            if index is None:
                raise KeyError(f"libcosim has no component named {comp!r}")
            refs = {_name(v.name): int(v.reference) for v in execution.slave_variables(index)}
            fmu = Path(tmp) / f"{comp}.fmu"
            fmu.write_bytes(zf.read(sources[comp]))
            table = {v.name: v for v in variable_table(fmpy.read_model_description(str(fmu)))}
            for name in names:
                v = table[name]
                from quadfleet.fmus.adapter import scalar_names

                taps.append((f"{comp}.{name}", index, [refs[s] for s in scalar_names(name, v.shape)], v.shape))
    out: dict[str, list] = {key: [] for key, *_ in taps}
    for _ in range(n_steps):
        if not execution.step():
            from libcosimpy._internal import get_last_error_message

            raise RuntimeError(f"libcosim step failed: {get_last_error_message()}")
        for key, index, refs, shape in taps:
            out[key].append(np.array(observer.last_real_values(index, refs), dtype=float).reshape(shape))
    result = {key: np.stack(rows) if rows else np.zeros((0,)) for key, rows in out.items()}
    result["t"] = np.arange(1, n_steps + 1) * step
    return result


def run_ssp_subprocess(
    ssp: str | Path, n_steps: int, step: float, record: dict[str, list[str]], timeout: float = 600.0
) -> dict[str, np.ndarray]:
    """:func:`run_ssp` in a child process (see the module docstring); same result."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "libcosim.npz"
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            str(ssp),
            "--steps",
            str(n_steps),
            "--step",
            repr(float(step)),
            "--record",
            json.dumps(record),
            "-o",
            str(out),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0 or not out.is_file():
            raise RuntimeError(f"libcosim run failed (exit {proc.returncode}): {proc.stderr.strip()[-2000:]}")
        with np.load(out) as data:
            return {k: data[k] for k in data.files}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ssp")
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--step", type=float, required=True)
    ap.add_argument("--record", required=True, help='JSON: {"plant": ["position", ...], ...}')
    ap.add_argument("-o", "--output", required=True)
    args = ap.parse_args(argv)
    result = run_ssp(args.ssp, args.steps, args.step, json.loads(args.record))
    with open(args.output, "wb") as fh:
        np.savez(fh, **result)
        fh.flush()
        os.fsync(fh.fileno())


if __name__ == "__main__":
    main()
