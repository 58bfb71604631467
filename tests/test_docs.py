"""The docs cannot rot: every ``python`` block of every page runs (the blocks of a page in
order, in one namespace, in a fresh folder), and the API page covers every export."""

import inspect
import re
from pathlib import Path

import pytest

import jaxilc

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md") if "```python" in p.read_text())
BLOCK = re.compile(r"^```python\n(.*?)^```", re.DOTALL | re.MULTILINE)


@pytest.mark.parametrize("page", PAGES, ids=[str(p.relative_to(DOCS)) for p in PAGES])
def test_every_code_block_of_the_page_runs(page, tmp_path, monkeypatch):
    blocks = BLOCK.findall(page.read_text())
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": f"docs.{page.stem}"}
    for i, block in enumerate(blocks):
        exec(compile(block, f"{page.name}[block {i}]", "exec"), namespace)  # noqa: S102


def test_the_api_reference_lists_every_export():
    api = (DOCS / "api.md").read_text()
    exported = [n for n in dir(jaxilc) if not n.startswith("_") and not inspect.ismodule(getattr(jaxilc, n))]
    missing = [n for n in exported if f"::: jaxilc.{n}\n" not in api]
    assert not missing, f"docs/api.md lacks {missing}"
