"""The README and docs: size, the CI command, links that resolve, code paths and names that exist, an indexed
results/ and the figure script."""
from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "results" / "README.md", ROOT / "notebooks" / "README.md",
         *sorted((ROOT / "docs").glob("*.md"))]
DOC_PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "experiments" / "README.md"]
NAME_PAGES = PAGES + [ROOT / "experiments" / "README.md"]
README_MAX_BYTES = 15_000
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
CODE_PATH = re.compile(r"(?<![\w/.-])((?:adajepa_mini|viewer|benchmarks|experiments|docs|tests)/[\w./-]*?\.py)\b")
"""a repository path of a Python file as the pages write it (from the repository root)"""
CODE_SPAN = re.compile(r"`([^`\n]+)`")
MODULE_NAME = re.compile(r"^(?:adajepa_mini\.)?([a-z_]+)\.([A-Za-z_]\w*)(?:\(.*\))?$")
"""``module.name`` or ``module.name(...)`` in a code span, e.g. `mpc.run_episodes` or `decoder.load_decoder(p, m)`"""
FILE_SUFFIXES = {"py", "pt", "json", "npz", "npy", "png", "md", "gz"}
"""``model.pt`` or ``train.py`` in a code span is a file, not a module attribute"""


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of a markdown page (lower case, punctuation dropped, spaces to '-')."""
    out, fenced = set(), False
    for line in page.read_text().splitlines():
        fenced ^= line.startswith("```")
        if not fenced and line.startswith("#"):
            title = line.lstrip("#").strip().lower().replace("`", "")
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


def test_readme_is_a_front_door():
    size = len((ROOT / "README.md").read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; move detail to docs/ (limit {README_MAX_BYTES})"


def test_ci_runs_the_readme_test_command_verbatim():
    command = ".venv/bin/pip install -q -r environment.txt && .venv/bin/python -m pytest -q"
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    line = next(ln.strip() for ln in readme.splitlines() if ln.strip().endswith(command))
    assert line in ci.splitlines(), f"README's test command {line!r} is not a line of .ci/run"


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(ROOT)) for p in PAGES])
def test_links_resolve(page):
    broken = []
    for target in LINK.findall(page.read_text()):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(target)
    assert not broken, f"{page.relative_to(ROOT)}: broken links {broken}"


@pytest.mark.parametrize("page", DOC_PAGES, ids=[str(p.relative_to(ROOT)) for p in DOC_PAGES])
def test_code_paths_exist(page):
    """Every adajepa_mini/, viewer/, benchmarks/, experiments/, docs/ or tests/ .py path a page names exists
    (the pages were once written against module names that a restructuring then moved)."""
    missing = sorted({path for path in CODE_PATH.findall(page.read_text()) if not (ROOT / path).is_file()})
    assert not missing, f"{page.relative_to(ROOT)} names files that do not exist: {missing}"


@pytest.mark.parametrize("page", NAME_PAGES, ids=[str(p.relative_to(ROOT)) for p in NAME_PAGES])
def test_module_names_exist(page):
    """Every `module.name` in a code span whose module is one of adajepa_mini's names an attribute it has."""
    import adajepa_mini

    modules = {m.name for m in pkgutil.iter_modules(adajepa_mini.__path__)}
    missing = []
    for span in CODE_SPAN.findall(page.read_text()):
        m = MODULE_NAME.match(span.strip())
        if m and m.group(1) in modules and m.group(2) not in FILE_SUFFIXES:
            if not hasattr(importlib.import_module(f"adajepa_mini.{m.group(1)}"), m.group(2)):
                missing.append(span)
    assert not missing, f"{page.relative_to(ROOT)} names what its module does not have: {missing}"


def test_every_result_file_is_indexed():
    index = (ROOT / "results" / "README.md").read_text()
    results = [p for p in (ROOT / "results").iterdir() if p.suffix in (".md", ".json", ".png") and p.name != "README.md"]
    missing = sorted({p.stem for p in results if p.stem not in index})
    assert not missing, f"results/README.md does not mention {missing}"


def test_episode_figure_script_runs(tmp_path):
    """docs/make_episode_figure.py (the README's picture) still runs against the library's API."""
    spec = importlib.util.spec_from_file_location("make_episode_figure", ROOT / "docs" / "make_episode_figure.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(["--max-steps", "1", "--columns", "0,1", "--out", str(tmp_path / "episode.png")])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (ROOT / "docs" / "episode.png").stat().st_size < 300_000
