"""The README is a short user's guide whose commands and links hold; docs/ holds the rest."""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
MAX_README_LINES = 150

_FENCE = re.compile(r"^ {0,3}(```|~~~)")
# [text](target "title") and ![alt](target); the text may run over lines (docs/results.md's figures).
_INLINE_LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*(<[^>]*>|[^\s)]+)(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
_REFERENCE_DEFINITION = re.compile(r"^ {0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)", re.MULTILINE)
_HTML_SOURCE = re.compile(r"<(?:img|a)\b[^>]*\b(?:src|href)\s*=\s*[\"']([^\"']+)[\"']", re.IGNORECASE)
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)


def fenced_blocks(text: str) -> list[list[str]]:
    """The lines of each fenced code block, in order."""
    blocks, current, fence = [], None, None
    for line in text.splitlines():
        match = _FENCE.match(line)
        if current is None:
            if match:
                current, fence = [], match.group(1)
        elif match and match.group(1) == fence and not line.strip()[3:].strip():
            blocks.append(current)
            current = None
        else:
            current.append(line)
    assert current is None, "a fenced code block is never closed"
    return blocks


def prose(text: str) -> str:
    """``text`` without its fenced code blocks and code spans (where brackets are not links)."""
    lines, inside, fence = [], False, None
    for line in text.splitlines():
        match = _FENCE.match(line)
        if not inside and match:
            inside, fence = True, match.group(1)
            continue
        if inside:
            if match and match.group(1) == fence and not line.strip()[3:].strip():
                inside = False
            continue
        lines.append(line)
    return _CODE_SPAN.sub("", "\n".join(lines))


def link_targets(text: str) -> list[str]:
    """Every link and image target of a Markdown text outside code."""
    body = prose(text)
    targets = [m.group(1) for m in _INLINE_LINK.finditer(body)]
    targets += [m.group(1) for m in _REFERENCE_DEFINITION.finditer(body)]
    targets += [m.group(1) for m in _HTML_SOURCE.finditer(body)]
    return [t[1:-1] if t.startswith("<") and t.endswith(">") else t for t in targets]


def relative_file_targets(text: str) -> list[str]:
    """The targets that name files of the repository: no URL scheme, no pure #anchor, no fragment."""
    out = []
    for target in link_targets(text):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # http(s)://, mailto:, ... and anchors within the page
        out.append(target.split("#", 1)[0].split("?", 1)[0])
    return out


def readme_commands() -> list[str]:
    """The commands of the README's first fenced block, comments stripped."""
    blocks = fenced_blocks(README.read_text())
    assert blocks, "README.md has no fenced code block"
    return [line.split("#", 1)[0].strip() for line in blocks[0] if line.split("#", 1)[0].strip()]


def test_readme_is_short():
    lines = len(README.read_text().splitlines())
    assert lines < MAX_README_LINES, f"README.md has {lines} lines; keep it under {MAX_README_LINES}"


def test_first_code_block_holds_the_two_commands():
    assert readme_commands() == ["make demo", "make test"]


def test_the_commands_are_make_targets():
    makefile = (REPO / "Makefile").read_text()
    for command in readme_commands():
        target = command.split()[1]
        assert re.search(rf"^{re.escape(target)}:", makefile, re.MULTILINE), f"no '{target}' target in the Makefile"


def test_ci_runs_the_readme_test_command():
    (test_command,) = [c for c in readme_commands() if c.startswith("make test")]
    ci_lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    assert test_command in [line for line in ci_lines if line and not line.startswith("#")]


def test_readme_shows_one_picture_that_exists():
    images = [m for m in _INLINE_LINK.finditer(prose(README.read_text())) if m.group(0).startswith("!")]
    assert len(images) == 1, [m.group(0) for m in images]
    assert (REPO / images[0].group(1)).is_file()


def test_link_extraction():
    text = ("See [a](docs/a.md#part), ![fig\nover lines](results/b.png \"title\"), [web](https://x.org), "
            "[here](#top), `[not](code.md)`, <img src=\"c.png\">\n\n```\n[nor](block.md)\n```\n"
            "[ref]: d.md\n")
    assert relative_file_targets(text) == ["docs/a.md", "results/b.png", "d.md", "c.png"]


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(doc: Path):
    targets = relative_file_targets(doc.read_text())
    missing = [t for t in targets if not (doc.parent / t).exists()]
    assert not missing, f"{doc.relative_to(REPO)} links to files that do not exist: {missing}"
    outside = [t for t in targets if not (doc.parent / t).resolve().is_relative_to(REPO)]
    assert not outside, f"{doc.relative_to(REPO)} links outside the repository (dead in a clone): {outside}"


def test_no_file_refers_to_the_folder_beside_the_repository():
    """A clone has nothing beside it: no tracked file names the developers' shared folder."""
    import subprocess

    names = ("..", "/shared/"), ("/work", "/shared")
    needles = ["".join(parts) for parts in names]
    files = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    hits = []
    for name in files:
        path = REPO / name
        if path.suffix in (".png", ".pt", ".obj", ".avi", ".safetensors") or not path.is_file():
            continue
        text = path.read_text(errors="replace")
        hits += [f"{name}: {needle}" for needle in needles if needle in text]
    assert not hits, hits


def test_docs_are_linked():
    """The README links to docs/; the docs index there names every page of docs/."""
    readme_targets = relative_file_targets(README.read_text())
    assert "docs/README.md" in readme_targets
    index = set(relative_file_targets((REPO / "docs" / "README.md").read_text()))
    unlisted = [p.name for p in DOCS if p.name != "README.md" and p.name not in index]
    assert not unlisted, f"docs/README.md does not list {unlisted}"
