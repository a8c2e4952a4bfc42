"""Every relative link in the README, docs/, the suites' pages (``benchmarks/results/<suite>/
README.md``) and the performance history resolves: the file exists, and so does the heading an
``#anchor`` names (GitHub's heading slugs), so that renaming a section cannot strand a link. The
results page links every suite's page."""

from __future__ import annotations

import re
from collections import Counter
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUITE_PAGES = sorted((ROOT / "benchmarks" / "results").glob("*/README.md"))
PAGES = [
    ROOT / "README.md",
    *sorted((ROOT / "docs").glob("*.md")),
    *SUITE_PAGES,
    ROOT / "benchmarks" / "PERFORMANCE_HISTORY.md",
]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text: str) -> str:
    # Fenced code blocks hold commands and output, not links or headings.
    return re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)


@cache  # a page is linked many times; read and parse it once
def anchors(page: Path) -> set[str]:
    """The anchors GitHub gives a page's headings: lower case, punctuation dropped, spaces to
    hyphens, and ``-1``, ``-2`` ... after repeats."""
    seen: Counter[str] = Counter()
    out = set()
    for heading in re.findall(r"^#{1,6} (.+?)\s*$", _prose(page.read_text()), flags=re.MULTILINE):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        out.add(f"{slug}-{seen[slug]}" if seen[slug] else slug)
        seen[slug] += 1
    return out


def test_anchor_slugs_follow_github():
    page = ROOT / "docs" / "RESULTS.md"
    slugs = anchors(page)
    # Each suite's section has a "Were the mechanisms active?" subsection: repeats get -1, -2, ...
    assert {"were-the-mechanisms-active", "were-the-mechanisms-active-1"} <= slugs
    assert "pendulum-v1-a-second-cheap-task" in slugs
    # Backquotes and parentheses go, underscores and hyphens stay.
    assert "the-cdpp_online-preset-at-200k" in slugs
    assert "cheetah-run-dm-control-100k-steps" in slugs


def test_the_pages_are_all_there():
    # A page missing from the list would drop out of the link check unnoticed.
    assert all(page.exists() for page in PAGES)
    assert len(SUITE_PAGES) >= 10


def test_the_results_page_links_every_suite_page():
    page = ROOT / "docs" / "RESULTS.md"
    linked = {
        (page.parent / target.partition("#")[0]).resolve()
        for target in LINK.findall(_prose(page.read_text()))
    }
    missing = [str(p.relative_to(ROOT)) for p in SUITE_PAGES if p.resolve() not in linked]
    assert not missing, f"docs/RESULTS.md links no page of {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = []
    for target in LINK.findall(_prose(page.read_text())):
        if re.match(r"[a-z]+:", target):  # http(s):, mailto:
            continue
        path, _, anchor = target.partition("#")
        file = (page.parent / path).resolve() if path else page
        if not file.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file):
            broken.append(f"{target} (no heading with that anchor in {file.name})")
    assert not broken, f"{page.relative_to(ROOT)}: broken links: {broken}"
