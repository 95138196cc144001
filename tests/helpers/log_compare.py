"""Compare two run logs message by message: the check behind "same log" claims (backends, layouts).

:func:`signal_messages` decodes every message of a ``/signals/<component>`` (or ``/vehicles/...``) topic of
an MCAP log written by ``runlog.recorder`` (CDR with a ``ros2msg`` schema, or JSON from older writers; one
message per logged communication point, field ``t``) with the reference ``mcap`` reader;
:func:`compare_topic` returns the largest absolute difference between two logs' messages field by field
(times included), after checking that both have the same messages with the same fields and shapes.
Values are decoded as written (binary doubles, or orjson's shortest round-trip decimals), so a difference
of 0 means the doubles were identical.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def topics(path: str | Path) -> dict[str, int]:
    """Topic -> number of messages in the log."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    return {ch.topic: int(counts.get(cid, 0)) for cid, ch in summary.channels.items()}


def signal_messages(path: str | Path, topic: str) -> list[dict]:
    """Every message of ``topic`` in log order, decoded (CDR, or JSON with null -> NaN)."""
    from mcap.reader import make_reader

    from quadfleet.runlog import cdr

    out = []
    layouts: dict[int, cdr.CdrLayout] = {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=[topic]):
            if channel.message_encoding == "cdr":
                if channel.id not in layouts:
                    layouts[channel.id] = cdr.parse_ros2msg(schema.data.decode())
                out.append({k: v.tolist() for k, v in cdr.decode(layouts[channel.id], message.data).items()})
            else:
                out.append(json.loads(message.data, parse_constant=float))
    if not out:
        raise KeyError(f"{path}: no messages on {topic}")
    return out


@dataclass
class TopicDifference:
    """Result of :func:`compare_topic`: messages compared, largest |difference| overall and per field."""

    topic: str
    messages: int
    max_abs: float
    per_field: dict[str, float]


def compare_topic(a: str | Path, b: str | Path, topic: str) -> TopicDifference:
    """Largest absolute difference of ``topic`` between logs ``a`` and ``b`` (ValueError if not comparable)."""
    ma, mb = signal_messages(a, topic), signal_messages(b, topic)
    if len(ma) != len(mb):
        raise ValueError(f"{topic}: {len(ma)} messages in {a}, {len(mb)} in {b}")
    fields = list(ma[0])
    per_field = dict.fromkeys(fields, 0.0)
    for i, (x, y) in enumerate(zip(ma, mb)):
        if list(x) != list(y):
            raise ValueError(f"{topic} message {i}: fields {list(x)} vs {list(y)}")
        for key in fields:
            u, v = np.asarray(x[key], dtype=float), np.asarray(y[key], dtype=float)
            if u.shape != v.shape:
                raise ValueError(f"{topic} message {i} field {key}: shape {u.shape} vs {v.shape}")
            if u.size:
                d = float(np.max(np.abs(u - v)))
                if not np.isfinite(d):  # NaN where only one side is NaN; equal NaNs compare as 0
                    d = 0.0 if np.array_equal(u, v, equal_nan=True) else float("inf")
                per_field[key] = max(per_field[key], d)
    return TopicDifference(topic, len(ma), max(per_field.values(), default=0.0), per_field)
