"""`quadfleet plot`: non-empty PNG, PDF and SVG files for one log and a method comparison; envelope reduction."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner
from helpers.synthetic import Topic, demo_formation_log, write_log

from quadfleet.analysis.plots import COMPARISON_FIGURES, PLOT_FIELDS, RUN_FIGURES, envelope, run_labels, save, style
from quadfleet.analysis.report import analyze_run
from quadfleet.analysis.runseries import load_run
from quadfleet.cli.main import main

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("plots")
    demo = d / "demo.mcap"
    demo_formation_log(demo, duration=16.0, rate=100.0)
    # a second method: plant and leader only (no controller topics, no obstacles)
    t = np.round(np.arange(0.0, 16.0001, 0.01), 9)
    lead = np.stack([np.zeros_like(t), 2.5 * t, 0.5 * t], axis=1)
    offsets = np.array([[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0], [0.0, 0.0, 4.0]])
    p = lead[:, None, :] + offsets[None] + np.exp(-t)[:, None, None] * np.array([1.0, 2.0, -1.0])
    bare = d / "bare.mcap"
    write_log(
        bare,
        {"name": "bare", "method": "ftc", "duration": 16.0, "formation": {"offsets": offsets.tolist()}},
        {"plant": Topic(t, {"position": p}), "leader": Topic(t, {"leader_position": lead})},
    )
    return demo, bare


def _pngs(paths):
    for p in paths:
        data = p.read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000, p


def test_plot_one_log_writes_every_figure(logs, tmp_path):
    demo, _ = logs
    res = CliRunner().invoke(main, ["plot", str(demo), "-o", str(tmp_path / "fig")])
    assert res.exit_code == 0, res.output
    paths = [tmp_path / "fig" / line.split("/")[-1] for line in res.stdout.split()]
    assert {p.name for p in paths} == {f"demo_{name}.png" for name in RUN_FIGURES}
    _pngs(paths)


@pytest.mark.parametrize(("fmt", "magic"), [("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_vector_figures_are_the_same_bytes_for_the_same_log(logs, tmp_path, fmt, magic):
    """PDF and SVG files without a creation date or random ids: the same log gives the same file."""
    demo, _ = logs
    run = load_run(demo, PLOT_FIELDS)
    rep = analyze_run(run)
    data = []
    for k in range(2):
        with style():
            path = save(RUN_FIGURES["separations"](run, rep), tmp_path / f"f{k}.{fmt}")
        data.append(path.read_bytes())
    assert data[0].startswith(magic) and data[0] == data[1]


def test_plot_format_and_dpi_options(logs, tmp_path):
    """--format names every file; --dpi sets a PNG's pixel size."""
    demo, _ = logs
    res = CliRunner().invoke(main, ["plot", str(demo), "--format", "svg", "-o", str(tmp_path / "svg")])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "svg").iterdir()) == sorted(f"demo_{n}.svg" for n in RUN_FIGURES)
    run = load_run(demo, PLOT_FIELDS)
    rep = analyze_run(run)
    widths = {}
    for dpi in (100, 200):
        with style():
            path = save(RUN_FIGURES["positions"](run, rep), tmp_path / f"p{dpi}.png", dpi)
        widths[dpi] = int.from_bytes(path.read_bytes()[16:20], "big")  # the IHDR width
    assert widths[200] == pytest.approx(2 * widths[100], rel=0.02)


def test_plot_comparison_of_two_methods(logs, tmp_path):
    demo, bare = logs
    res = CliRunner().invoke(main, ["plot", str(demo), str(bare), "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    names = {line.split("/")[-1] for line in res.stdout.split()}
    assert {f"comparison_{name}.png" for name in COMPARISON_FIGURES} <= names
    # the bare log has no controller topics and no obstacles: those figures are left out
    assert "bare_positions.png" in names and "bare_formation_errors.png" in names
    assert not {"bare_adaptive_gains.png", "bare_attitude_errors.png", "bare_encounters.png"} & names
    assert "bare_controls.png" not in names
    _pngs(tmp_path / n for n in names)
    runs = [load_run(demo), load_run(bare), load_run(bare)]
    assert run_labels(runs) == ["aftntsc", "ftc (bare)", "ftc (bare)"]


def test_plot_rejects_a_file_that_is_not_a_log(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"nope")
    res = CliRunner().invoke(main, ["plot", str(bad), "-o", str(tmp_path)])
    assert res.exit_code == 2 and "not an MCAP file" in res.stderr


def test_plot_of_a_bad_log_creates_no_output_folder(logs, tmp_path):
    # `quadfleet plot junk.txt -o figs` must not leave an empty figs/ behind; nor may a bad second log
    junk = tmp_path / "junk.txt"
    junk.write_text("not a log\n")
    demo, _ = logs
    for args in ([str(junk)], [str(demo), str(junk)]):
        figs = tmp_path / "figs" / "nested"
        res = CliRunner().invoke(main, ["plot", *args, "-o", str(figs)])
        assert res.exit_code == 2 and "not an MCAP file" in res.stderr, res.output
        assert not (tmp_path / "figs").exists()


def test_envelope_keeps_extremes_and_short_series():
    t = np.arange(100_000) * 1e-3
    y = np.sin(t)
    y[54_321] = 7.0
    y2 = np.stack([y, -y], axis=1)
    tt, ee = envelope(t, y2, max_points=1000)
    assert len(tt) <= 1000 + 200 and ee.shape == (len(tt), 2)
    assert ee[:, 0].max() == 7.0 and ee[:, 1].min() == -7.0 and ee[:, 0].min() == pytest.approx(-1.0, abs=1e-6)
    assert np.all(np.diff(tt) >= 0)
    t_short, y_short = envelope(t[:50], y[:50])
    assert np.array_equal(t_short, t[:50]) and np.array_equal(y_short, y[:50])


def test_help_does_not_import_matplotlib_or_the_analysis():
    code = (
        "import sys; from quadfleet.cli.main import main; "
        "bad = [m for m in ('matplotlib', 'quadfleet.analysis.plots', 'quadfleet.analysis.report') "
        "if m in sys.modules]; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
