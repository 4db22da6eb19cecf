"""The written map stays true to the tree: package docstrings name their modules, and the manual's links resolve.

Where it sits: a repository check beside the packaging tests, outside the loop. It reads ``__init__.py`` files with
``ast`` and Markdown files as text, so it imports none of the packages (no torch, no MuJoCo) and runs in a second.

* Every package under ``schemas``, ``orchestrator``, ``robots`` and ``workers`` (recursively) says in its
  docstring what it holds: each module and each subpackage is named, by its stem as a whole word.
* Every relative link and image in ``README.md`` and ``docs/*.md`` points at a file or folder that exists, and an
  anchor (``#heading``) at a heading of the target page, slugged as GitHub slugs headings.
* Every page of ``docs/`` is linked from the README; every package is listed in the Layout of ``docs/design.md``
  and every import-linter contract of ``pyproject.toml`` by its name in its Layers.
* Every repository path (``workers/algorithms/fitc.py``, ``results/…``), module file name (``pair_sums.py``) and
  dotted module (``workers.recording.read_trial_mcap``) the pages name in code spans exists in the tree, so a
  module that moves takes its mentions with it.
"""

from __future__ import annotations

import ast
import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOP_PACKAGES = ("schemas", "orchestrator", "robots", "workers")
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

_FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.MULTILINE | re.DOTALL)
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1", re.DOTALL)
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^ {0,3}#{1,6}[ \t]+(.+?)[ \t#]*$", re.MULTILINE)


def _packages() -> list[Path]:
    """Every package folder (one with an ``__init__.py``) under the four top-level packages."""
    found: list[Path] = []
    for top in TOP_PACKAGES:
        found += sorted(init.parent for init in (ROOT / top).rglob("__init__.py") if "__pycache__" not in init.parts)
    return found


def _members(package: Path) -> list[str]:
    """The names a package's docstring must give: its modules' stems and its subpackages' folder names."""
    modules = [p.stem for p in package.glob("*.py") if p.name != "__init__.py"]
    subpackages = [p.name for p in package.iterdir() if p.is_dir() and (p / "__init__.py").is_file()]
    return sorted(modules + subpackages)


def _names(text: str, name: str) -> bool:
    """Whether ``text`` holds ``name`` as a whole word (``bo`` is not named by ``about``)."""
    return re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", text) is not None


@pytest.mark.parametrize("package", _packages(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_package_docstring_names_each_module(package: Path) -> None:
    init = package / "__init__.py"
    doc = ast.get_docstring(ast.parse(init.read_text(encoding="utf-8"))) or ""
    missing = [name for name in _members(package) if not _names(doc, name)]
    assert not missing, f"{init.relative_to(ROOT)}: the docstring does not name {missing}"


def _prose(markdown: str) -> str:
    """The Markdown without fenced code blocks and code spans, where brackets are not links."""
    return _CODE_SPAN.sub("", _FENCE.sub("", markdown))


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading keeps its text
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    """The anchors a page's headings make, with GitHub's ``-1``, ``-2`` suffixes for repeated headings."""
    seen: dict[str, int] = {}
    anchors: set[str] = set()
    for match in _HEADING.finditer(_FENCE.sub("", page.read_text(encoding="utf-8"))):
        slug = _slug(match.group(1))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


def _relative_links(page: Path) -> list[str]:
    """The page's link and image targets that are not absolute URLs."""
    targets = _LINK.findall(_prose(page.read_text(encoding="utf-8")))
    return [t for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t, re.IGNORECASE)]


def test_pages_have_links() -> None:
    assert (ROOT / "README.md").is_file()
    assert _relative_links(ROOT / "README.md"), "the link pattern found no link in the README"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page: Path) -> None:
    broken: list[str] = []
    for target in _relative_links(page):
        path_part, _, anchor = target.partition("#")
        resolved = (page.parent / path_part).resolve() if path_part else page
        if not resolved.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and resolved.suffix == ".md" and anchor not in _anchors(resolved):
            broken.append(f"{target} (no heading #{anchor} in {resolved.relative_to(ROOT)})")
    assert not broken, f"{page.relative_to(ROOT)}: broken links {broken}"


def test_every_docs_page_is_linked_from_the_readme() -> None:
    linked = {(ROOT / t.partition("#")[0]).resolve() for t in _relative_links(ROOT / "README.md")}
    unlinked = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if p.resolve() not in linked]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


def test_slug_follows_github() -> None:
    assert _slug("GP-MPC: safe exploration by planning under uncertainty") == (
        "gp-mpc-safe-exploration-by-planning-under-uncertainty")
    assert _slug("`gplab demo` and `make test`") == "gplab-demo-and-make-test"
    assert _slug("Meta-RL: one GP across robot configurations, few-shot control") == (
        "meta-rl-one-gp-across-robot-configurations-few-shot-control")


_TOP_FOLDERS = "schemas|orchestrator|robots|workers|tests|benchmarks|examples|deploy|docs|results"
_REPO_PATH = re.compile(rf"^(?:{_TOP_FOLDERS})/[\w./*-]*$")
_MODULE_PATH = re.compile(r"^(?:schemas|orchestrator|robots|workers)(?:\.[A-Za-z_]\w*)+$")
_FILE_NAME = re.compile(r"^[\w*]+\.py$")
_FILE_SUFFIXES = ("py", "rrd", "mcap", "json", "yaml", "md", "png")


def _code_spans(page: Path) -> list[str]:
    """The contents of the page's code spans, outside fenced blocks."""
    prose = _FENCE.sub("", page.read_text(encoding="utf-8"))
    return [m.group(0).strip("`").strip() for m in _CODE_SPAN.finditer(prose)]


def _path_exists(span: str) -> bool:
    """Whether a repository path (``results/`` is short for ``benchmarks/results/``; ``*`` globs) names a file."""
    rel = "benchmarks/" + span if span.startswith("results/") else span
    return any(ROOT.glob(rel)) if "*" in rel else (ROOT / rel).exists()


def _file_name_exists(name: str) -> bool:
    """Whether a bare module file name (``pair_sums.py``, ``mpc_*.py``) names a file somewhere in the tree."""
    return any(p for top in (*TOP_PACKAGES, "benchmarks", "tests") for p in (ROOT / top).rglob(name))


def _module_exists(dotted: str) -> bool:
    """Whether ``a.b.c.name`` names a package or module of the tree, then (optionally) a name defined in it."""
    head, *rest = dotted.split(".")
    path = ROOT / head
    for i, part in enumerate(rest):
        if (path / part / "__init__.py").is_file():
            path = path / part
        elif (path / f"{part}.py").is_file():
            attrs = rest[i + 1:]
            return not attrs or _names((path / f"{part}.py").read_text(encoding="utf-8"), attrs[0])
        else:
            return _names((path / "__init__.py").read_text(encoding="utf-8"), part)
    return True


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_named_paths_and_modules_exist(page: Path) -> None:
    spans = _code_spans(page)
    stale = [s for s in spans if _REPO_PATH.match(s) and not _path_exists(s)]
    stale += [s for s in spans if _FILE_NAME.match(s) and not _file_name_exists(s)]
    stale += [s for s in spans if _MODULE_PATH.match(s) and not s.endswith(_FILE_SUFFIXES) and not _module_exists(s)]
    assert not stale, f"{page.relative_to(ROOT)}: names paths or modules the tree does not have: {stale}"


def test_every_package_is_in_the_design_layout() -> None:
    design = (ROOT / "docs" / "design.md").read_text(encoding="utf-8")
    start = design.index("## Layout\n")
    layout = design[start:design.find("\n## ", start + 1)]
    names = [p.relative_to(ROOT).as_posix() for p in _packages()]
    missing = [name for name in names if f"`{name}/`" not in layout]
    assert not missing, f"packages docs/design.md's Layout does not list: {missing}"


def test_every_import_contract_is_in_the_design_notes() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    contracts = pyproject["tool"]["importlinter"]["contracts"]
    design = re.sub(r"\s+", " ", (ROOT / "docs" / "design.md").read_text(encoding="utf-8"))
    missing = [c["name"] for c in contracts if re.sub(r"\s+", " ", c["name"]) not in design]
    assert not missing, f"import-linter contracts docs/design.md does not list: {missing}"
