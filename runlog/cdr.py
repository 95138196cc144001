"""Fixed-layout messages in CDR with a ``ros2msg`` schema: the binary encoding of the log's signal topics.

Why: serialising the ~7 kB of JSON the fleet-wide signal messages make per communication step was the
largest single cost of a run (~70-120 us per step, docs/performance.md), and parsing it back the largest
cost of ``quadfleet analyze``. A message whose fields are fixed-size numeric arrays has a fixed byte
layout, so writing it is one copy per field into a preallocated buffer and reading a whole topic is one
``numpy.frombuffer`` over the gathered payloads. CDR (OMG XCDR1, little endian) with a ``ros2msg``
schema is such a layout that Foxglove decodes natively (plots of every field), as do the ROS 2 tools
and ``mcap-ros2-support``, so the log stays self-describing without quadfleet.

The subset used here: a flat message of primitive scalars and fixed-size arrays of ``float64``,
``int64`` and ``bool``. A payload is the 4-byte encapsulation header ``00 01 00 00`` (CDR, little
endian) followed by the fields in order, each aligned to its element size counted from the end of the
header. Fixed-size arrays carry no length prefix. An N-dimensional field is stored row-major as a 1-D
array; its shape is written in the field's schema comment (``# shape [6, 3] ...``), which
:func:`parse_ros2msg` reads back.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

#: CDR_LE representation identifier and zero options (ROS 2 / Foxglove "cdr" message encoding)
ENCAPSULATION = b"\x00\x01\x00\x00"
HEADER = len(ENCAPSULATION)

#: ros2msg primitive name per numpy dtype name, and back
ROS_TYPES = {"float64": "float64", "int64": "int64", "bool": "bool"}
NUMPY_TYPES = {v: k for k, v in ROS_TYPES.items()}

_FIELD_RE = re.compile(
    r"^(?P<type>[a-z0-9]+)(\[(?P<count>\d+)\])?\s+(?P<name>[a-z][a-z0-9_]*)\s*(#\s*(?P<comment>.*))?$"
)
_SHAPE_RE = re.compile(r"shape \[(?P<dims>[0-9, ]*)\]")


class CdrSchemaError(ValueError):
    """A schema this module cannot lay out (a type, name or construct outside the supported subset)."""


@dataclass(frozen=True)
class CdrField:
    """One field: ``name``, numpy ``dtype`` name, ``shape`` (``()`` a scalar), byte ``offset`` after the header."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    offset: int

    @property
    def count(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    @property
    def nbytes(self) -> int:
        return self.count * np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class CdrLayout:
    """The byte layout of one message type: its fields and the payload size after the header."""

    fields: tuple[CdrField, ...]
    size: int

    def numpy_dtype(self) -> np.dtype:
        """A structured dtype with each field at its offset (itemsize = :attr:`size`)."""
        return np.dtype(
            {
                "names": [f.name for f in self.fields],
                "formats": [
                    (np.dtype(f.dtype).newbyteorder("<"), f.shape) if f.shape else np.dtype(f.dtype)
                    for f in self.fields
                ],
                "offsets": [f.offset for f in self.fields],
                "itemsize": max(self.size, 1),
            }
        )

    def field(self, name: str) -> CdrField:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)


def layout(fields: list[tuple[str, str, tuple[int, ...]]]) -> CdrLayout:
    """Lay out ``(name, dtype, shape)`` fields in order with CDR alignment (element size, from the header)."""
    out = []
    pos = 0
    seen = set()
    for name, dtype, shape in fields:
        if dtype not in ROS_TYPES:
            raise CdrSchemaError(f"field '{name}': dtype {dtype!r} is not one of {sorted(ROS_TYPES)}")
        if not re.fullmatch(r"[a-z][a-z0-9_]*", name) or name in seen:
            raise CdrSchemaError(f"field name {name!r} is not a unique lower-case ros2msg name")
        seen.add(name)
        size = np.dtype(dtype).itemsize
        pos += -pos % size
        f = CdrField(name, dtype, tuple(int(n) for n in shape), pos)
        out.append(f)
        pos += f.nbytes
    return CdrLayout(tuple(out), pos)


def ros2msg_text(lay: CdrLayout, comments: dict[str, str] | None = None) -> str:
    """The ``ros2msg`` schema text: one line per field, ``type[count] name  # shape [...] comment``."""
    comments = comments or {}
    lines = []
    for f in lay.fields:
        kind = ROS_TYPES[f.dtype] + (f"[{f.count}]" if f.shape else "")
        note = (f"shape {list(f.shape)}; " if len(f.shape) > 1 else "") + comments.get(f.name, "")
        note = " ".join(note.split())  # one line
        lines.append(f"{kind} {f.name}" + (f"  # {note}" if note else ""))
    return "\n".join(lines) + "\n"


def parse_ros2msg(text: str) -> CdrLayout:
    """The layout of a schema written by :func:`ros2msg_text` (or any flat message of the same subset)."""
    fields = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("====") or line.startswith("MSG:"):
            raise CdrSchemaError("nested message definitions are not supported")
        m = _FIELD_RE.match(line)
        if m is None:
            raise CdrSchemaError(f"cannot read the schema line {raw!r}")
        rtype = m["type"]
        if rtype not in NUMPY_TYPES:
            raise CdrSchemaError(f"field '{m['name']}': type {rtype!r} is not one of {sorted(NUMPY_TYPES)}")
        shape: tuple[int, ...] = ()
        if m["count"] is not None:
            count = int(m["count"])
            shape = (count,)
            dims = _SHAPE_RE.search(m["comment"] or "")
            if dims and dims["dims"].strip():
                full = tuple(int(d) for d in dims["dims"].split(","))
                if int(np.prod(full)) == count:
                    shape = full
        fields.append((m["name"], NUMPY_TYPES[rtype], shape))
    return layout(fields)


class CdrEncoder:
    """Encodes one message type from arrays: a preallocated payload with a numpy view per field."""

    def __init__(self, lay: CdrLayout):
        self.layout = lay
        self.buffer = bytearray(ENCAPSULATION + bytes(lay.size))
        self.views: dict[str, np.ndarray] = {}
        for f in lay.fields:
            view = np.frombuffer(
                self.buffer, dtype=np.dtype(f.dtype).newbyteorder("<"), count=f.count, offset=HEADER + f.offset
            )
            self.views[f.name] = view.reshape(f.shape)

    def encode(self, values: dict[str, object]) -> bytes:
        """The payload with every field set from ``values`` (arrays of the field's shape, or scalars)."""
        for name, view in self.views.items():
            view[...] = values[name]
        return bytes(self.buffer)


def decode(lay: CdrLayout, payload: bytes) -> dict[str, np.ndarray]:
    """One payload -> ``{name: array of the field's shape}`` (a 0-d array for scalars). Checks the header."""
    check_payload(lay, payload)
    rec = np.frombuffer(payload, dtype=lay.numpy_dtype(), count=1, offset=HEADER)[0]
    return {f.name: np.array(rec[f.name]) for f in lay.fields}


def check_payload(lay: CdrLayout, payload: bytes | memoryview) -> None:
    """ValueError unless ``payload`` is little-endian CDR of exactly this layout's size."""
    if len(payload) != HEADER + lay.size:
        raise ValueError(f"payload of {len(payload)} bytes, the layout needs {HEADER + lay.size}")
    if bytes(payload[:2]) != ENCAPSULATION[:2]:
        raise ValueError(f"encapsulation {bytes(payload[:2]).hex()} is not little-endian CDR (0001)")


def _runs(lay: CdrLayout, raw: np.ndarray, starts: np.ndarray):
    """Split ``starts`` into runs of one stride; yield ``(lo, hi, stride, rows)`` with ``rows`` (hi-lo, n) uint8.

    ``rows`` is a strided view of ``raw`` where the payloads do not overlap (a topic's block of records,
    as the run log writes them; ``stride`` its byte stride), a gathered copy otherwise (``stride`` None).
    Checks bounds and every header (ValueError naming the first bad message).
    """
    n = HEADER + lay.size
    if starts.min() < 0 or starts.max() + n > len(raw):
        raise ValueError("a message extends beyond the data")
    step = np.diff(starts)
    cuts = np.flatnonzero(np.diff(step) != 0) + 1 if len(step) > 1 else np.zeros(0, dtype=np.int64)
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(starts)]):
        stride = int(starts[lo + 1] - starts[lo]) if hi - lo > 1 else n
        view = stride >= n
        if view:
            rows = np.lib.stride_tricks.as_strided(
                raw[starts[lo] :], shape=(hi - lo, n), strides=(stride, 1), writeable=False
            )
        else:  # overlapping payloads: not records of this layout
            rows = np.ascontiguousarray(raw[starts[lo:hi, None] + np.arange(n)])
        bad = np.flatnonzero((rows[:, 0] != 0) | (rows[:, 1] != 1))
        if len(bad):
            k = lo + int(bad[0])
            raise ValueError(f"message {k}: encapsulation {bytes(rows[bad[0], :2]).hex()} is not little-endian CDR")
        yield int(lo), int(hi), stride if view else None, rows


def decode_fields(lay: CdrLayout, data: bytes, starts: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
    """``{name: (M, *shape) array}`` of the named fields of the payloads at ``starts`` (copies of those only).

    A run of records at one stride is read through one strided structured view of ``data``, so the other
    fields are never copied (the hot path of ``quadfleet analyze``).
    """
    starts = np.asarray(starts, dtype=np.int64)
    fields = [lay.field(name) for name in names]
    if len(starts) == 0:
        return {f.name: np.zeros((0,) + f.shape, dtype=f.dtype) for f in fields}
    raw = np.frombuffer(data, dtype=np.uint8)
    out: dict[str, list[np.ndarray]] = {f.name: [] for f in fields}
    for lo, hi, stride, rows in _runs(lay, raw, starts):
        dt = np.dtype(
            {
                "names": [f.name for f in fields],
                "formats": [
                    (np.dtype(f.dtype).newbyteorder("<"), f.shape) if f.shape else np.dtype(f.dtype) for f in fields
                ],
                "offsets": [HEADER + f.offset for f in fields],
                "itemsize": HEADER + lay.size,
            }
        )
        if stride is not None:
            view = np.ndarray(shape=(hi - lo,), dtype=dt, buffer=raw, offset=int(starts[lo]), strides=(stride,))
        else:
            view = rows.view(dt).reshape(hi - lo)
        for f in fields:
            out[f.name].append(np.array(view[f.name]))
    return {name: parts[0] if len(parts) == 1 else np.concatenate(parts) for name, parts in out.items()}
