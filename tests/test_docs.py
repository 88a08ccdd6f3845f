"""The README and ``docs/`` stay a front page and a reference, not a log.

The README is short and starts with the two set-up commands (``.ci/run`` runs the second), every
relative link of the README and of ``docs/*.md`` resolves to a file of the project, and no
docstring or comment under ``torchsph/`` points at notes outside the project.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
SETUP = 'python3 -m venv .venv && .venv/bin/pip install -q torch==2.13.0 && .venv/bin/pip install -q -e ".[test,viz]" && '

# [text](target) and ![alt](target); the target up to a space or the closing parenthesis.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def _relative_links(page: Path) -> list[str]:
    text = page.read_text()
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)  # links inside code blocks are code
    targets = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL or an anchor on the same page
        targets.append(target.split("#")[0])
    return targets


def test_readme_is_short():
    lines = README.read_text().splitlines()
    assert len(lines) < 300, f"README.md has {len(lines)} lines; move detail to docs/"


def test_readme_starts_with_the_two_set_up_commands():
    lines = README.read_text().splitlines()
    assert lines[0].startswith("# ")
    start = lines.index("```bash")
    assert start <= 3, "the set-up block comes first"
    assert lines[start + 1] == SETUP + ".venv/bin/torchsph run dam-break"
    assert lines[start + 2] == SETUP + ".venv/bin/python -m pytest"
    assert lines[start + 3] == "```"


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert SETUP + ".venv/bin/python -m pytest" in ci


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_point_to_files(page):
    missing = [t for t in _relative_links(page) if t and not (page.parent / t).exists()]
    assert not missing, f"{page.relative_to(ROOT)} links to missing files: {missing}"


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / t).resolve() for t in _relative_links(README)}
    unlinked = [p.name for p in PAGES[1:] if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


def test_link_check_sees_links():
    """The link pattern finds the README's links (a pattern that found none would pass anything)."""
    assert "docs/scheme.md" in _relative_links(README)


FORBIDDEN = re.compile(r"algorithms\.md|design notes|\bthe notes\b|\.\./shared|/work/shared", re.IGNORECASE)


def test_no_docstring_cites_notes_outside_the_project():
    hits = [f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
            for path in sorted((ROOT / "torchsph").rglob("*.py"))
            for number, line in enumerate(path.read_text().splitlines(), 1)
            if FORBIDDEN.search(line)]
    assert not hits, "cite docs/ instead:\n" + "\n".join(hits)
