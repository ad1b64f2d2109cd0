"""The shared report writer: header, Markdown table, CSV, figures, atomic files."""

from __future__ import annotations

import csv
import datetime as dt
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_dfbt.report import (
    command_line,
    csv_text,
    header,
    learning_curve_figure,
    machine_description,
    markdown_table,
    new_figure,
    plot_learning_curves,
    save_figure,
    script_command,
    slug,
    utc_date,
    write_csv,
    write_markdown,
)

ROWS = [
    {"method": "DFBT-SAC", "return": 1003.125, "runs": 3, "note": "a|b"},
    {"method": "SAC (no delay)", "return": None, "runs": 0, "note": ""},
]
PNG = b"\x89PNG\r\n\x1a\n"


def leftovers(folder: Path) -> list[str]:
    """Temporary files of atomic writes (hidden siblings)."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_markdown_table_formats_aligns_and_escapes():
    lines = markdown_table(ROWS, align="lrrl", formats={"return": ".1f"})
    assert lines == [
        "| method | return | runs | note |",
        "|---|---:|---:|---|",
        "| DFBT-SAC | 1003.1 | 3 | a\\|b |",
        "| SAC (no delay) | – | 0 |  |",
    ]


def test_markdown_table_default_float_format_and_numpy_numbers():
    np = pytest.importorskip("numpy")
    lines = markdown_table([{"x": np.float32(0.5), "n": np.int64(7), "flag": True}])
    assert lines[-1] == "| 0.500 | 7 | True |"  # floats to 3 decimals, integers (and bools) as they are


def test_markdown_table_columns_select_and_order_and_fill_missing():
    rows = [{"belief": "guess", "L1@1": 0.25}, {"belief": "DFBT", "updates": 800, "L1@1": 0.0125, "extra": "x"}]
    assert markdown_table(rows, ["belief", "updates", "L1@1"]) == [
        "| belief | updates | L1@1 |",
        "|---|---|---|",
        "| guess | – | 0.250 |",
        "| DFBT | 800 | 0.013 |",
    ]
    assert markdown_table([], ["a", "b"], align="lr") == ["| a | b |", "|---|---:|"]


def test_rows_with_different_keys_are_an_error():
    rows = [{"a": 1, "b": 2}, {"a": 1, "c": 3}]
    for render in (markdown_table, csv_text):
        with pytest.raises(ValueError, match=r"row 1 lacks \['b'\] and has \['c'\] besides row 0's keys"):
            render(rows)
    with pytest.raises(ValueError, match="in another order"):
        markdown_table([{"a": 1, "b": 2}, {"b": 2, "a": 1}])
    with pytest.raises(ValueError, match="no rows, and no columns given"):
        csv_text([])


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"align": "lr"}, "one of l, r, c for each of the 4 columns"),
        ({"align": "lrxl"}, "one of l, r, c"),
        ({"formats": {"retrun": ".1f"}}, r"formats name columns the table does not have: \['retrun'\]"),
        ({"columns": ["method", "retrun"]}, r"no row has the column\(s\) \['retrun'\]"),
        ({"columns": ["method", "method"]}, "named twice"),
    ],
)
def test_bad_table_options_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        markdown_table(ROWS, **kwargs)


def test_a_cell_over_two_lines_is_an_error():
    with pytest.raises(ValueError, match="one line"):
        markdown_table([{"a": "two\nlines"}])


def test_csv_has_the_rows_and_reads_back():
    text = csv_text(ROWS)
    assert text.startswith("method,return,runs,note\r\n")  # Python's csv dialect, as the committed results
    back = list(csv.DictReader(io.StringIO(text)))
    assert back == [
        {"method": "DFBT-SAC", "return": "1003.125", "runs": "3", "note": "a|b"},
        {"method": "SAC (no delay)", "return": "", "runs": "0", "note": ""},  # None is an empty field
    ]


def test_csv_with_columns_fills_missing_but_never_drops_a_key():
    rows = [{"belief": "guess", "L1@1": 0.25}, {"belief": "DFBT", "updates": 800, "L1@1": 0.5}]
    assert csv_text(rows, ["belief", "updates", "L1@1"]) == "belief,updates,L1@1\r\nguess,,0.25\r\nDFBT,800,0.5\r\n"
    with pytest.raises(ValueError, match=r"row 1 has \['updates'\], which are not among the columns"):
        csv_text(rows, ["belief", "L1@1"])


def test_header_has_title_command_machine_date_and_notes():
    lines = header(
        "Overhead on HalfCheetah-v5",
        "7 rounds",
        "medians",
        command="python benchmarks/x.py --steps 5",
        machine=machine_description(),
    )
    assert lines[:3] == ["# Overhead on HalfCheetah-v5", "", "- command: `python benchmarks/x.py --steps 5`"]
    assert lines[3].startswith("- machine: ") and f"{os.cpu_count()} cores" in lines[3]
    date = lines[4].removeprefix("- date: ")
    stamp = dt.datetime.strptime(date, "%Y-%m-%d %H:%M UTC").replace(tzinfo=dt.UTC)
    assert abs((dt.datetime.now(dt.UTC) - stamp).total_seconds()) < 120
    assert lines[5:] == ["- 7 rounds", "- medians", ""]
    assert header("T", command="c", machine="m", date="2026-01-02 03:04 UTC")[4] == "- date: 2026-01-02 03:04 UTC"
    with pytest.raises(ValueError, match="note must be one line"):
        header("T", "fine", "not\nfine", command="c", machine="m")


def test_utc_date_converts_to_utc():
    plus_two = dt.timezone(dt.timedelta(hours=2))
    assert utc_date(dt.datetime(2026, 12, 15, 6, 31, tzinfo=plus_two)) == "2026-12-15 04:31 UTC"


def test_machine_description_names_versions_without_importing():
    from importlib import metadata

    text = machine_description("one thread", versions=["numpy", "no-such-distribution-xyz"])
    assert f"numpy {metadata.version('numpy')}" in text
    assert "no-such-distribution-xyz (not installed)" in text
    assert text.endswith(", one thread") and f"Python {sys.version.split()[0]}" in text


def test_script_command_is_relative_and_quoted(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    script = tmp_path / "benchmarks" / "run.py"
    assert script_command(script, ["--settings", "U(1,32) independent", "--steps", "5"]) == (
        "python benchmarks/run.py --settings 'U(1,32) independent' --steps 5"
    )
    monkeypatch.setattr(sys, "argv", [str(script), "--tables"])
    assert script_command(script) == "python benchmarks/run.py --tables"


def test_command_line_of_a_console_script(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/venv/bin/sb3-dfbt", "demo", "--out", "my results"])
    assert command_line() == "sb3-dfbt demo --out 'my results'"


def test_slug():
    assert slug("HalfCheetah-v5") == "halfcheetah-v5"
    assert slug("SAC on recursive belief") == "sac-on-recursive-belief"
    assert slug("U(1,32)") == "u-1-32"


def test_files_are_written_atomically(tmp_path):
    out = tmp_path / "new" / "folder"
    md = write_markdown(out / "table.md", ["# T", "", *markdown_table(ROWS)])
    assert md.read_text().endswith("|  |\n") and md.read_text().startswith("# T\n\n| method |")
    write_csv(out / "table.csv", ROWS)
    assert (out / "table.csv").read_text() == csv_text(ROWS).replace("\r\n", "\n")  # read_text's newline mode
    assert (out / "table.csv").read_bytes() == csv_text(ROWS).encode()
    assert leftovers(out) == []
    # A write that fails leaves the old file as it was, and no temporary file.
    with pytest.raises(ValueError):
        write_csv(out / "table.csv", [{"a": 1}, {"b": 2}])
    with pytest.raises(TypeError, match="lines of text"):
        write_markdown(out / "table.md", ["# T", 3])  # type: ignore[list-item]
    assert (out / "table.csv").read_bytes() == csv_text(ROWS).encode()
    assert md.read_text().startswith("# T\n")
    assert leftovers(out) == []


def test_figure_is_saved_as_png_without_pyplot(tmp_path):
    fig = new_figure((3, 2))
    fig.subplots().plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "plot.png")
    assert path.read_bytes()[:8] == PNG
    assert save_figure(fig, tmp_path / "plot.svg").read_text().lstrip().startswith("<?xml")  # the suffix's format
    assert leftovers(tmp_path) == []


def test_nothing_picks_a_backend_or_imports_pyplot(tmp_path):
    """A library must not change the user's matplotlib set-up: no pyplot, no backend chosen."""
    code = f"""
import sys
import matplotlib
matplotlib.use("svg")  # the user's choice
from sb3_dfbt.report import learning_curve_figure, save_figure
fig = learning_curve_figure({{"p": {{"a": [[[0, 1], [1, 2]]]}}}})
save_figure(fig, {str(tmp_path / "c.png")!r})
assert "matplotlib.pyplot" not in sys.modules, "pyplot imported"
assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
"""
    subprocess.run([sys.executable, "-c", code], check=True)
    assert (tmp_path / "c.png").read_bytes()[:8] == PNG


def test_learning_curves_mean_band_reference_and_counts(tmp_path):
    panels = {
        "delay 32": {
            "DFBT-SAC": [[[0, 1.0], [10, 3.0]], [[0, 3.0], [10, 5.0]]],
            "BPQL": [],  # no runs yet: left out
            "SAC (no delay)": [[[0, 2.0], [10, 6.0]]],
        },
        "delay 128": {"SAC (no delay)": [[[0, 2.0], [10, 6.0]]]},
    }
    fig = learning_curve_figure(panels, reference="SAC (no delay)", counts=True, ylabel="return (3 episodes)")
    first, second = fig.axes
    assert [a.get_title() for a in fig.axes] == ["delay 32", "delay 128"]
    assert first.get_ylabel() == "return (3 episodes)" and first.get_xlabel() == "env steps"
    lines = {line.get_label(): line for line in first.get_lines()}
    assert set(lines) == {"DFBT-SAC (2)", "SAC (no delay) (1)"}
    assert list(lines["DFBT-SAC (2)"].get_ydata()) == [2.0, 4.0]  # the mean over runs
    assert lines["DFBT-SAC (2)"].get_linestyle() == "-" and lines["SAC (no delay) (1)"].get_linestyle() == "--"
    assert first.get_legend() is not None and second.get_legend() is not None  # each panel has its own counts
    # The reference is grey in every panel, and no method takes its colour.
    assert lines["SAC (no delay) (1)"].get_color() == second.get_lines()[0].get_color() == "0.45"
    assert lines["DFBT-SAC (2)"].get_color() == "C0"
    band = first.collections[0].get_paths()[0].vertices[:, 1]
    assert band.min() == 1.0 and band.max() == 5.0  # from the runs' minimum to their maximum
    assert save_figure(fig, tmp_path / "curves.png").read_bytes()[:8] == PNG


def test_a_series_keeps_its_colour_in_panels_that_lack_another():
    run = [[[0, 1.0], [10, 2.0]]]
    fig = learning_curve_figure({"p": {"A": run, "B": run}, "q": {"B": run}})
    colour = {ax.get_title(): {line.get_label(): line.get_color() for line in ax.get_lines()} for ax in fig.axes}
    assert colour == {"p": {"A": "C0", "B": "C1"}, "q": {"B": "C1"}}
    assert fig.axes[0].get_legend() is not None and fig.axes[1].get_legend() is None  # no counts: one legend


def test_learning_curves_refuse_what_they_cannot_draw():
    with pytest.raises(ValueError, match="no panels"):
        learning_curve_figure({})
    with pytest.raises(ValueError, match="panel 'p': the runs of 'A' were evaluated at different steps"):
        learning_curve_figure({"p": {"A": [[[0, 1.0], [10, 2.0]], [[0, 1.0], [20, 2.0]]]}})


def test_learning_curves_on_a_panel_of_ones_own():
    fig = new_figure((9, 3))
    curves, bars = fig.subplots(1, 2)
    plot_learning_curves(curves, {"DFBT-SAC": [[[0, 1.0], [5, 2.0]]], "SAC (no delay)": [[[0, 2.0], [5, 3.0]]]})
    assert [line.get_label() for line in curves.get_lines()] == ["DFBT-SAC", "SAC (no delay)"]
    assert not bars.get_lines() and curves.get_title() == ""  # it draws the curves, nothing else
