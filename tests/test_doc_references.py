"""Every reference in the repository leads somewhere inside it.

A newcomer follows "DAEMON.md, "Safety"", a Markdown link or a ``path/to/file.py`` named in
a docstring, and must land on something that exists: a file of the repository, a heading of
that document, a section of PROTOCOL.md. Nothing may point outside the repository.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = {path.name: path for path in [*ROOT.glob("*.md"), ROOT / "protocol" / "PROTOCOL.md"]}
SOURCES = (
    sorted(
        path
        for folder in ("racbotd", "protocol", "sim", "systemd", "tests")
        for path in (ROOT / folder).rglob("*")
        if path.suffix in {".py", ".md", ".toml", ".service"} and "__pycache__" not in path.parts
    )
    + sorted(ROOT.glob("*.md"))
    + [ROOT / "pyproject.toml"]
)

# `DOC.md, "Heading"`, `DOC.md "Heading"`, `README, "Heading"` (a heading of that document)
HEADING_REF = re.compile(r"\b(README|[A-Z]+\.md),? \"([^\"]{3,60})\"")
# a repository path: top folder, then a file with an extension we keep
PATH_REF = re.compile(
    r"(?<![\w/.-])((?:racbotd|protocol|sim|tests|systemd)/[\w/.-]*\w\.(?:py|md|toml|service))"
)
LINK_REF = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
SECTION_REF = re.compile(r"PROTOCOL\.md,? (?:section |§)(\d+)")
OUTSIDE = re.compile(r"\.\./shared|/work/|`\.\./|\(\.\./|\.\./\.\./")


def _headings(doc: Path) -> list[str]:
    return [
        line.lstrip("#").strip() for line in doc.read_text().splitlines() if line.startswith("#")
    ]


def _refs(pattern: re.Pattern[str]) -> list[tuple[str, tuple[str, ...]]]:
    found = []
    for path in SOURCES:
        if path == Path(__file__):
            continue
        for match in pattern.finditer(path.read_text(errors="replace")):
            found.append((str(path.relative_to(ROOT)), match.groups()))
    return found


def test_the_scan_sees_references_of_every_kind():
    """The patterns below match what the docs really write (else the tests check nothing)."""
    assert len(_refs(HEADING_REF)) >= 5
    assert len(_refs(PATH_REF)) >= 50
    assert len(_refs(SECTION_REF)) >= 5


def test_every_named_heading_exists():
    broken = []
    for where, (doc_name, quoted) in _refs(HEADING_REF):
        heading = " ".join(quoted.split())  # a heading quoted across a line break
        if not heading[:1].isalpha():
            continue  # not a heading: the end of one string literal and the next one's start
        doc = DOCS.get("README.md" if doc_name == "README" else doc_name)
        if doc is None:
            broken.append(f"{where}: {doc_name} is not a document of the repository")
        elif not any(heading.lower() in text.lower() for text in _headings(doc)):
            broken.append(f'{where}: {doc_name} has no heading "{heading}"')
    assert not broken, "\n".join(broken)


def test_every_named_file_exists():
    missing = sorted(
        {
            f"{where}: {ref}"
            for where, (ref,) in _refs(PATH_REF)
            if "*" not in ref and not (ROOT / ref).exists()
        }
    )
    assert not missing, "\n".join(missing)


def test_every_markdown_link_stays_inside_and_resolves():
    broken = []
    for doc in DOCS.values():
        for target in LINK_REF.findall(doc.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            resolved = (doc.parent / target).resolve()
            if not resolved.is_relative_to(ROOT) or not resolved.exists():
                broken.append(f"{doc.relative_to(ROOT)}: ({target})")
    assert not broken, "\n".join(broken)


def test_every_protocol_section_named_exists():
    numbers = {
        int(m.group(1)) for m in re.finditer(r"^## (\d+)\.", DOCS["PROTOCOL.md"].read_text(), re.M)
    }
    assert numbers, "PROTOCOL.md's sections are numbered '## N. Title'"
    broken = [f"{where}: §{n}" for where, (n,) in _refs(SECTION_REF) if int(n) not in numbers]
    assert not broken, "\n".join(broken)


def test_nothing_points_outside_the_repository():
    hits = [
        f"{path.relative_to(ROOT)}: {line.strip()}"
        for path in SOURCES
        if path != Path(__file__)
        for line in path.read_text(errors="replace").splitlines()
        if OUTSIDE.search(line)
    ]
    assert not hits, "\n".join(hits)


TEST_REF = re.compile(r"(?<![\w/.-])(tests/[\w/]+\.py)::(\w+)")


def test_every_named_test_exists():
    """``tests/FILE.py::test_name`` in a doc names a test that is there (renames break it)."""
    refs = _refs(TEST_REF)
    assert len(refs) >= 5
    missing = sorted(
        {
            f"{where}: {file}::{name}"
            for where, (file, name) in refs
            if not (ROOT / file).exists()
            or not re.search(rf"^(async )?def {name}\b", (ROOT / file).read_text(), re.M)
        }
    )
    assert not missing, "\n".join(missing)
