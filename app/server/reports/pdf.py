"""The session report as a PDF (A4, reportlab): the same content and order as the HTML.

Page 1 holds who, when and how, Table III and the statistics, so one printed page
answers the study's question; the heat map, the dose and the safety summary follow, the
trial table last, on landscape pages. Every page has a running header and "page n of N".
"""

import io
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from xml.sax.saxutils import escape

import matplotlib
from reportlab import rl_config
from reportlab.lib import colors
from reportlab.lib.enums import TA_LEFT, TA_RIGHT
from reportlab.lib.pagesizes import A4, landscape
from reportlab.lib.styles import ParagraphStyle
from reportlab.lib.units import mm
from reportlab.lib.utils import ImageReader
from reportlab.pdfbase import pdfmetrics
from reportlab.pdfbase.ttfonts import TTFont
from reportlab.pdfgen.canvas import Canvas
from reportlab.platypus import (
    BaseDocTemplate,
    Flowable,
    Frame,
    Image,
    KeepTogether,
    NextPageTemplate,
    PageBreak,
    PageTemplate,
    Paragraph,
    Spacer,
    TableStyle,
)
from reportlab.platypus import Table as PdfTable

from app.server.reports import text
from app.server.reports.content import SessionReport
from app.server.reports.heatmap import heatmap_png

# Binary streams: a third smaller than ASCII85 and no encoding pass in pure Python.
rl_config.useA85 = 0

MARGIN = 16 * mm
FRAME_PADDING = 6  # points: platypus's frame insets its flowables this much
LEFT = MARGIN + FRAME_PADDING
WIDTH = A4[0] - 2 * LEFT
# The trial table is wide (up to ten columns, notes among them): it gets landscape pages.
WIDE = landscape(A4)
WIDE_WIDTH = WIDE[0] - 2 * LEFT
INK = colors.HexColor("#1b2330")
MUTED = colors.HexColor("#6b7280")
RULE = colors.HexColor("#c5ccd6")
HEAD_FILL = colors.HexColor("#e8ecf1")
STRIPE = colors.HexColor("#f5f7fa")
WARN_INK = colors.HexColor("#8a1c1c")
WARN_FILL = colors.HexColor("#fdecec")


@cache
def _fonts() -> tuple[str, str]:
    """DejaVu Sans, which matplotlib ships (so it is always there), for text beyond
    Latin-1 (subject codes and custom worlds may hold any); Helvetica otherwise."""
    folder = Path(matplotlib.get_data_path()) / "fonts" / "ttf"
    try:
        pdfmetrics.registerFont(TTFont("DejaVuSans", str(folder / "DejaVuSans.ttf")))
        pdfmetrics.registerFont(TTFont("DejaVuSans-Bold", str(folder / "DejaVuSans-Bold.ttf")))
    except Exception:  # a stripped matplotlib: the built-in font still writes Latin text
        return "Helvetica", "Helvetica-Bold"
    return "DejaVuSans", "DejaVuSans-Bold"


@dataclass(frozen=True)
class _Styles:
    body: ParagraphStyle
    small: ParagraphStyle
    cell: ParagraphStyle
    cell_right: ParagraphStyle
    head: ParagraphStyle
    head_right: ParagraphStyle
    label: ParagraphStyle
    title: ParagraphStyle
    subtitle: ParagraphStyle
    h2: ParagraphStyle
    warning: ParagraphStyle


@cache
def _styles() -> _Styles:
    regular, bold = _fonts()
    body = ParagraphStyle("body", fontName=regular, fontSize=9.5, leading=12.5, textColor=INK)
    cell = ParagraphStyle("cell", parent=body, fontSize=8.5, leading=10.5)
    head = ParagraphStyle("head", parent=cell, fontName=bold)
    return _Styles(
        body=body,
        small=ParagraphStyle("small", parent=body, fontSize=8, leading=10, textColor=MUTED),
        cell=cell,
        cell_right=ParagraphStyle("cell_right", parent=cell, alignment=TA_RIGHT),
        head=head,
        head_right=ParagraphStyle("head_right", parent=head, alignment=TA_RIGHT),
        label=ParagraphStyle("label", parent=cell, textColor=MUTED),
        title=ParagraphStyle(
            "title", parent=body, fontName=bold, fontSize=19, leading=23, spaceAfter=2
        ),
        subtitle=ParagraphStyle(
            "subtitle", parent=body, fontSize=11, leading=14, textColor=MUTED, spaceAfter=6
        ),
        h2=ParagraphStyle(
            "h2",
            parent=body,
            fontName=bold,
            fontSize=12,
            leading=15,
            spaceBefore=10,
            spaceAfter=4,
            keepWithNext=1,
            alignment=TA_LEFT,
        ),
        warning=ParagraphStyle("warning", parent=body, fontName=bold, textColor=WARN_INK),
    )


def _p(value: str, style: ParagraphStyle) -> Paragraph:
    return Paragraph(escape(value), style)


def _widths(weights: Sequence[float], width: float = WIDTH) -> list[float]:
    total = sum(weights)
    return [width * w / total for w in weights]


def _items(items: Sequence[tuple[str, str]], pairs_per_row: int = 2) -> PdfTable:
    """Label-value pairs in a grid, ``pairs_per_row`` pairs side by side."""
    s = _styles()
    rows = []
    for start in range(0, len(items), pairs_per_row):
        row: list = []
        for label, value in items[start : start + pairs_per_row]:
            row += [_p(label, s.label), _p(value, s.cell)]
        row += [""] * (2 * pairs_per_row - len(row))
        rows.append(row)
    widths = _widths([0.42, 0.58] * pairs_per_row)
    table = PdfTable(rows, colWidths=widths, hAlign="LEFT")
    table.setStyle(
        TableStyle(
            [
                ("VALIGN", (0, 0), (-1, -1), "TOP"),
                ("LEFTPADDING", (0, 0), (-1, -1), 3),
                ("TOPPADDING", (0, 0), (-1, -1), 2),
                ("BOTTOMPADDING", (0, 0), (-1, -1), 2),
                ("LINEBELOW", (0, 0), (-1, -1), 0.25, RULE),
            ]
        )
    )
    return table


def _table(table: text.Table, widths: Sequence[float]) -> PdfTable:
    """A text table with its header repeated on every page it spans."""
    s = _styles()

    def cells(row: Sequence[str], header: bool = False, muted: bool = False) -> list:
        out = []
        for i, value in enumerate(row):
            right = i in table.numeric
            if header:
                style = s.head_right if right else s.head
            else:
                style = s.cell_right if right else s.cell
                if muted:
                    style = ParagraphStyle("muted", parent=style, textColor=MUTED)
            out.append(_p(value, style))
        return out

    data = [cells(table.header, header=True)]
    data += [cells(row, muted=i in table.muted) for i, row in enumerate(table.rows)]
    commands = [
        ("VALIGN", (0, 0), (-1, -1), "TOP"),
        ("BACKGROUND", (0, 0), (-1, 0), HEAD_FILL),
        ("LINEBELOW", (0, 0), (-1, 0), 0.8, INK),
        ("ROWBACKGROUNDS", (0, 1), (-1, -1), [colors.white, STRIPE]),
        ("LEFTPADDING", (0, 0), (-1, -1), 3),
        ("RIGHTPADDING", (0, 0), (-1, -1), 3),
        ("TOPPADDING", (0, 0), (-1, -1), 2),
        ("BOTTOMPADDING", (0, 0), (-1, -1), 2.5),
    ]
    if table.footer is not None:
        data.append(
            [
                _p(v, s.head_right if i in table.numeric else s.head)
                for i, v in enumerate(table.footer)
            ]
        )
        commands += [
            ("LINEABOVE", (0, -1), (-1, -1), 0.8, INK),
            ("BACKGROUND", (0, -1), (-1, -1), colors.white),
        ]
    result = PdfTable(data, colWidths=list(widths), repeatRows=1, hAlign="LEFT")
    result.setStyle(TableStyle(commands))
    return result


def _warning(message: str) -> PdfTable:
    box = PdfTable([[_p(message, _styles().warning)]], colWidths=[WIDTH])
    box.setStyle(
        TableStyle(
            [
                ("BOX", (0, 0), (-1, -1), 1.2, WARN_INK),
                ("BACKGROUND", (0, 0), (-1, -1), WARN_FILL),
                ("LEFTPADDING", (0, 0), (-1, -1), 6),
                ("TOPPADDING", (0, 0), (-1, -1), 5),
                ("BOTTOMPADDING", (0, 0), (-1, -1), 6),
            ]
        )
    )
    return box


# Trial table columns by header, in mm, on a landscape page; "Notes" takes what is left.
TRIAL_MM = {
    "Trial": 12,
    "Status": 30,
    "World": 27,
    "Intensity (%)": 20,
    "Answer": 27,
    "Correct": 16,
    "Started": 19,
    "Ended": 19,
    "Exposure (s)": 21,
}


def _trial_widths(header: Sequence[str]) -> list[float]:
    widths = [TRIAL_MM.get(h, 0) * mm for h in header]
    flexible = [i for i, h in enumerate(header) if h not in TRIAL_MM]
    rest = WIDE_WIDTH - sum(widths)
    for i in flexible:  # without notes the table keeps its widths, the page's right free
        widths[i] = rest / len(flexible)
    return widths


def _heatmap(png: bytes, draw: bool) -> list[Flowable]:
    """The heat map's section; ``draw=False`` holds its place with a blank of its size
    (the layout pass that counts the pages needs no image)."""
    s = _styles()
    pixels_w, pixels_h = ImageReader(io.BytesIO(png)).getSize()
    width = min(WIDTH, 150 * mm)
    height = width * pixels_h / pixels_w
    image = Image(io.BytesIO(png), width, height) if draw else Spacer(width, height)
    return [
        KeepTogether([Paragraph("Confusion heat map", s.h2), image, _p(text.HEATMAP_NOTE, s.small)])
    ]


def _story(report: SessionReport, heatmap: bytes, draw: bool = True) -> list[Flowable]:
    s = _styles()
    story: list[Flowable] = [
        _p(text.TITLE, s.title),
        _p(text.subtitle(report), s.subtitle),
    ]
    if report.reproducible:
        story += [_warning(text.NOT_BLIND), Spacer(1, 4)]
    story += [
        Paragraph("Session", s.h2),
        _items(text.session_items(report)),
        Paragraph("Settings", s.h2),
        _items(text.settings_items(report)),
        Paragraph("Table III: success rate per world", s.h2),
        _table(text.table_iii(report), _widths([34, 22, 19, 22, 19, 16, 25])),
        Spacer(1, 2),
        _p(text.TABLE_III_NOTE, s.small),
        Paragraph("Statistics", s.h2),
        _items(text.statistics_items(report)),
        Spacer(1, 2),
        _p(text.STATISTICS_NOTE, s.small),
    ]
    story += _heatmap(heatmap, draw)
    story.append(Paragraph("Dose", s.h2))
    dose = text.dose_items(report)
    if dose is None:
        story.append(_p(text.DOSE_NOT_RECORDED, s.body))
    else:
        story.append(_items(dose))
        if note := text.dose_note(report):
            story.append(_p(note, s.small))
    story += [Paragraph("Safety summary", s.h2), _p(text.safety_counts(report), s.body)]
    if report.safety.incomplete:
        story.append(_p(text.SAFETY_INCOMPLETE, s.warning))
    if report.safety.entries:
        story += [
            Spacer(1, 3),
            _table(text.safety_table(report), _widths([28, 20, 12, 26, 62, 16])),
        ]
    trials = text.trial_table(report)
    story += [
        NextPageTemplate("wide"),
        PageBreak(),
        Paragraph("Trials", s.h2),
        _table(trials, _trial_widths(trials.header)),
        Spacer(1, 2),
        _p(text.TRIALS_NOTE, s.small),
    ]
    return story


def _decorate(report: SessionReport, pages: int, size: tuple[float, float]):
    regular, _ = _fonts()
    header = text.TITLE
    header_right = f"Session #{report.session_id} · subject {report.subject_code}"
    footer = text.generated(report)

    def draw(canvas: Canvas, doc: BaseDocTemplate) -> None:
        canvas.saveState()
        canvas.setFont(regular, 7.5)
        canvas.setFillColor(MUTED)
        canvas.setStrokeColor(RULE)
        right = size[0] - LEFT
        top = size[1] - MARGIN + 6 * mm
        canvas.drawString(LEFT, top, header)
        canvas.drawRightString(right, top, header_right)
        canvas.line(LEFT, top - 3, right, top - 3)
        bottom = MARGIN - 8 * mm
        canvas.line(LEFT, bottom + 9, right, bottom + 9)
        canvas.drawString(LEFT, bottom, footer)
        canvas.drawRightString(right, bottom, f"page {doc.page} of {pages}")
        canvas.restoreState()

    return draw


def _template(name: str, report: SessionReport, pages: int, size: tuple[float, float]):
    frame = Frame(MARGIN, MARGIN, size[0] - 2 * MARGIN, size[1] - 2 * MARGIN, id=name)
    return PageTemplate(name, [frame], onPage=_decorate(report, pages, size), pagesize=size)


def _build(report: SessionReport, heatmap: bytes, pages: int) -> tuple[bytes, int]:
    """Lay the report out; ``pages`` is the page count the footers give (0: unknown yet,
    a pass to count them)."""
    buffer = io.BytesIO()
    doc = BaseDocTemplate(
        buffer,
        pagesize=A4,
        title=f"{text.TITLE}: session #{report.session_id}",
        author="exoworlds",
        subject=text.subtitle(report),
        creator="exoworlds",
    )
    doc.addPageTemplates(
        [_template("portrait", report, pages, A4), _template("wide", report, pages, WIDE)]
    )
    doc.build(_story(report, heatmap, draw=pages > 0))
    return buffer.getvalue(), doc.page


def render_pdf(report: SessionReport) -> bytes:
    """The report as PDF bytes."""
    heatmap = heatmap_png([report.name(slug) for slug in report.labels], report.results.confusion)
    # "page n of N" needs N before the first page is drawn: lay out once to count.
    _, pages = _build(report, heatmap, 0)
    return _build(report, heatmap, pages)[0]
