"""Current figures: every measuring command writes its rows as JSON (``factory bench --json``),
and docs/figures.md is one table rendered from those files (``factory report``), so each
figure names its card, commit and command and none is typed by hand.

    factory bench --robot sawyer --device cuda:0 --json docs/figures/bench-sawyer-cuda.json
    factory report                      # renders docs/figures.md from docs/figures/*.json
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from tabulate import tabulate

from .devices import command_line, git_commit
from .files import atomic_write_text

__all__ = ["write_figures", "render_figures", "render_docs", "format_value", "markdown_table"]


def write_figures(path, rows: list[dict], command: str | None = None) -> Path:
    """Write ``rows`` (each ``figure``, ``value``, ``unit``, ``card``; more keys are kept) with
    the command line, the commit and the date."""
    for r in rows:
        missing = {"figure", "value", "card"} - set(r)
        if missing:
            raise ValueError(f"Expected a figure row with {sorted(missing)}. Got {sorted(r)}")
    record = {"command": command or command_line(), "commit": git_commit(),
              "date": time.strftime("%Y-%m-%d"), "rows": rows}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record, indent=1) + "\n")
    return path


def markdown_table(rows, headers, align: str = "") -> str:
    """A Markdown (pipe) table of ``rows`` under ``headers``, cells as given (no number parsing);
    ``align``: one letter per column, ``l`` or ``r`` (missing letters: left)."""
    align = align.ljust(len(headers), "l")
    return tabulate(rows, headers, tablefmt="pipe", disable_numparse=True,
                    colalign=["right" if c == "r" else "left" for c in align])


def format_value(v) -> str:
    """A figure's number as the tables print it: thousands separated from 100 up, else three
    significant digits; anything else as it is."""
    if isinstance(v, (int, float)) and abs(v) >= 100:
        return f"{v:,.0f}"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _value(r: dict) -> str:
    text = format_value(r["value"])
    return f"{text} {r['unit']}" if r.get("unit") else text


def render_figures(paths) -> str:
    """One Markdown table (figure, value, card, commit, command) over the JSON files, in the
    order given; a commit with uncommitted changes says so."""
    rows = []
    for p in paths:
        rec = json.loads(Path(p).read_text())
        head, _, rest = rec["commit"].partition(" ")
        commit = f"`{head[:7]}`" + (f" {rest}" if rest else "")
        rows += [[r["figure"], _value(r), r["card"], commit, f"`{rec['command']}`"] for r in rec["rows"]]
    return markdown_table(rows, ["figure", "value", "card", "commit", "command"], "lr") + "\n"


_HEADER = """# Current figures

Written by `factory report` from the JSON files in [figures/](figures/) (one per command:
`factory bench --json FILE` writes one); do not edit by hand. Each row: the figure, the card
or machine, the commit whose code produced it, and the command. A CPU card names the processor,
the cores used and whether it computes bfloat16 natively; "CPU x86_64 (2 cores)" in older rows
is the CI-class machine. Older commits stay named while a figure has not been measured again.

"""


def render_docs(docs="docs") -> Path:
    """``<docs>/figures.md`` from ``<docs>/figures/*.json`` (in file-name order)."""
    paths = sorted(Path(docs, "figures").glob("*.json"))
    if not paths:
        raise ValueError(f"{docs}/figures: no figure files (write one with 'factory bench --json')")
    path = Path(docs, "figures.md")
    atomic_write_text(path, _HEADER + render_figures(paths))
    return path
