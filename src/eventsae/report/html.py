"""The report page: one self-contained HTML file (inline CSS, figures as base64 PNG).

No external URL, script or font is referenced, so the page works offline and can be
mailed as one file; links to the CSV/Markdown/SVG files next to it are relative.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field

import numpy as np

from eventsae.report.figures import ReportFigure
from eventsae.report.tables import RANKING_TITLES, ReportTable

CSS = """
:root { --fg:#1d1f23; --muted:#5f6670; --line:#d9dde3; --bg:#ffffff; --panel:#f6f7f9; --accent:#1f5fa8; --bad:#b3261e; --good:#1b6e3a; }
* { box-sizing: border-box; }
body { margin:0; font: 14px/1.45 -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif; color:var(--fg); background:var(--bg); }
header { background:#14213d; color:#fff; padding:22px 32px 16px; }
header h1 { margin:0 0 4px; font-size:22px; font-weight:600; }
header .meta { color:#c9d3e6; font-size:12.5px; }
nav { position:sticky; top:0; z-index:5; background:#fff; border-bottom:1px solid var(--line); padding:6px 32px; font-size:12.5px; }
nav a { color:var(--accent); text-decoration:none; margin-right:14px; white-space:nowrap; line-height:2; }
nav a.off { color:var(--muted); }
main { max-width:1240px; margin:0 auto; padding:8px 32px 48px; }
section { border-bottom:1px solid var(--line); padding:18px 0 10px; }
h2 { font-size:18px; margin:6px 0 8px; font-weight:600; }
h3 { font-size:14.5px; margin:16px 0 6px; font-weight:600; }
p.lead { color:var(--muted); margin:2px 0 10px; max-width:960px; }
.not-run { background:#fff6e5; border:1px solid #f0c36d; border-radius:6px; padding:8px 12px; color:#6b4e00; max-width:960px; }
.note { color:var(--muted); font-size:12.5px; }
.cards { display:flex; flex-wrap:wrap; gap:14px; margin:10px 0; }
.card { border:1px solid var(--line); border-radius:8px; padding:12px 16px; background:var(--panel); min-width:300px; flex:1 1 340px; }
.card h3 { margin-top:0; }
.big { font-size:22px; font-weight:600; }
.neg { color:var(--bad); } .pos { color:var(--good); }
.table-wrap { overflow-x:auto; margin:6px 0 4px; max-width:100%; }
table.data { border-collapse:collapse; font-size:12.5px; font-variant-numeric: tabular-nums; }
table.data th, table.data td { border-bottom:1px solid var(--line); padding:4px 9px; text-align:right; white-space:nowrap; }
table.data th { background:var(--panel); position:sticky; top:0; font-weight:600; }
table.data td:first-child, table.data th:first-child, table.data td.txt, table.data th.txt { text-align:left; }
table.data tr:nth-child(even) td { background:#fbfbfc; }
table.mini td, table.mini th { padding:2px 8px; font-size:12.5px; text-align:left; }
.files { font-size:12px; color:var(--muted); margin-bottom:10px; }
.files a { color:var(--accent); }
figure { margin:10px 0 18px; }
figure img { max-width:100%; height:auto; border:1px solid var(--line); border-radius:4px; background:#fff; }
figcaption { color:var(--muted); font-size:12.5px; max-width:960px; margin-top:4px; }
details { margin:8px 0; } details pre { background:var(--panel); padding:10px; border-radius:6px; overflow-x:auto; font-size:11.5px; }
footer { color:var(--muted); font-size:12px; padding:16px 32px; }
"""

TEXT_COLUMNS = {"Policy", "Site", "Ranking", "Intervention", "Probe input", "Stage", "Status", "Suite", "Task", "Cluster",
                "Off-target task", "SAE size", "SR per seed"}


@dataclass
class Section:
    id: str
    title: str
    lead: str = ""
    tables: list[ReportTable] = field(default_factory=list)
    figures: list[ReportFigure] = field(default_factory=list)
    not_run: str = ""  # reason shown when nothing is there
    notes: list[str] = field(default_factory=list)
    extra_html: str = ""

    @property
    def empty(self) -> bool:
        return not (self.tables or self.figures or self.extra_html)

    @property
    def status(self) -> str:
        return "not run" if self.empty else "ok"


def e(text) -> str:
    return html.escape(str(text), quote=True)


def table_html(t: ReportTable, heading: bool = True) -> str:
    df = t.display()
    cols = list(df.columns)
    head = "".join(f'<th class="txt">{e(c)}</th>' if c in TEXT_COLUMNS else f"<th>{e(c)}</th>" for c in cols)
    body = []
    for row in df.itertuples(index=False):
        cells = []
        for c, v in zip(cols, row):
            cls = ' class="txt"' if c in TEXT_COLUMNS else ""
            cells.append(f"<td{cls}>{e(v)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    files = (f'<div class="files">Files: <a href="tables/{e(t.id)}.csv">tables/{e(t.id)}.csv</a> · '
             f'<a href="tables/{e(t.id)}.md">tables/{e(t.id)}.md</a></div>')
    missing = f'<p class="note">Not run for: {e(", ".join(t.missing))}.</p>' if t.missing else ""
    cap = f'<p class="note">{e(t.caption)}</p>' if t.caption else ""
    head_html = f"<h3>{e(t.title)}</h3>" if heading else ""
    return (f'{head_html}{cap}<div class="table-wrap"><table class="data" data-table="{e(t.id)}">'
            f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>{missing}{files}")


def figure_html(f: ReportFigure) -> str:
    b64 = base64.b64encode(f.png).decode("ascii")
    return (f'<figure id="fig-{e(f.id)}"><h3>{e(f.title)}</h3>'
            f'<img data-figure="{e(f.id)}" alt="{e(f.alt)}" src="data:image/png;base64,{b64}">'
            f'<figcaption>{e(f.caption)} <span class="files">(<a href="figures/{e(f.id)}.png">PNG</a> · '
            f'<a href="figures/{e(f.id)}.svg">SVG</a>)</span></figcaption></figure>')


def section_html(s: Section) -> str:
    parts = [f'<section id="{e(s.id)}" data-status="{e(s.status)}"><h2>{e(s.title)}</h2>']
    if s.lead:
        parts.append(f'<p class="lead">{e(s.lead)}</p>')
    if s.empty:
        parts.append(f'<p class="not-run" data-not-run="{e(s.id)}">Not run: {e(s.not_run or "no data in this run directory")}</p>')
    parts.append(s.extra_html)
    for n in s.notes:
        parts.append(f'<p class="note">{e(n)}</p>')
    parts += [table_html(t, heading=t.title != s.title) for t in s.tables]
    parts += [figure_html(f) for f in s.figures]
    parts.append("</section>")
    return "".join(parts)


def _sr(v) -> str:
    if v is None or not np.isfinite(v[0]):
        return "n/a"
    return f"{100 * v[0]:.1f}% [{100 * v[1]:.1f}, {100 * v[2]:.1f}]"


def _dsr(v) -> str:
    if v is None or not np.isfinite(v[0]):
        return "n/a"
    cls = "neg" if v[2] < 0 else ("pos" if v[1] > 0 else "")
    return f'<span class="{cls}">{100 * v[0]:+.1f} pp [{100 * v[1]:+.1f}, {100 * v[2]:+.1f}]</span>'


def _p(v) -> str:
    if v is None or not np.isfinite(v):
        return "—"
    return f"{v:.3f}" if v >= 0.001 else f"{v:.1e}"


def headline_html(items: list[dict]) -> str:
    cards = []
    for it in items:
        rows = []
        if "raw_sr" in it:
            n = f" · {it['n_trials']} rollouts per condition" if it.get("n_trials") else ""
            rows.append(f'<div>Raw SR (no hooks): <span class="big">{e(_sr(it["raw_sr"]))}</span><span class="note">{e(n)}</span></div>')
        if it["hooked"]:
            rows.append('<table class="mini"><tr><th>Hooked at</th><th>SR with SAE reconstruction</th></tr>' + "".join(
                f"<tr><td>{e(h['site'])}</td><td>{e(_sr(h['sr']))}</td></tr>" for h in it["hooked"]) + "</table>")
        if it.get("primary"):
            pr = it["primary"]
            where = f" at {pr['site']}" if pr.get("site") else ""
            rows.append(f'<div class="primary" data-verdict="{e(pr["verdict"])}"><b>Primary contrast (pre-registered)'
                        f'{e(where)}:</b> {e(pr["text"])}</div>')
        if it["zero_out"]:
            site = it.get("zero_out_site") or ""
            rows.append(f'<table class="mini"><tr><th>Zero-out ranking ({e(site)}), exploratory</th>'
                        f"<th>ΔSR, paired 95% interval</th><th>p vs baseline (Holm)</th></tr>" + "".join(
                            f"<tr><td>{e(RANKING_TITLES.get(z['ranking'], z['ranking']))}</td><td>{_dsr(z['delta_sr'])}</td>"
                            f"<td>{_p(z.get('p_vs_baseline'))} ({_p(z.get('p_vs_baseline_holm'))})</td></tr>"
                            for z in it["zero_out"]) + "</table>")
        if not rows:
            rows.append('<p class="note">No closed-loop results yet.</p>')
        cards.append(f'<div class="card" data-policy="{e(it["policy"])}"><h3>{e(it["policy"])}</h3>{"".join(rows)}</div>')
    return f'<div class="cards">{"".join(cards)}</div>'


def page(title: str, meta_line: str, sections: list[Section], config_json: str, footer: str) -> str:
    off = ' class="off"'
    nav = " ".join(f'<a href="#{e(s.id)}"{off if s.empty else ""}>{e(s.title)}</a>' for s in sections)
    body = "".join(section_html(s) for s in sections)
    details = (f"<details><summary>Configuration of this run</summary><pre>{e(config_json)}</pre></details>"
               if config_json else "")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{e(title)}</title><link rel=\"icon\" href=\"data:,\"><style>{CSS}</style></head><body>"
            f"<header><h1>{e(title)}</h1><div class=\"meta\">{e(meta_line)}</div></header>"
            f"<nav>{nav}</nav><main>{body}{details}</main><footer>{e(footer)}</footer></body></html>\n")


__all__ = ["Section", "page", "headline_html", "table_html", "figure_html"]
