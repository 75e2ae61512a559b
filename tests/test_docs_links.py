"""The docs hold together: every relative markdown link in README.md, BENCHMARKS.md, RESULTS.md and docs/**/*.md names
a file or folder of the repository (and, with a #fragment into a markdown file, one of its headings), and the README
stays a short page that links to the topic pages rather than holding them.

Links inside code (fenced blocks, `inline`) are text, not links, and are skipped; web and mail links are not checked.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 260

LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"`+[^`]*`+")


def doc_pages() -> list[Path]:
    pages = [ROOT / name for name in ("README.md", "BENCHMARKS.md", "RESULTS.md")]
    return pages + sorted((ROOT / "docs").rglob("*.md"))


def prose_lines(text: str, keep_code: bool = False) -> list[tuple[int, str]]:
    """The lines outside fenced code as (line number, line), inline code blanked unless keep_code (a heading's anchor
    includes its code's text; a link inside code is not a link)."""
    lines, in_fence = [], False
    for number, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            in_fence = not in_fence
        elif not in_fence:
            lines.append((number, line if keep_code else INLINE_CODE.sub("", line)))
    return lines


def links(page: Path) -> list[tuple[int, str]]:
    return [(n, m.group(1)) for n, line in prose_lines(page.read_text(encoding="utf-8")) for m in LINK.finditer(line)]


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped (not - or _), spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    found, seen = set(), {}
    for _, line in prose_lines(page.read_text(encoding="utf-8"), keep_code=True):
        heading = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if heading:
            base = slug(heading.group(1))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return found


def broken_links(page: Path) -> list[str]:
    """Every relative link of one page that names nothing in the repository, as 'page:line: target (why)'."""
    broken = []
    for number, target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):  # http:, https:, mailto:
            continue
        path_part, _, fragment = target.partition("#")
        resolved = (page.parent / path_part).resolve() if path_part else page
        where = f"{page.relative_to(ROOT)}:{number}: {target}"
        if not resolved.exists():
            broken.append(f"{where} (no such file or folder: {resolved})")
        elif fragment and resolved.suffix == ".md" and fragment not in anchors(resolved):
            broken.append(f"{where} (no heading with anchor #{fragment} in {resolved.relative_to(ROOT)})")
    return broken


@pytest.mark.parametrize("page", doc_pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    assert broken_links(page) == []


def test_the_docs_are_all_checked():
    """The pages this test walks exist (a renamed page would otherwise silently drop out of the check)."""
    pages = doc_pages()
    assert all(page.is_file() for page in pages[:3])
    assert len(pages) > 3, "no pages under docs/"


def test_a_broken_link_and_a_broken_anchor_are_found(tmp_path, monkeypatch):
    """The checker itself: a link to a missing file and one to a missing heading are both reported, code is not."""
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    (tmp_path / "there.md").write_text("# A heading, with `code`\n", encoding="utf-8")
    page = tmp_path / "page.md"
    page.write_text(
        "[ok](there.md) [ok](there.md#a-heading-with-code) [web](https://example.org/x)\n"
        "[gone](missing.md) [no anchor](there.md#nowhere)\n"
        "`[in code](missing_too.md)`\n```\n[fenced](missing_three.md)\n```\n",
        encoding="utf-8",
    )
    found = broken_links(page)
    assert len(found) == 2, found
    assert "page.md:2: missing.md" in found[0] and "page.md:2: there.md#nowhere" in found[1]


def test_readme_is_a_short_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines, at most {README_MAX_LINES}: move reference text to docs/"
