"""The report's index.html: plain HTML and inline CSS, no network resources."""

from __future__ import annotations

import json
from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Any

#: Pair rows shown in the page; the full table is always in pairs.csv.
MAX_PAIR_ROWS = 200

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #1a1a1a;
       max-width: 1100px; margin: 2em auto; padding: 0 1em; line-height: 1.45; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 2em; }
p.lead { color: #444; margin-top: 0; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.92em; }
th, td { border: 1px solid #d0d0d0; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.flag td { background: #fbe3d6; }
.flag { color: #b34700; font-weight: bold; }
.warning { border: 2px solid #D55E00; background: #fff4ec; padding: 0.6em 1em; margin: 1em 0; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { color: #333; font-size: 0.95em; margin-top: 0.3em; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""


@dataclass
class Table:
    """A titled table for the page.

    Attributes
    ----------
    title : str
    columns : list of str
    rows : list of list
        Cell values; floats are formatted with 4 significant digits.
    flagged : list of bool
        Rows to highlight (same length as ``rows``), e.g. uncertified pairs.
    note : str
        Sentence shown under the title.
    """

    title: str
    columns: list[str]
    rows: list[list[Any]]
    flagged: list[bool]
    note: str = ""


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "<td>yes</td>" if value else "<td>no</td>"
    if isinstance(value, float):
        return f'<td class="num">{value:.4g}</td>'
    if isinstance(value, int):
        return f'<td class="num">{value}</td>'
    return f"<td>{escape(str(value))}</td>"


def _table(table: Table) -> str:
    out = [f"<h3>{escape(table.title)}</h3>"]
    if table.note:
        out.append(f"<p>{escape(table.note)}</p>")
    if not table.rows:
        out.append("<p>None.</p>")
        return "\n".join(out)
    out.append("<table>")
    out.append("<tr>" + "".join(f"<th>{escape(c)}</th>" for c in table.columns) + "</tr>")
    for row, flag in zip(table.rows, table.flagged):
        cls = ' class="flag"' if flag else ""
        out.append(f"<tr{cls}>" + "".join(_cell(v) for v in row) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _parameter_value(value: Any) -> str:
    if isinstance(value, (dict, list, tuple)):
        return json.dumps(value, sort_keys=True, default=str)
    return str(value)


def write_index(
    path: Path,
    *,
    title: str,
    lead: str,
    summary: list[tuple[str, Any]],
    figures: list[tuple[str, str, str]],
    not_rendered: list[tuple[str, str]],
    tables: list[Table],
    parameters: dict[str, Any],
    downloads: list[tuple[str, str]],
) -> None:
    """Write the report page.

    Parameters
    ----------
    path : Path
        ``index.html``; every link in it is relative to its folder.
    summary : list of (label, value)
        The key numbers, shown first.
    figures : list of (file name, title, caption)
        Only files that exist; each is shown and linked.
    not_rendered : list of (title, reason)
        Figures that could not be made, with the reason, shown in a warning box.
    tables : list of Table
    parameters : dict
        The run's parameters, one row each, in order (label -> text).
    downloads : list of (file name, description)
        Other files of the report (CSV tables), linked.
    """
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{escape(title)}</title>",
        f"<style>{_CSS}</style>",
        "</head>",
        "<body>",
        f"<h1>{escape(title)}</h1>",
        f'<p class="lead">{escape(lead)}</p>',
    ]
    if not_rendered:
        parts.append('<div class="warning"><strong>Some figures could not be rendered.</strong> '
                     "The numeric results and the other figures are complete.<ul>")
        for name, reason in not_rendered:
            parts.append(f"<li><strong>{escape(name)}</strong>: {escape(reason)}</li>")
        parts.append("</ul></div>")
    parts.append("<h2>Summary</h2>")
    parts.append("<table>")
    for label, value in summary:
        parts.append(f"<tr><th>{escape(str(label))}</th>{_cell(value)}</tr>")
    parts.append("</table>")
    parts.append("<h2>Figures</h2>")
    for number, (name, fig_title, caption) in enumerate(figures, start=1):
        href = escape(name, quote=True)
        parts.append(
            f'<figure id="{escape(Path(name).stem, quote=True)}"><a href="{href}"><img src="{href}" '
            f'alt="{escape(fig_title, quote=True)}"></a>'
            f"<figcaption><strong>Figure {number}. {escape(fig_title)}.</strong> {escape(caption)}</figcaption></figure>"
        )
    parts.append("<h2>Certificates, mirroring and synchronisation</h2>")
    parts.extend(_table(t) for t in tables)
    parts.append("<h2>Run parameters</h2>")
    parts.append("<table>")
    for key in parameters:
        parts.append(f"<tr><th>{escape(str(key))}</th><td><code>{escape(_parameter_value(parameters[key]))}</code></td></tr>")
    parts.append("</table>")
    if downloads:
        parts.append("<h2>Files</h2><ul>")
        for name, description in downloads:
            parts.append(f'<li><a href="{escape(name, quote=True)}">{escape(name)}</a>: {escape(description)}</li>')
        parts.append("</ul>")
    parts.append("</body></html>")
    Path(path).write_text("\n".join(parts) + "\n", encoding="utf-8")
