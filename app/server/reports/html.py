"""The session report as one self-contained, printable HTML page (A4).

Nothing is loaded from anywhere: the style is inline, the heat map a table of shaded
cells (its counts stay text, for a screen reader and for search), and the page's own
Content-Security-Policy forbids scripts, so a subject code or a world's name cannot run
as code wherever the file is opened. Printed, page 1 is the summary (session, settings,
Table III, statistics); the heat map, dose and safety start page 2; the trial table
follows on landscape pages, its header repeated on each.
"""

from collections.abc import Iterable, Sequence
from html import escape

from app.server.reports import text
from app.server.reports.content import SessionReport
from app.server.reports.heatmap import shade

STYLE = """
:root { --ink: #1b2330; --muted: #6b7280; --rule: #c5ccd6; --head: #e8ecf1;
  --stripe: #f5f7fa; --warn: #8a1c1c; --warn-fill: #fdecec; }
* { box-sizing: border-box; }
html { background: #eef1f4; }
body { margin: 0; color: var(--ink); font: 10pt/1.4 "DejaVu Sans", "Segoe UI", Helvetica,
  Arial, sans-serif; }
main { max-width: 210mm; margin: 8mm auto; padding: 14mm 16mm; background: #fff;
  box-shadow: 0 1px 4px rgb(0 0 0 / 15%); }
h1 { font-size: 19pt; margin: 0 0 1mm; }
.subtitle { font-size: 11pt; color: var(--muted); margin: 0 0 4mm; }
h2 { font-size: 12pt; margin: 6mm 0 2mm; padding-bottom: 1mm;
  border-bottom: 0.6pt solid var(--rule); }
.warning { border: 1.2pt solid var(--warn); background: var(--warn-fill); color: var(--warn);
  font-weight: bold; padding: 2.5mm 3mm; margin: 2mm 0 3mm; }
.items { display: grid; grid-template-columns: max-content 1fr max-content 1fr;
  gap: 1mm 4mm; margin: 0; }
.items dt { color: var(--muted); }
.items dd { margin: 0; }
table { border-collapse: collapse; width: 100%; font-size: 9pt; }
th, td { padding: 1mm 1.5mm; text-align: left; vertical-align: top; }
thead th { background: var(--head); border-bottom: 0.8pt solid var(--ink); }
tbody tr:nth-child(even) { background: var(--stripe); }
tfoot td, tfoot th { font-weight: bold; border-top: 0.8pt solid var(--ink); }
.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.muted { color: var(--muted); }
.note { color: var(--muted); font-size: 8.5pt; margin: 1.5mm 0 0; }
table.heat { width: auto; border-collapse: separate; border-spacing: 2px; }
table.heat td { width: 16mm; height: 9mm; text-align: center; vertical-align: middle;
  font-variant-numeric: tabular-nums; }
table.heat td.diag { box-shadow: inset 0 0 0 1.5pt var(--ink); }
table.heat thead th { background: none; border: none; font-weight: normal; font-size: 8pt;
  text-align: center; vertical-align: bottom; }
table.heat tbody th { font-weight: normal; white-space: nowrap; text-align: right;
  vertical-align: middle; }
table.heat tr { background: none !important; }
table.heat td.axis { font-size: 7.5pt; color: var(--muted); text-align: right;
  vertical-align: bottom; width: auto; }
.generated { color: var(--muted); font-size: 8pt; margin: -3mm 0 4mm; }
@page { size: A4; margin: 14mm 15mm 16mm; }
@page trials { size: A4 landscape; }
@media print {
  html { background: none; }
  body { font-size: 9.5pt; }
  main { max-width: none; margin: 0; padding: 0; box-shadow: none; }
  * { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
  .new-page { break-before: page; }
  h2 { break-after: avoid; }
  section { break-inside: avoid; }
  section.long { break-inside: auto; }
  #trials { page: trials; }  /* a named page: landscape, and a new sheet */
  tr { break-inside: avoid; }
  thead { display: table-header-group; }
}
"""

# The page may use its own inline style and data images, and nothing else.
CSP = "default-src 'none'; style-src 'unsafe-inline'; img-src data:"


def _e(value: object) -> str:
    return escape(str(value), quote=True)


def _items(items: Iterable[tuple[str, str]]) -> str:
    pairs = "".join(f"<dt>{_e(label)}</dt><dd>{_e(value)}</dd>" for label, value in items)
    return f'<dl class="items">{pairs}</dl>'


def _row(cells: Sequence[str], numeric: frozenset[int], tag: str = "td") -> str:
    out = []
    for i, value in enumerate(cells):
        cls = ' class="num"' if i in numeric else ""
        scope = ' scope="col"' if tag == "th" else ""
        out.append(f"<{tag}{cls}{scope}>{_e(value)}</{tag}>")
    return "".join(out)


def _table(table: text.Table, caption: str = "") -> str:
    head = f"<thead><tr>{_row(table.header, table.numeric, 'th')}</tr></thead>"
    rows = []
    for i, row in enumerate(table.rows):
        cls = ' class="muted"' if i in table.muted else ""
        rows.append(f"<tr{cls}>{_row(row, table.numeric)}</tr>")
    foot = ""
    if table.footer is not None:
        foot = f"<tfoot><tr>{_row(table.footer, table.numeric)}</tr></tfoot>"
    cap = f"<caption hidden>{_e(caption)}</caption>" if caption else ""
    return f"<table>{cap}{head}<tbody>{''.join(rows)}</tbody>{foot}</table>"


def _heatmap(report: SessionReport) -> str:
    names = [report.name(slug) for slug in report.labels]
    matrix = report.results.confusion
    largest = max((max(row) for row in matrix), default=0)
    head = "".join(f'<th scope="col">{_e(name)}</th>' for name in names)
    rows = []
    for i, (truth, counts) in enumerate(zip(names, matrix, strict=True)):
        cells = []
        for j, count in enumerate(counts):
            background, ink = shade(count, largest)
            cls = ' class="diag"' if i == j else ""
            label = f"presented {truth}, answered {names[j]}: {count}"
            cells.append(
                f'<td{cls} style="background:{background};color:{ink}" '
                f'title="{_e(label)}" aria-label="{_e(label)}">{count or ""}</td>'
            )
        rows.append(f'<tr><th scope="row">{_e(truth)}</th>{"".join(cells)}</tr>')
    return (
        '<table class="heat" id="confusion"><thead><tr>'
        '<td class="axis">presented ↓<br>answered →</td>'
        f"{head}</tr></thead>"
        f"<tbody>{''.join(rows)}</tbody></table>"
        f'<p class="note">{_e(text.HEATMAP_NOTE)} The darkest holds {largest}.</p>'
    )


def _dose(report: SessionReport) -> str:
    items = text.dose_items(report)
    if items is None:
        return f"<p>{_e(text.DOSE_NOT_RECORDED)}</p>"
    note = text.dose_note(report)
    return _items(items) + (f'<p class="note">{_e(note)}</p>' if note else "")


def _safety(report: SessionReport) -> str:
    parts = [f"<p>{_e(text.safety_counts(report))}</p>"]
    if report.safety.incomplete:
        parts.append(f'<p class="warning">{_e(text.SAFETY_INCOMPLETE)}</p>')
    if report.safety.entries:
        parts.append(_table(text.safety_table(report), "Safety events"))
    return "".join(parts)


def render_html(report: SessionReport) -> str:
    """The report as a complete HTML document."""
    warning = (
        f'<p class="warning" role="alert">{_e(text.NOT_BLIND)}</p>' if (report.reproducible) else ""
    )
    title = f"{text.TITLE}: session #{report.session_id}, subject {report.subject_code}"
    body = f"""
<main>
<h1>{_e(text.TITLE)}</h1>
<p class="subtitle">{_e(text.subtitle(report))}</p>
<p class="generated">{_e(text.generated(report))}</p>
{warning}
<section><h2>Session</h2>{_items(text.session_items(report))}</section>
<section><h2>Settings</h2>{_items(text.settings_items(report))}</section>
<section id="table-iii"><h2>Table III: success rate per world</h2>
{_table(text.table_iii(report), "Success rate per world")}
<p class="note">{_e(text.TABLE_III_NOTE)}</p></section>
<section id="statistics"><h2>Statistics</h2>{_items(text.statistics_items(report))}
<p class="note">{_e(text.STATISTICS_NOTE)}</p></section>
<section class="new-page" id="heat-map"><h2>Confusion heat map</h2>{_heatmap(report)}</section>
<section id="dose"><h2>Dose</h2>{_dose(report)}</section>
<section id="safety" class="long"><h2>Safety summary</h2>{_safety(report)}</section>
<section id="trials" class="long"><h2>Trials</h2>
{_table(text.trial_table(report), "Trials in presentation order")}
<p class="note">{_e(text.TRIALS_NOTE)}</p></section>
</main>"""
    return (
        "<!doctype html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        '<meta name="generator" content="exoworlds">'
        f"<title>{_e(title)}</title><style>{STYLE}</style></head>"
        f"<body>{body}\n</body></html>\n"
    )
