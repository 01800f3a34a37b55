"""A report as a list of sections of blocks, rendered to HTML (jinja2, ``report_template.html``) and PDF (reportlab).

Unit and batch reports build the same small document model, so the HTML and the PDF of a report
always say the same thing in the same order: a verdict banner first, then key/value tables, data
tables, figures (PNG bytes from :mod:`reports.plots`) and "not recorded" notes for sections whose
data the run directory does not hold.
"""
from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path

import jinja2

#: the page template lives next to this module (pyproject's package-data ships ``*.html``)
TEMPLATE_DIR = Path(__file__).parent
TEMPLATE = "report_template.html"


@dataclass
class Verdict:
    """The big verdict and the lines that say why (first lines of the report)."""

    outcome: str                       # PASS FAIL ERROR ABORTED INCOMPLETE, or a batch's "3/4 PASS"
    lines: list[str] = field(default_factory=list)
    css: str = ""                      # pass / fail / error

    def __post_init__(self):
        if not self.css:
            self.css = {"PASS": "pass", "FAIL": "fail"}.get(self.outcome, "error")


@dataclass
class KeyValues:
    rows: list[tuple[str, str]]
    title: str = ""


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    title: str = ""
    #: one css class per row ("", "pass", "fail", "marginal", "error")
    row_css: list[str] = field(default_factory=list)
    note: str = ""
    #: relative column widths for the PDF (default: equal)
    col_weights: list[float] = field(default_factory=list)


@dataclass
class Figure:
    png: bytes
    caption: str
    title: str = ""

    @property
    def data_uri(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png).decode("ascii")


@dataclass
class NotRecorded:
    """A section whose data is not in the stored record: says which file/field is missing."""

    what: str
    reason: str


@dataclass
class Para:
    text: str


@dataclass
class Section:
    title: str
    blocks: list = field(default_factory=list)


@dataclass
class Document:
    title: str
    subtitle: str
    verdict: Verdict
    sections: list[Section] = field(default_factory=list)
    footer: str = ""


_env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)),
                          autoescape=jinja2.select_autoescape(["html"]),
                          undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)


def render_html(doc: Document) -> str:
    """The document as one self-contained HTML page (figures inlined as data URIs)."""
    return _env.get_template(TEMPLATE).render(doc=doc, kind=lambda b: type(b).__name__)


def render_pdf(doc: Document) -> bytes:
    from reports.pdf import build_pdf

    return build_pdf(doc)
