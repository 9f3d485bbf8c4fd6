"""The README and ``docs/``: every relative link and image points at a file of the repository
(``docs/*.md`` link their figures relative to ``docs/``)."""

from __future__ import annotations

import re
from pathlib import Path

from conftest import REPO_ROOT

DOCUMENTS = [REPO_ROOT / "README.md", *sorted((REPO_ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")  # [text](target) and ![alt](target)


def relative_links(document: Path) -> list[str]:
    """The link targets of a Markdown file that are neither URLs nor in-page anchors."""
    targets = LINK.findall(document.read_text())
    return [t for t in targets if not re.match(r"[a-z]+:", t) and not t.startswith("#")]


def test_every_relative_link_points_at_a_file():
    assert len(DOCUMENTS) >= 3  # the README, docs/training.md, docs/performance.md
    missing = [f"{doc.relative_to(REPO_ROOT)}: {target}" for doc in DOCUMENTS
               for target in relative_links(doc)
               if not (doc.parent / target.split("#")[0]).is_file()]
    assert not missing, missing


def test_the_readme_links_both_documents():
    readme_links = set(relative_links(REPO_ROOT / "README.md"))
    assert {"docs/training.md", "docs/performance.md"} <= readme_links
