"""Writers for the report's text outputs: Markdown, HTML and LaTeX tables, and a small document
model (:class:`Doc`) rendered both to ``index.md`` and to a self-contained ``index.html``.

No template engine or ``tabulate`` is needed; every cell is escaped for its format.
"""

from __future__ import annotations

import html
import re
from typing import Sequence

import pandas as pd

CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1200px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}h3{margin-top:1.5em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:.85em}
th,td{border:1px solid #ccc;padding:.25em .5em;text-align:right;white-space:nowrap}
th{background:#f2f2f2}td:first-child,th:first-child,td.t{text-align:left}
tr:nth-child(even) td{background:#fafafa}
figure{margin:1em 0 2em}figure img{max-width:100%;border:1px solid #ddd}figure.empty img{max-width:420px}
figcaption{font-size:.9em;color:#444;margin-top:.3em}
.caption{font-size:.9em;color:#444}.note{font-size:.85em;color:#666}
.warning{background:#fff4e5;border-left:4px solid #e08a00;padding:.4em .7em}
code{background:#f4f4f4;padding:0 .2em}
.table-wrap{overflow-x:auto}
"""


def write_csv(df: pd.DataFrame, path) -> None:
    """A report CSV. Twelve significant digits: a difference of two means keeps its value (-93.45) and
    loses the float noise of the subtraction (-93.45000000000005)."""
    df.to_csv(path, index=False, float_format="%.12g")


def _md_cell(x) -> str:
    return str(x).replace("|", "\\|").replace("\n", " ")


def md_table(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table (index not shown)."""
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(_md_cell(c) for c in cols) + " |",
             "|" + "|".join(":---" if i == 0 else "---:" for i in range(len(cols))) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_md_cell(v) for v in row) + " |")
    return "\n".join(lines)


_NUMERIC = re.compile(r"^\s*([-+−]?\d|—$|nan$)")


def _td(value) -> str:
    text = str(value)
    cls = "" if _NUMERIC.match(text) else ' class="t"'
    return f"<td{cls}>{html.escape(text)}</td>"


def html_table(df: pd.DataFrame) -> str:
    """An HTML table; text cells are left-aligned, numbers (and "—") right-aligned."""
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
    body = "".join("<tr>" + "".join(_td(v) for v in row) + "</tr>" for row in df.itertuples(index=False))
    return f'<div class="table-wrap"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


_LATEX_SPECIAL = {"&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{", "}": r"\}",
                  "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\\": r"\textbackslash{}"}


def latex_escape(text) -> str:
    s = "".join(_LATEX_SPECIAL.get(ch, ch) for ch in str(text))
    return (s.replace("±", r"$\pm$").replace("—", "---").replace("†", r"$^\dagger$")
            .replace("η", r"$\eta$").replace("κ", r"$\kappa$").replace("×", r"$\times$"))


def latex_table(df: pd.DataFrame, caption: str, label: str, groups: Sequence[tuple[str, int]] | None = None) -> str:
    """A booktabs ``table`` environment; ``groups`` adds a header row of (title, column span)."""
    cols = list(df.columns)
    lines = [r"\begin{table}[ht]", r"\centering", rf"\caption{{{latex_escape(caption)}}}",
             rf"\label{{{label}}}", r"\begin{tabular}{l" + "r" * (len(cols) - 1) + "}", r"\toprule"]
    if groups:
        cells, rules, start = [], [], 1
        for title, span in groups:
            cells.append(rf"\multicolumn{{{span}}}{{c}}{{{latex_escape(title)}}}" if span > 1 else latex_escape(title))
            if title:
                rules.append(rf"\cmidrule(lr){{{start}-{start + span - 1}}}")
            start += span
        lines += [" & ".join(cells) + r" \\", " ".join(rules)]
    lines.append(" & ".join(latex_escape(c) for c in cols) + r" \\")
    lines.append(r"\midrule")
    for row in df.itertuples(index=False):
        lines.append(" & ".join(latex_escape(v) for v in row) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}", ""]
    return "\n".join(lines)


def _inline_html(text: str) -> str:
    s = html.escape(text)
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", r'<a href="\2">\1</a>', s)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", s)


class Doc:
    """An ordered list of blocks (headings, paragraphs, tables, figures, lists)."""

    def __init__(self, title: str):
        self.title = title
        self.blocks: list[tuple] = []

    def h(self, level: int, text: str, anchor: str | None = None):
        self.blocks.append(("h", level, text, anchor))

    def p(self, text: str, cls: str | None = None):
        self.blocks.append(("p", text, cls))

    def items(self, lines: Sequence[str]):
        self.blocks.append(("ul", list(lines)))

    def table(self, df: pd.DataFrame, caption: str | None = None):
        self.blocks.append(("table", df, caption))

    def figure(self, src: str, caption: str, alt: str, cls: str | None = None):
        """``src`` is relative to the document's folder."""
        self.blocks.append(("img", src, caption, alt, cls))

    def to_markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            if b[0] == "h":
                out += ([f'<a id="{b[3]}"></a>', ""] if b[3] else []) + ["#" * b[1] + " " + b[2], ""]
            elif b[0] == "p":
                out += [b[1], ""]
            elif b[0] == "ul":
                out += [f"- {x}" for x in b[1]] + [""]
            elif b[0] == "table":
                if b[2]:
                    out += [f"*{b[2]}*", ""]
                out += [md_table(b[1]) if len(b[1].columns) else "(empty)", ""]
            elif b[0] == "img":
                out += [f"![{b[3]}]({b[1]})", "", f"*{b[2]}*", ""]
        return "\n".join(out)

    def to_html(self) -> str:
        body = [f"<h1>{html.escape(self.title)}</h1>"]
        for b in self.blocks:
            if b[0] == "h":
                aid = f' id="{html.escape(b[3])}"' if b[3] else ""
                body.append(f"<h{b[1]}{aid}>{html.escape(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                cls = f' class="{b[2]}"' if b[2] else ""
                body.append(f"<p{cls}>{_inline_html(b[1])}</p>")
            elif b[0] == "ul":
                body.append("<ul>" + "".join(f"<li>{_inline_html(x)}</li>" for x in b[1]) + "</ul>")
            elif b[0] == "table":
                if b[2]:
                    body.append(f'<p class="caption">{_inline_html(b[2])}</p>')
                body.append(html_table(b[1]))
            elif b[0] == "img":
                cls = f' class="{b[4]}"' if b[4] else ""
                body.append(f'<figure{cls}><img src="{html.escape(b[1])}" alt="{html.escape(b[3])}">'
                            f"<figcaption>{_inline_html(b[2])}</figcaption></figure>")
        return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
                f"<title>{html.escape(self.title)}</title><style>{CSS}</style></head>\n<body>\n"
                + "\n".join(body) + "\n</body></html>\n")
