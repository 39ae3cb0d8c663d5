"""The docs hang together: every relative link of README.md and docs/*.md points to a file."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_relative_links_resolve(page: Path) -> None:
    targets = [t for t in LINK.findall(page.read_text()) if "://" not in t]
    missing = [t for t in targets if not (page.parent / t).exists()]
    assert not missing, f"{page.name} links to missing files: {missing}"


def test_every_docs_page_is_linked_from_the_readme() -> None:
    readme = (ROOT / "README.md").read_text()
    for page in PAGES[1:]:
        assert f"docs/{page.name}" in readme, f"README does not link docs/{page.name}"


def test_the_contracts_live_in_the_repository() -> None:
    """docs/conventions.md and docs/algorithms.md are the project's; nothing cites a copy
    outside the checkout (a clone has only itself)."""
    import subprocess

    assert (ROOT / "docs" / "conventions.md").is_file() and (ROOT / "docs" / "algorithms.md"
                                                              ).is_file()
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    outside = "../" + "shared"  # spelled apart so that this file does not cite it
    citing = [f for f in files if (ROOT / f).is_file() and not f.endswith((".onnx", ".png",
              ".jpg")) and outside in (ROOT / f).read_text(errors="ignore")]
    assert citing == []
