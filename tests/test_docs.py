"""The README and docs: size, the CI command, links that resolve, an indexed results/ and the figure script."""
from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", ROOT / "results" / "README.md", ROOT / "notebooks" / "README.md",
         *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_BYTES = 15_000
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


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
