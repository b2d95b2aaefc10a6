"""What a report is made of: sections of paragraphs, tables and figures (no rendering here).

A :class:`Report` is an ordered list of :class:`Section` objects; the PDF and HTML writers
(:mod:`.render`) lay them out the same way, so both carry the same text and numbers. Table
cells are strings already formatted (the number formats are fixed per column and documented
in :mod:`.collect`); figures are PNG bytes (matplotlib, Agg backend: :mod:`.figures`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

RESEARCH_USE = ("For research use only. Not for diagnostic use: the figures are computed by "
                "Intus from the scans and models named under Provenance and have not been "
                "validated for clinical decisions.")


@dataclass
class Table:
    """A titled table: ``columns`` (header cells) and ``rows`` (formatted cells, as strings)."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    note: str = ""


@dataclass
class Figure:
    """A PNG image (``png``: bytes) with its caption; ``width_mm`` is its width on the page."""

    caption: str
    png: bytes
    width_mm: float = 170.0


@dataclass
class Section:
    """One part of the report: a title, paragraphs, tables and figures, in that order.

    ``values``: the unrounded numbers behind the tables (JSON-able), for programs and tests.
    """

    key: str
    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    values: dict[str, Any] = field(default_factory=dict)


@dataclass
class Report:
    """The whole report: ``title``, ``created`` (ISO UTC), ``identified`` (whether the
    subject's name, ID and birth date are in it) and the sections."""

    title: str
    created: str
    identified: bool
    sections: list[Section] = field(default_factory=list)
    notice: str = RESEARCH_USE

    def section(self, key: str) -> Section | None:
        return next((s for s in self.sections if s.key == key), None)
