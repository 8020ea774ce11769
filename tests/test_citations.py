"""Code cites only documents in the repository: ``docs/reference.md "<section>"`` names one of its sections."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CITATION = re.compile(r'docs/reference\.md\s+"([^"]+)"')
OUTSIDE = re.compile(r'\b(?:REFERENCE|STYLE)(?:\.md)?\s+"|\b(?:REFERENCE|STYLE)\.md\b')


def _sources() -> list[Path]:
    """Every .py of the project but this file (which spells the patterns out)."""
    this = Path(__file__).resolve()
    folders = ("vjepa_wam", "data_prep", "benchmarks", "tests", "docs")
    return sorted(p for d in folders for p in (ROOT / d).rglob("*.py") if p.resolve() != this)


def test_every_reference_citation_names_a_section_of_docs_reference():
    sections = set(re.findall(r"^## (.+?)\s*$", (ROOT / "docs" / "reference.md").read_text(), flags=re.M))
    cited = {(p.relative_to(ROOT), name) for p in _sources() for name in CITATION.findall(p.read_text())}
    assert len(cited) >= 10, "the code's citations were not found: is the pattern still the one the code uses?"
    assert sorted((str(p), name) for p, name in cited if name not in sections) == []


def test_no_citation_of_documents_outside_the_repository():
    hits = [
        f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
        for p in _sources()
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if OUTSIDE.search(line)
    ]
    assert hits == []
