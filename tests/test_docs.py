"""The docs build, and every link in README.md and docs/ goes somewhere.

MkDocs (``mkdocs.yml``: strict, with link validation) checks the links between the pages
of docs/, their anchors and the navigation. It cannot check links to files outside
docs/ (results/, configs/, deploy/, ...): the pages write those from the repository root
(``/results/foo.json``), MkDocs leaves them as they are, and this test checks that each
one exists. README.md is not a page of the site, so its links are checked here too
(files, and the anchors of the docs pages it links to, against the built site).
"""

from __future__ import annotations

import html.parser
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
PAGES = sorted(DOCS.glob("*.md"))

_FENCE = re.compile(r"^\s*(```|~~~)")
_CODE_SPAN = re.compile(r"`[^`]*`")
#: inline links and images: [text](target) / ![alt](target), with an optional "title"
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
#: reference definitions: [label]: target
_REFDEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.M)
_HTML_ATTR = re.compile(r"<(?:a|img)\b[^>]*?\b(?:href|src)=\"([^\"]+)\"", re.I)


def _links(md: Path) -> list[str]:
    """The link targets of a Markdown file, outside fenced code and code spans."""
    lines, fenced = [], False
    for line in md.read_text(encoding="utf-8").splitlines():
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            lines.append(line)
    text = _CODE_SPAN.sub("code", "\n".join(lines))
    return [m.group(1) for rx in (_LINK, _REFDEF, _HTML_ATTR) for m in rx.finditer(text)]


def _local(target: str):
    """(path, anchor) of a link into this repository, or None for an external link."""
    parts = urlsplit(target)
    if parts.scheme or parts.netloc:
        return None
    return unquote(parts.path), parts.fragment


class _Ids(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids: set[str] = set()

    def handle_starttag(self, tag, attrs):
        self.ids.update(v for k, v in attrs if k in ("id", "name") and v)


def _github_slug(heading: str) -> str:
    """A heading's anchor as a Git forge renders README.md (GitHub's rule)."""
    text = re.sub(r"`([^`]*)`", r"\1", heading.strip()).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built as CI builds it: strict, into a temporary folder."""
    try:
        import mkdocs  # noqa: F401
    except ImportError:  # pragma: no cover - the docs extra is part of make install
        pytest.fail("mkdocs is not installed: `make install` (requirements.lock pins the docs extra)")
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(REPO / "mkdocs.yml"),
         "--site-dir", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    return out


def test_mkdocs_build_strict(site):
    for page in PAGES:
        assert (site / page.with_suffix(".html").name).is_file(), f"{page.name} was not built"


def test_every_docs_page_is_in_the_nav():
    nav = (REPO / "mkdocs.yml").read_text(encoding="utf-8")
    missing = [p.name for p in PAGES if not re.search(rf":\s*{re.escape(p.name)}\s*$", nav, re.M)]
    assert not missing, f"pages not in mkdocs.yml's nav: {missing}"


def _repo_file_links():
    """(source, target, resolved path) of every link that leaves docs/ (all of README's)."""
    for md in [REPO / "README.md", *PAGES]:
        for target in _links(md):
            local = _local(target)
            if local is None or not local[0]:
                continue  # external, or an anchor on the same page
            path = local[0]
            if path.startswith("/"):
                resolved = REPO / path.lstrip("/")
            else:
                resolved = md.parent / path
            if md.parent == DOCS and not path.startswith("/"):
                inside = (DOCS / path).resolve()
                if inside.is_relative_to(DOCS.resolve()):
                    continue  # a link between pages: MkDocs checks it
            yield md.relative_to(REPO), target, resolved


def test_links_to_repository_files_resolve():
    bad = []
    for src, target, resolved in _repo_file_links():
        where = resolved.resolve()
        if not where.is_relative_to(REPO):
            bad.append(f"{src}: {target} leaves the repository")
        elif src.parent == Path("docs") and not target.startswith("/"):
            bad.append(f"{src}: {target} leaves docs/ relatively: write it from the repository root, "
                       f"/{where.relative_to(REPO).as_posix()} (MkDocs cannot check it)")
        elif not where.exists():
            bad.append(f"{src}: {target} -> {where.relative_to(REPO)} does not exist")
    assert not bad, "broken links:\n" + "\n".join(bad)


def test_readme_anchors_resolve(site):
    """README's anchors: into the docs pages (as built) and into itself (as a forge renders it)."""
    readme = REPO / "README.md"
    own = {_github_slug(m.group(1)) for m in re.finditer(r"^#{1,6}\s+(.*)$", readme.read_text(encoding="utf-8"), re.M)}
    bad = []
    for target in _links(readme):
        local = _local(target)
        if local is None or not local[1]:
            continue
        path, anchor = local
        if not path:
            if anchor not in own:
                bad.append(f"README.md: #{anchor} is no heading of README.md")
            continue
        page = (REPO / path.lstrip("/")).resolve()
        if page.suffix != ".md" or page.parent != DOCS:
            continue
        parser = _Ids()
        parser.feed((site / page.with_suffix(".html").name).read_text(encoding="utf-8"))
        if anchor not in parser.ids:
            bad.append(f"README.md: {target}: {page.name} has no anchor #{anchor}")
    assert not bad, "broken anchors:\n" + "\n".join(bad)
