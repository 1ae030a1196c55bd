"""Every documentation pointer in the tree resolves, every repository file the docs name exists, and
no file cites notes that are not in the repository.

A pointer is ``docs/<page>.md`` or ``docs/<page>.md#<anchor>`` anywhere in a tracked text file, and
a relative link ``](<page>.md#<anchor>)`` / ``](#<anchor>)`` inside ``docs/``. Anchors are GitHub's
heading slugs (lower case, punctuation dropped, spaces to hyphens, ``-1``, ``-2`` for repeats),
headings inside fenced code blocks excluded. Reads files only: no JAX, well under a second.
"""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DOCS = ROOT / "docs"
# The package, its tests and everything a user runs: these cite docs/, never the old notes.
OWN = ("rae_nwm_jax", "tests", "notebooks", "launch", "configs", "rae_nwm_reference")
POINTER = re.compile(r"docs/([A-Za-z0-9_.-]+?\.md)(?:#([A-Za-z0-9_-]+))?")
LINK = re.compile(r"\]\(([A-Za-z0-9_.-]+\.md)?(?:#([A-Za-z0-9_-]+))?\)")
# The old notes' names, spelled in pieces so that this checker is not itself a file citing them.
NOTES, LOG = "REFER" + "ENCE", "RES" + "ULTS"
OLD_NOTES = re.compile(f"{NOTES}|{LOG}")
# A repository file a page names (``configs/`` is ``rae_nwm_jax/configs``): it must exist.
REPO_PATH = re.compile(r"(?<![\w/.])((?:bench|experiments|rae_nwm_jax|rae_nwm_reference|tests|notebooks|launch|configs|docs)"
                       r"/[A-Za-z0-9_./-]+\.(?:py|md|ipynb|sh|sbatch))")
OUTSIDE = re.compile(NOTES + r"\.md|shared/spec")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading's text."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(text: str) -> set[str]:
    """The anchors of a markdown page's headings (outside fenced code), repeats numbered as GitHub does."""
    seen: dict[str, int] = {}
    out, fenced = set(), False
    for line in text.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            fenced = not fenced
            continue
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m and not fenced:
            s = slug(m.group(1))
            out.add(s if s not in seen else f"{s}-{seen[s]}")
            seen[s] = seen.get(s, 0) + 1
    return out


def tracked_files() -> list[Path]:
    """The repository's tracked text files (every file under the root when it is not a git checkout)."""
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        paths = [ROOT / n for n in names.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):
        paths = [p for p in ROOT.rglob("*") if p.is_file() and not any(part.startswith(".") for part in p.parts)]
    out = []
    for p in paths:
        try:
            if p.is_file() and p.stat().st_size < 2_000_000:
                p.read_text(encoding="utf-8")
                out.append(p)
        except UnicodeDecodeError:
            continue
    return out


@pytest.fixture(scope="module")
def files():
    return {p.relative_to(ROOT).as_posix(): p.read_text(encoding="utf-8") for p in tracked_files()}


@pytest.fixture(scope="module")
def pages():
    return {p.name: anchors(p.read_text(encoding="utf-8")) for p in DOCS.glob("*.md")}


def test_slugs_follow_github():
    text = "# Title\n## Time grid\n## ATE and RPE\n```bash\n# a comment, not a heading\n```\n## Time grid\n" \
           "### `Planner.plan` (Python)\n"
    assert anchors(text) == {"title", "time-grid", "ate-and-rpe", "time-grid-1", "plannerplan-python"}


def test_every_cited_docs_anchor_exists(files, pages):
    assert {"protocol.md", "results.md", "evaluation.md"} <= set(pages)
    bad = []
    for name, text in files.items():
        found = [(m.group(1), m.group(2), text.count("\n", 0, m.start()) + 1) for m in POINTER.finditer(text)]
        if name.startswith("docs/"):  # relative links between pages and within one
            found += [(m.group(1) or Path(name).name, m.group(2), text.count("\n", 0, m.start()) + 1)
                      for m in LINK.finditer(text) if m.group(1) or m.group(2)]
        for page, anchor, line in found:
            if page not in pages:
                bad.append(f"{name}:{line}: docs/{page} does not exist")
            elif anchor and anchor not in pages[page]:
                bad.append(f"{name}:{line}: docs/{page} has no heading #{anchor}")
    assert not bad, "\n".join(bad)


def test_every_repository_file_the_docs_name_exists():
    bad = []
    for page in sorted(DOCS.glob("*.md")):
        text = page.read_text(encoding="utf-8")
        for m in REPO_PATH.finditer(text):
            path = m.group(1)
            if not ((ROOT / path).exists() or (ROOT / "rae_nwm_jax" / path).exists()):
                bad.append(f"docs/{page.name}:{text.count(chr(10), 0, m.start()) + 1}: {path}")
    assert not bad, "\n".join(bad)


def test_the_package_and_its_tests_cite_docs_not_the_old_notes(files):
    bad = [f"{name}:{i}: {line.strip()}" for name, text in files.items()
           if name.split("/")[0] in OWN and name != "tests/test_docs.py"
           for i, line in enumerate(text.splitlines(), 1) if OLD_NOTES.search(line)]
    assert not bad, "\n".join(bad)


def test_no_tracked_file_cites_notes_outside_the_repository(files):
    bad = [f"{name}:{i}: {line.strip()}" for name, text in files.items() if not name.startswith("docs/")
           and name != "tests/test_docs.py"
           for i, line in enumerate(text.splitlines(), 1) if OUTSIDE.search(line)]
    assert not bad, "\n".join(bad)
