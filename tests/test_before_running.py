"""Everything that can be known before t = 0 is bad input (exit 2, one line, nothing written).

Filter time constants against the step each loop takes, gains in every method's tables, ``extends``
relative to the file that says it, absurd step counts (a limit, ``--max-steps`` to raise it), and no
numpy warnings with source lines when diverged logs are analysed or plotted.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
from click.testing import CliRunner

from quadfleet.analysis.plots import plot_logs
from quadfleet.analysis.report import analyze_log
from quadfleet.cli.main import main
from quadfleet.cosim.builder import build_system
from quadfleet.cosim.master import Master
from quadfleet.errors import ComponentError, ScenarioError
from quadfleet.scenarios.checks import STEP_LIMITS
from quadfleet.scenarios.loader import load_scenario
from quadfleet.scenarios.schema import validate

EARLIER = b"an earlier log\n"


def run_refused(tmp_path, *args: str) -> str:
    out = tmp_path / "x.mcap"
    out.write_bytes(EARLIER)
    res = CliRunner().invoke(main, ["run", "-q", *args, "-o", str(out)], catch_exceptions=False)
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), res.output
    assert out.read_bytes() == EARLIER and sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]
    return lines[0]


@pytest.mark.parametrize(
    "args, field",
    [
        (("--set", "outer.tau=0.0001"), "outer.tau"),
        (("--set", "inner.tau=0.0004"), "inner.tau"),
        (("--set", "timing.rates.outer=30"), "outer.tau"),  # the loop's own step: 30 x 1 ms > tau
        (("--set", "timing.step=0.05", "--set", "duration=1"), "outer.tau"),
        (("--set", "controllers.ccfc.outer.nosuchgain=1"), "controllers.ccfc.outer.nosuchgain"),
        (("--set", "controllers.ftc.inner.k_qf=-1"), "controllers.ftc.inner.k_qf"),
        (("--set", "controllers.ccfc.outer.gamma0=fast"), "controllers.ccfc.outer.gamma0"),
        (("--set", "controllers.ftc.outer.on_link_failure=maybe"), "controllers.ftc.outer.on_link_failure"),
    ],
)
def test_known_before_t0(tmp_path, args, field):
    line = run_refused(tmp_path, "--set", "duration=0.2", *args)
    assert field in line


@pytest.mark.parametrize("key", sorted(STEP_LIMITS))
def test_the_step_limits_are_the_components_own(key):
    """Each limit of ``scenarios.checks.STEP_LIMITS`` is where the component itself refuses the step:
    accepted just inside it, a ComponentError at the first step just outside (the scenario built
    without the check)."""
    method, loop, name = key
    factor, strict = STEP_LIMITS[key]
    h = 0.001
    inside = h / factor * (1.0 + 1e-6)
    outside = h / factor * (1.0 - 1e-6) if not strict else h / factor
    sc = load_scenario(None, [f"method={method}", "duration=0.002", f"{loop}.{name}={inside!r}"])
    master = Master(build_system(sc))
    master.initialize(0.0)
    master.run(1, lambda k, due: None)
    sc["controllers"][method][loop][name] = outside
    validate(sc)
    master = Master(build_system(sc))
    master.initialize(0.0)
    with pytest.raises(ComponentError, match=loop):
        master.run(1, lambda k, due: None)
    with pytest.raises(ScenarioError, match=f"{loop}.{name}"):
        load_scenario(None, [f"method={method}", "duration=0.002", f"{loop}.{name}={outside!r}"])


def test_inactive_methods_tables_are_checked_but_not_their_step_limits():
    # the FTC run does not use AFTNTSC's filter constant, however small
    sc = load_scenario(None, ["method=ftc", "duration=0.2", "controllers.aftntsc.outer.tau=0.0001"])
    assert sc["method"] == "ftc"
    with pytest.raises(ScenarioError, match="controllers.aftntsc.outer.tau"):
        load_scenario(None, ["method=ftc", "duration=0.2", "controllers.aftntsc.outer.tau=-1"])


def test_extends_is_relative_to_the_file_that_says_it(tmp_path):
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "parent.toml").write_text('extends = "paper-sim1"\nduration = 0.1\n')
    (sub / "child.toml").write_text('extends = "parent.toml"\n')
    (tmp_path / "parent.toml").write_text('extends = "paper-sim1"\nduration = 0.3\n')  # a decoy in the cwd
    old = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert load_scenario("sub/child.toml")["duration"] == 0.1
    finally:
        os.chdir(old)
    (sub / "a.toml").write_text('extends = "b.toml"\n')
    (sub / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ScenarioError, match="cycle"):
        load_scenario(str(sub / "a.toml"))
    (sub / "lost.toml").write_text('extends = "nowhere.toml"\n')
    with pytest.raises(ScenarioError, match="relative to"):
        load_scenario(str(sub / "lost.toml"))


@pytest.mark.parametrize("args", [("--set", "timing.step=1e-12", "--set", "duration=30"), ("--set", "duration=1e9")])
def test_absurd_step_counts_are_refused_at_once(tmp_path, args):
    out = tmp_path / "x.mcap"
    # a subprocess with a generous timeout: such a run would otherwise take hours
    p = subprocess.run(
        [sys.executable, "-m", "quadfleet.cli", "run", "-q", *args, "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert p.returncode == 2 and "--max-steps" in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not out.exists()


def test_the_step_limit_can_be_raised_or_lifted(tmp_path):
    line = run_refused(tmp_path, "--set", "duration=0.2", "--max-steps", "100")
    assert "200 steps" in line and "100" in line
    for limit in ("200", "0"):
        out = tmp_path / f"y-{limit}.mcap"
        res = CliRunner().invoke(main, ["run", "-q", "--set", "duration=0.2", "--max-steps", limit, "-o", str(out)])
        assert res.exit_code == 0, res.output


def test_a_study_with_absurd_step_counts_writes_nothing(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "quadfleet.cli", "montecarlo", "--runs", "1", "--methods", "ccfc", "--set",
         "timing.step=1e-10", "--set", "duration=10", "-q", "-o", str(tmp_path / "mc")],
        capture_output=True,
        text=True,
        timeout=240,
    )  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "mc").exists()


@pytest.fixture(scope="module")
def diverged_literal(tmp_path_factory):
    """The printed values of the paper: the run diverges with NaN/inf states before 2 s."""
    out = tmp_path_factory.mktemp("literal") / "lit.mcap"
    res = CliRunner().invoke(main, ["run", "literal", "-q", "--set", "duration=2", "-o", str(out)])
    assert res.exit_code == 1 and "diverged" in res.stdout
    return out


def test_analyzing_a_diverged_log_warns_nothing(diverged_literal):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with np.errstate(all="warn"):
            r = analyze_log(diverged_literal)
    assert r["diverged"] and r["status"] == "diverged"
    assert [str(w.message) for w in caught] == []


def test_plotting_a_diverged_log_warns_nothing(diverged_literal, tmp_path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with np.errstate(all="warn"):
            paths = plot_logs([diverged_literal], tmp_path / "figs")
    assert paths and [f"{w.category.__name__}: {w.message}" for w in caught if w.category is RuntimeWarning] == []


def test_warnings_reach_the_terminal_as_one_line_without_source():
    """A warning any library raises while a command runs is one line, without the source line."""
    code = (
        "import warnings, quadfleet.cli.main as m, quadfleet.cli.entry as e\n"
        "m.main = lambda: warnings.warn('careful', RuntimeWarning)\n"
        "e.entry()\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0 and p.stderr == "warning: careful\n", p.stderr


@pytest.mark.parametrize("args", [("--set", "duration=1e306"), ("--set", "duration=1e306", "--max-steps", "0")])
def test_a_duration_beyond_any_step_count_is_one_line(tmp_path, args):
    out = tmp_path / "x.mcap"
    res = CliRunner().invoke(main, ["run", "-q", *args, "-o", str(out)])
    assert res.exit_code == 2 and res.stderr.startswith("error: duration = 1e+306: "), res.output
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()
