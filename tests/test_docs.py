"""The README, docs/ and sweeps/README.md say only what an artifact holds.

A measured number is cited as a link whose text holds the number and whose target is the committed file it comes
from (``[38 min](reports/quick-2x2-synthetic/README.md)``): each number in such a link's text must appear in that
file, so a rerun that changes an artifact flags every sentence that quoted it. The README and docs/ also carry no
issue numbers, commit hashes or machine-load notes (those belong in the artifacts' headers and the history)."""
import re
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]

DOCS = [PROJECT_ROOT / "README.md", PROJECT_ROOT / "sweeps" / "README.md",
        *sorted((PROJECT_ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[([^\]]*\d[^\]]*)\]\(([^)#\s]+)(?:#[^)]*)?\)")
NUMBER = re.compile(r"\d+(?:[.,]\d+)*")
FORBIDDEN = {
    "an issue number": re.compile(r"\bissues? \d+", re.IGNORECASE),
    "a commit hash": re.compile(r"`[0-9a-f]{7,40}`|\bcommit [0-9a-f]{7,40}\b"),
    "a machine-load note": re.compile(r"\bload (?:average|\d)", re.IGNORECASE),
}


def numbers(text: str) -> set[str]:
    """Number tokens, thousands separators dropped (``3,717,425`` = ``3717425``)."""
    return {re.sub(r",(?=\d{3}\b)", "", n) for n in NUMBER.findall(text)}


def citations(doc: Path):
    for text, target in LINK.findall(doc.read_text()):
        path = (doc.parent / target).resolve()
        if "://" not in target and path.suffix in (".md", ".csv", ".json", ".txt"):
            yield text, path


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(PROJECT_ROOT)))
def test_every_cited_number_is_in_its_artifact(doc):
    missing = []
    for text, path in citations(doc):
        assert path.exists(), f"{doc.name} cites {path}, which does not exist"
        held = numbers(path.read_text())
        missing += [f"{n!r} (in [{text}]) not in {path.relative_to(PROJECT_ROOT)}" for n in numbers(text) - held]
    assert not missing, f"{doc.relative_to(PROJECT_ROOT)}: " + "; ".join(missing)


def test_the_readme_cites_its_measured_numbers():
    # the README's headline numbers are links into artifacts, so the check above has something to check
    cited = [t for t, p in citations(PROJECT_ROOT / "README.md") if "reports" in p.parts]
    assert len(cited) >= 10


@pytest.mark.parametrize("doc", [PROJECT_ROOT / "README.md", *sorted((PROJECT_ROOT / "docs").glob("*.md"))],
                         ids=lambda p: str(p.relative_to(PROJECT_ROOT)))
def test_no_issue_numbers_commit_hashes_or_load_notes(doc):
    text = doc.read_text()
    found = [f"{what}: {m.group(0)!r}" for what, rx in FORBIDDEN.items() for m in rx.finditer(text)]
    assert not found, f"{doc.relative_to(PROJECT_ROOT)}: " + "; ".join(found)


def test_the_readme_is_short():
    assert len((PROJECT_ROOT / "README.md").read_text().splitlines()) <= 220


def test_a_changed_artifact_number_is_caught(tmp_path):
    # the check itself: a README quoting 0.2298 from an artifact that now says 0.2300 fails
    (tmp_path / "art.md").write_text("| pure | 0.2300 |\n")
    (tmp_path / "README.md").write_text("Abs Rel [0.2298](art.md).\n")
    (text, path), = citations(tmp_path / "README.md")
    assert numbers(text) - numbers(path.read_text()) == {"0.2298"}
