"""The documents a user reads: every link resolves inside the repository, no file cites a
document the repository does not hold, the README stays a short front door, and no
user-facing text names issue numbers a reader cannot see."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".git", ".venv", "venv", "runs", "build", "dist", "__pycache__", ".pytest_cache",
             ".hypothesis", "node_modules"}
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".yml", ".yaml", ".sh", ".cfg", ".ini"}
TEXT_NAMES = {"Dockerfile", "run"}  # .ci/run

LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
MD_CITATION = re.compile(r"(?<![\w./:-])((?:\.{1,2}/)?[\w./-]*\w\.md)\b")
ISSUE_REFERENCE = re.compile(r"(?i)\b(?:issues?|pull requests?|PRs?)\s*#\s*\d*|\bissues?\s+\d+")


def repository_files() -> list[Path]:
    out = []
    for path in REPO.rglob("*"):
        parts = set(path.relative_to(REPO).parts[:-1])
        if parts & SKIP_DIRS or any(p.endswith(".egg-info") for p in parts) or not path.is_file():
            continue
        if path.suffix in TEXT_SUFFIXES or path.name in TEXT_NAMES:
            out.append(path)
    return sorted(out)


def user_facing() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def _rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def github_anchors(markdown: str) -> set[str]:
    """The anchors GitHub gives a document's headings: lowercase, punctuation dropped, spaces
    to hyphens, a repeated one numbered."""
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    in_code = False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            in_code = not in_code
            continue
        match = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if in_code or not match:
            continue
        text = re.sub(r"`|\*\*|__", "", match.group(2)).strip().lower()
        text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
        slug = re.sub(r"[^\w\- ]", "", text).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


def links_of(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # links inside code blocks are not links
    return [m.group(1) for m in LINK.finditer(text)]


def broken_links(path: Path) -> list[str]:
    problems = []
    for target in links_of(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # https:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path
        if REPO not in resolved.parents and resolved != REPO:
            problems.append(f"{_rel(path)}: {target} leaves the repository")
            continue
        if not resolved.exists():
            problems.append(f"{_rel(path)}: {target} does not exist")
            continue
        if anchor and resolved.suffix == ".md" and anchor not in github_anchors(resolved.read_text(encoding="utf-8")):
            problems.append(f"{_rel(path)}: {target}: no heading gives #{anchor}")
    return problems


def missing_citations(path: Path) -> list[str]:
    """Every X.md a file names must be a file of the repository, read from the file's folder,
    from the repository's root, from docs/ or from results/ (a bare ``"METHODS.md"`` in a path
    expression)."""
    problems = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        for match in MD_CITATION.finditer(line):
            cited = match.group(1)
            found = [base.joinpath(cited).resolve() for base in (path.parent, REPO, REPO / "docs", REPO / "results")]
            if any(p.is_file() and REPO in p.parents for p in found):
                continue
            problems.append(f"{_rel(path)}:{number}: cites {cited}, which the repository does not hold")
    return problems


def test_every_link_in_the_readme_and_docs_resolves_inside_the_repository():
    problems = [p for path in user_facing() for p in broken_links(path)]
    assert not problems, "\n".join(problems)


def test_no_file_cites_a_document_the_repository_does_not_hold():
    # its own hand-made cases cite what does not exist, on purpose; the results-document test
    # cites the files of the throw-away repository it builds
    exempt = {Path(__file__).resolve(), REPO / "tests" / "launch" / "test_results_doc.py"}
    problems = [p for path in repository_files() if path.resolve() not in exempt for p in missing_citations(path)]
    assert not problems, "\n".join(problems)


def test_the_readme_is_short_and_undated():
    lines = (REPO / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; the measurement history belongs in docs/"
    dated = [f"{n}: {line}" for n, line in enumerate(lines, 1) if "2026-" in line]
    assert not dated, "dated lines in README.md (they belong in docs/):\n" + "\n".join(dated)


def test_no_user_facing_text_names_an_issue_number():
    help_texts = sorted((REPO / "cli").glob("*.py"))
    problems = [f"{_rel(path)}:{n}: {line.strip()}"
                for path in [*user_facing(), *help_texts]
                for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
                if ISSUE_REFERENCE.search(line)]
    assert not problems, "\n".join(problems)


# -- the checkers themselves, on hand-made files -------------------------------------------------
def test_the_checkers_find_what_they_look_for(tmp_path, monkeypatch):
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "A.md").write_text("# Round protocol\n\n## Round protocol\n")
    readme = tmp_path / "README.md"
    readme.write_text("[ok](docs/A.md) [anchor](docs/A.md#round-protocol-1) [bad](docs/B.md) "
                      "[far](../outside.md) [gone](docs/A.md#nowhere) [web](https://x.org/B.md)\n"
                      "```\n[in code](nope.md)\n```\n")
    assert broken_links(readme) == ["README.md: docs/B.md does not exist",
                                    "README.md: ../outside.md leaves the repository",
                                    "README.md: docs/A.md#nowhere: no heading gives #nowhere"]
    code = tmp_path / "pkg.py"
    code.write_text('"""as DESIGN.md says; see docs/A.md and https://example.org/README.md"""\n')
    assert missing_citations(code) == ["pkg.py:1: cites DESIGN.md, which the repository does not hold"]
    assert ISSUE_REFERENCE.search("see issue 14") and ISSUE_REFERENCE.search("Issue #16's table")
    assert not ISSUE_REFERENCE.search("an issue of speed, 14 runs")


@pytest.mark.parametrize("heading, anchor", [
    ("## The method, as implemented", "the-method-as-implemented"),
    ("### Non-IID damage: what the heterogeneity dial costs", "non-iid-damage-what-the-heterogeneity-dial-costs"),
    ("## `fedcdl run` usage", "fedcdl-run-usage"),
])
def test_anchors_follow_github(heading, anchor):
    assert anchor in github_anchors(heading)
