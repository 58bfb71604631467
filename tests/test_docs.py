"""The docs cannot rot: every ``python`` block of every page runs (the blocks of a page in
order, in one namespace, in a fresh folder), and the API page covers every export."""

import inspect
import re
from pathlib import Path

import pytest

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
    import jaxilc.models
    import jaxilc.stage

    api = (DOCS / "api.md").read_text()
    missing = []
    for mod in (jaxilc, jaxilc.models, jaxilc.stage):
        exported = [n for n in vars(mod) if not n.startswith("_") and n != "annotations"
                    and not inspect.ismodule(getattr(mod, n))]
        missing += [f"{mod.__name__}.{n}" for n in exported if f"::: {mod.__name__}.{n}\n" not in api]
    assert not missing, f"docs/api.md lacks {missing}"
