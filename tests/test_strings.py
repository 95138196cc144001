"""Strings are data: the scenario metadata round-trips any legal TOML string, names that cannot name a
file are rejected with one line.

The resolved scenario is stored in every log as TOML (``scenarios.loader.dumps``); a string with a
newline, a quote, a backslash or a control character must come back exactly, or ``analyze``, ``plot``
and a Monte Carlo study cannot read the log.
"""

from __future__ import annotations

import json

import pytest
import tomllib
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from quadfleet.cli.main import main
from quadfleet.scenarios.loader import dumps, load_scenario

#: every character a TOML string can hold (TOML has no way to write a lone surrogate)
TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=40)

AWKWARD = [
    "first line\nsecond line",
    "a\r\nb",
    "bell\x07 esc\x1b del\x7f unit\x1f nul\x00",
    "say \"hi\" 'there' \\ back \\n not a newline",
    "Größe 🚁 שלום 漢字 \u2028 \ufeff",
    "a \"\"\" b ''' c",
    "tab\there",
    "",
]


def toml_basic(text: str) -> str:
    """``text`` as a TOML basic string, written independently of the code under test."""
    out = []
    for ch in text:
        if ch in '\\"':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


@settings(max_examples=300, deadline=None)
@given(value=TEXT, key=TEXT.filter(bool))
def test_dumps_round_trips_any_string(value, key):
    sc = {"description": value, "table": {key: value, "list": [value, value]}, "inline": [{"k": value}]}
    assert tomllib.loads(dumps(sc)) == sc


@pytest.mark.parametrize("text", AWKWARD)
def test_the_logged_scenario_keeps_the_description(tmp_path, text):
    src = tmp_path / "s.toml"
    src.write_text(f'extends = "paper-sim1"\nduration = 0.02\ndescription = {toml_basic(text)}\n', encoding="utf-8")
    out = tmp_path / "s.mcap"
    res = CliRunner().invoke(main, ["run", str(src), "-q", "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert tomllib.loads(meta["scenario"]["toml"])["description"] == text
    res = CliRunner().invoke(main, ["analyze", "--json", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["status"] == "completed"


def test_a_set_description_with_a_newline(tmp_path):
    out = tmp_path / "s.mcap"
    args = ["run", "-q", "--set", "duration=0.02", "--set", 'description="a\\nb"', "-o", str(out)]
    assert CliRunner().invoke(main, args, catch_exceptions=False).exit_code == 0
    res = CliRunner().invoke(main, ["analyze", "--json", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output


def test_a_study_over_a_multi_line_description(tmp_path):
    src = tmp_path / "s.toml"
    src.write_text('extends = "paper-sim1"\ndescription = """two\nlines"""\n')
    args = ["montecarlo", str(src), "--runs", "1", "--methods", "ccfc", "--set", "duration=0.05", "--window", "0.05",
            "--threshold", "50", "--hold", "0", "-q", "--json", "-o", str(tmp_path / "mc")]  # fmt: skip
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    (row,) = json.loads(res.stdout)["table"]
    assert row["failed_runs"] == 0 and row["n"] == 1


@pytest.mark.parametrize("name", ["a/b", "a\\u0000b", "a\\nb", "..", ".", "n" * 300, "back\\\\slash"])
def test_names_that_cannot_name_a_file_are_rejected(tmp_path, name):
    src = tmp_path / "s.toml"
    src.write_text(f'extends = "paper-sim1"\nduration = 0.02\nname = "{name}"\n')
    res = CliRunner().invoke(main, ["run", str(src), "-q"], catch_exceptions=False)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: name = "), res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_unicode_names_are_fine():
    assert load_scenario(None, ["name=Größe-🚁", "duration=0.02"])["name"] == "Größe-🚁"


def test_command_line_bytes_that_are_not_utf8_are_bad_input():
    bad = b"description=\xff\xfe".decode("utf-8", "surrogateescape")
    res = CliRunner().invoke(main, ["scenario", "show", "paper-sim1", "--set", bad], catch_exceptions=False)
    assert res.exit_code == 2 and "not valid UTF-8" in res.stderr and len(res.stderr.strip().splitlines()) == 1
