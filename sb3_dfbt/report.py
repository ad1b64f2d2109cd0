"""Results reports: a header (title, exact command, machine, date), tables as Markdown and CSV, figures.

What every benchmark and evaluation writes, in one place::

    lines = header("Wrapper overhead", "7 rounds", command=script_command(__file__),
                   machine=machine_description(versions=["gymnasium"]))
    lines += markdown_table(rows, align="lrr", formats={"steps/s": ",.0f"})
    write_markdown(stem.with_suffix(".md"), lines)
    write_csv(stem.with_suffix(".csv"), rows)
    save_figure(fig, stem.with_suffix(".png"))

Every file is written atomically (:mod:`sb3_dfbt.files`): a reader never sees a half-written
table, and a writer killed half-way leaves the previous one in place. Figures are plain
:class:`matplotlib.figure.Figure` objects (:func:`new_figure`), never pyplot's: this module
selects no backend and keeps no global figure state, so a program that uses it keeps its own
matplotlib set-up. It imports only the standard library, numpy, matplotlib (when a figure is
made) and :mod:`sb3_dfbt.files`.

>>> rows = [{"method": "A", "return": 1.26, "runs": 3}, {"method": "B", "return": None, "runs": 0}]
>>> print("\\n".join(markdown_table(rows, align="lrr", formats={"return": ".1f"})))
| method | return | runs |
|---|---:|---:|
| A | 1.3 | 3 |
| B | – | 0 |
>>> csv_text(rows).split("\\r\\n")
['method,return,runs', 'A,1.26,3', 'B,,0', '']
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import numbers
import os
import platform
import shlex
import sys
from collections.abc import Iterable, Mapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_dfbt.extras import needs_extra
from sb3_dfbt.files import save_figure_atomic, write_text_atomic

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "DATE_FORMAT",
    "command_line",
    "csv_text",
    "header",
    "learning_curve_figure",
    "machine_description",
    "markdown_table",
    "new_figure",
    "plot_learning_curves",
    "save_figure",
    "script_command",
    "slug",
    "utc_date",
    "write_csv",
    "write_markdown",
]

#: How reports (and the JSON files beside them) write a date.
DATE_FORMAT = "%Y-%m-%d %H:%M UTC"
#: A table cell without a value.
MISSING = "–"
#: The Markdown separator of each alignment letter of :func:`markdown_table`.
_ALIGN = {"l": "---", "r": "---:", "c": ":---:"}

Row = Mapping[str, Any]
#: A learning curve: (env steps, return) points, as the run JSONs store them.
Curve = Sequence[Sequence[float]]


# -- the header -------------------------------------------------------------------------------------------
def utc_date(when: dt.datetime | None = None) -> str:
    """``when`` (default: now; a naive time is local time) in UTC, to the minute: ``2026-12-15 04:31 UTC``.

    >>> utc_date(dt.datetime(2026, 12, 15, 4, 31, 59, tzinfo=dt.UTC))
    '2026-12-15 04:31 UTC'
    """
    return (when or dt.datetime.now(dt.UTC)).astimezone(dt.UTC).strftime(DATE_FORMAT)


def parse_utc_date(text: str) -> float:
    """The POSIX time of a date that :func:`utc_date` wrote (the start of its minute).

    >>> parse_utc_date(utc_date(dt.datetime(2026, 12, 15, 4, 31, 59, tzinfo=dt.UTC)))
    1797309060.0
    """
    return dt.datetime.strptime(text, DATE_FORMAT).replace(tzinfo=dt.UTC).timestamp()


def machine_description(*extra: str, versions: Iterable[str] = ()) -> str:
    """CPU model, core count, Python version, the versions of the distributions ``versions`` and ``extra``.

    ``versions=["torch"]`` adds ``torch 2.13.0+cpu`` from the installed package's metadata,
    without importing it (a distribution that is not installed reads ``torch (not installed)``).
    """
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    packages = []
    for name in versions:
        try:
            packages.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            packages.append(f"{name} (not installed)")
    return ", ".join([cpu, f"{os.cpu_count()} cores", f"Python {platform.python_version()}", *packages, *extra])


def command_line(argv: Sequence[str] | None = None) -> str:
    """The command this process ran as, for a console script: ``sb3-dfbt demo --out x``.

    ``argv`` defaults to ``sys.argv``; its first word is shortened to the program's name, and
    each word is quoted for a POSIX shell where it needs it, so the line can be pasted back.

    >>> command_line(["/venv/bin/sb3-dfbt", "demo", "--out", "my results"])
    "sb3-dfbt demo --out 'my results'"
    """
    argv = sys.argv if argv is None else argv
    return shlex.join([Path(argv[0]).name, *argv[1:]])


def script_command(script: str | os.PathLike[str], argv: Sequence[str] | None = None) -> str:
    """The command that runs ``script`` again from here: ``python <script, relative to the cwd> <args>``.

    ``argv`` (the arguments) defaults to this process's (``sys.argv[1:]``); each is quoted as
    by :func:`command_line`.

    >>> script_command(Path.cwd() / "benchmarks" / "run.py", ["--delays", "1:16/independent", "U(1,32) ordered"])
    "python benchmarks/run.py --delays 1:16/independent 'U(1,32) ordered'"
    """
    args = sys.argv[1:] if argv is None else list(argv)
    return shlex.join(["python", os.path.relpath(script), *args])


def header(title: str, *notes: str, command: str, machine: str, date: str | None = None) -> list[str]:
    """A report's first lines: ``# title``, then the command, the machine, the date and ``notes`` as bullets.

    Ends with an empty line, so the body follows as a paragraph of its own. ``date``
    defaults to now (:func:`utc_date`).

    >>> print("\\n".join(header("Overhead", "7 rounds", command="python b.py", machine="2 cores", date="today")))
    # Overhead
    <BLANKLINE>
    - command: `python b.py`
    - machine: 2 cores
    - date: today
    - 7 rounds
    <BLANKLINE>
    """
    fields = [("title", title), ("command", command), ("machine", machine), ("date", date)]
    for name, value in fields + [("note", note) for note in notes]:
        if value is not None and (not isinstance(value, str) or "\n" in value):
            raise ValueError(f"the header's {name} must be one line of text, not {value!r}")
    return [
        f"# {title}",
        "",
        f"- command: `{command}`",
        f"- machine: {machine}",
        f"- date: {date or utc_date()}",
        *(f"- {note}" for note in notes),
        "",
    ]


def slug(text: str) -> str:
    """``text`` as a file name: lower case, each character other than a letter or digit a ``-``, the ends
    stripped, then each ``--`` made one ``-`` (once: three in a row stay two). Committed run files are named by
    it, so it stays as it is.

    >>> slug("HalfCheetah-v5"), slug("DFBT-SAC (forecast)"), slug("U(1,32)"), slug("DFBT-SAC(1) (acted)")
    ('halfcheetah-v5', 'dfbt-sac-forecast', 'u-1-32', 'dfbt-sac-1--acted')
    """
    return "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-").replace("--", "-")


# -- tables -----------------------------------------------------------------------------------------------
def _columns(rows: Sequence[Row], columns: Sequence[str] | None, what: str) -> list[str]:
    """The columns of a table of ``rows``: ``columns``, or the first row's keys, which every row must have."""
    if columns is not None:
        columns = list(columns)
        if len(set(columns)) != len(columns):
            raise ValueError(f"{what}: a column is named twice in {columns}")
        return columns
    if not rows:
        raise ValueError(f"{what}: no rows, and no columns given")
    first = list(rows[0])
    for i, row in enumerate(rows[1:], start=1):
        if list(row) != first:
            missing, extra = [k for k in first if k not in row], [k for k in row if k not in first]
            problem = f"lacks {missing}" if missing else ""
            problem += (" and " if missing and extra else "") + (f"has {extra} besides" if extra else "")
            raise ValueError(
                f"{what}: row {i} {problem or 'has its keys in another order than'} row 0's keys {first}; "
                "give every row the same keys, or name the columns"
            )
    return first


def _cell(value: Any, spec: str | None, float_format: str, missing: str) -> str:
    if value is None:
        return missing
    if spec is not None and isinstance(value, numbers.Number) and not isinstance(value, bool):
        text = format(value, spec)
    elif isinstance(value, numbers.Real) and not isinstance(value, numbers.Integral):
        text = format(value, float_format)
    else:
        text = str(value)
    if "\n" in text:
        raise ValueError(f"a table cell must be one line, not {text!r}")
    return text.replace("|", "\\|")


def markdown_table(
    rows: Sequence[Row],
    columns: Sequence[str] | None = None,
    *,
    align: str | None = None,
    formats: Mapping[str, str] | None = None,
    float_format: str = ".3f",
    missing: str = MISSING,
) -> list[str]:
    """``rows`` as the lines of a Markdown table whose headers are the columns' names.

    Without ``columns``, the columns are the rows' keys, and every row must have the same
    keys in the same order. With ``columns``, the table shows those (a selection of the
    rows' keys, in that order): a row without one of them shows ``missing`` there, and a
    column that no row has is an error (a misspelt name).

    ``align`` has one letter per column: ``l`` (the default), ``r`` or ``c``. A cell is
    ``missing`` for ``None``, ``format(value, formats[column])`` for a number in a column
    of ``formats``, ``format(value, float_format)`` for any other non-integer number, and
    ``str(value)`` otherwise (``|`` escaped).
    """
    shown = _columns(rows, columns, "markdown_table")
    if columns is not None and rows:
        absent = [c for c in shown if not any(c in row for row in rows)]
        if absent:
            raise ValueError(f"markdown_table: no row has the column(s) {absent}; the rows have {list(rows[0])}")
    align = align or "l" * len(shown)
    if len(align) != len(shown) or set(align) - set(_ALIGN):
        raise ValueError(f"align={align!r}: give one of l, r, c for each of the {len(shown)} columns {shown}")
    formats = dict(formats or {})
    unknown = set(formats) - set(shown)
    if unknown:
        raise ValueError(f"formats name columns the table does not have: {sorted(unknown)} (it has {shown})")

    def line(cells: Iterable[str]) -> str:
        return "| " + " | ".join(cells) + " |"

    return [
        line(_cell(c, None, float_format, missing) for c in shown),
        "|" + "|".join(_ALIGN[a] for a in align) + "|",
        *(line(_cell(row.get(c), formats.get(c), float_format, missing) for c in shown) for row in rows),
    ]


def csv_text(rows: Sequence[Row], columns: Sequence[str] | None = None) -> str:
    """``rows`` as CSV (Python's ``csv`` dialect: ``\\r\\n`` line ends, ``None`` as an empty field).

    Without ``columns``, every row must have the same keys (the header). With ``columns``,
    a row may lack some of them (empty fields), but may have no other key: the CSV is the
    data itself, so nothing is dropped.
    """
    fields = _columns(rows, columns, "csv_text")
    for i, row in enumerate(rows):
        extra = [k for k in row if k not in fields]
        if extra:
            raise ValueError(f"csv_text: row {i} has {extra}, which are not among the columns {fields}")
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


# -- files ------------------------------------------------------------------------------------------------
def write_markdown(path: str | os.PathLike[str], lines: Iterable[str]) -> Path:
    """Write ``lines`` (one string each, no line ends) to ``path`` atomically, with a final line end."""
    lines = list(lines)
    bad = [line for line in lines if not isinstance(line, str)]
    if bad:
        raise TypeError(f"write_markdown takes lines of text; got {bad[0]!r}")
    return write_text_atomic(path, "\n".join(lines) + "\n")


def write_csv(path: str | os.PathLike[str], rows: Sequence[Row], columns: Sequence[str] | None = None) -> Path:
    """Write ``rows`` to ``path`` as CSV (:func:`csv_text`), atomically."""
    return write_text_atomic(path, csv_text(rows, columns))


def new_figure(figsize: tuple[float, float] = (6.4, 4.8)) -> Figure:
    """An empty figure of ``figsize`` inches, outside pyplot: add axes with ``fig.subplots(...)``.

    It belongs to no backend and no window, so making it changes nothing in the program's
    matplotlib state, and it is freed like any object (no ``plt.close``).
    """
    # Lazy on purpose: matplotlib (the [report] extra) costs a second to import, and only reports with figures need it.
    with needs_extra("report", "a figure (sb3_dfbt.report.new_figure)"):
        from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def save_figure(fig: Figure, path: str | os.PathLike[str], dpi: int = 120) -> Path:
    """Save ``fig`` to ``path`` atomically, in the format of the path's suffix (``.png``, ``.pdf``, ``.svg``)."""
    return save_figure_atomic(fig, path, dpi=dpi)


REFERENCE_COLOR = "0.45"  # the reference is grey, so no method's colour stands for it


def plot_learning_curves(
    ax: Axes,
    series: Mapping[str, Sequence[Curve]],
    *,
    reference: str | None = None,
    counts: bool = False,
    colors: Mapping[str, str] | None = None,
) -> None:
    """Draw learning curves on ``ax``: one line per series, the mean of its runs, in a band from their min to max.

    ``series[name]`` is that series' runs, one curve each: (step, return) points, the same
    steps in every run. A series with no runs is left out. ``reference`` is the series drawn
    dashed and grey (delay-free SAC); ``counts`` adds each series' number of runs to its label.
    ``colors`` fixes a series' colour (else matplotlib's next one), so that it is the same in every panel.
    """
    for name, curves in series.items():
        if not curves:
            continue
        steps = [[float(point[0]) for point in curve] for curve in curves]
        if any(s != steps[0] for s in steps[1:]):
            shown = [s[:3] + ["..."] if len(s) > 3 else s for s in steps]
            raise ValueError(f"the runs of {name!r} were evaluated at different steps ({shown}): no mean of them")
        values = np.array([[float(point[1]) for point in curve] for curve in curves])
        label = f"{name} ({len(curves)})" if counts else name
        color = REFERENCE_COLOR if name == reference else (colors or {}).get(name)
        style = "--" if name == reference else "-"
        (line,) = ax.plot(steps[0], values.mean(0), label=label, linestyle=style, color=color)
        ax.fill_between(steps[0], values.min(0), values.max(0), color=line.get_color(), alpha=0.15)


def learning_curve_figure(
    panels: Mapping[str, Mapping[str, Sequence[Curve]]],
    *,
    reference: str | None = None,
    counts: bool = False,
    xlabel: str = "env steps",
    ylabel: str = "return",
    panel_size: tuple[float, float] = (5.0, 3.8),
) -> Figure:
    """Learning curves side by side: one panel per key of ``panels`` (its title), drawn by
    :func:`plot_learning_curves` from ``panels[title]``, each series in the same colour in every panel.
    The legend is on the first panel, or on every panel with ``counts`` (each panel has its own counts)."""
    if not panels:
        raise ValueError("learning_curve_figure: no panels to draw")
    names = [n for n in dict.fromkeys(n for series in panels.values() for n in series) if n != reference]
    colors = {name: f"C{i % 10}" for i, name in enumerate(names)}
    fig = new_figure((panel_size[0] * len(panels), panel_size[1]))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (title, series) in zip(axes, panels.items(), strict=True):
        try:
            plot_learning_curves(ax, series, reference=reference, counts=counts, colors=colors)
        except ValueError as err:
            raise ValueError(f"learning_curve_figure, panel {title!r}: {err}") from None
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    for ax in axes if counts else axes[:1]:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
