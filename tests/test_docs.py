"""The docs cannot rot: every ``python`` block of every page runs (the blocks of a page in
order, in one namespace, in a fresh folder; the how-to guides in test_docs_howto.py, so that
two workers share the pages), and the API page covers every export."""

import inspect
import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.DOTALL | re.MULTILINE)


def pages(folder: Path) -> list[Path]:
    """The pages directly in ``folder`` that hold python blocks."""
    return sorted(p for p in folder.glob("*.md") if "```python" in p.read_text())


def run_page(page: Path, tmp_path: Path, monkeypatch) -> None:
    """Run the python blocks of ``page`` in order, in one namespace, in ``tmp_path``."""
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": f"docs.{page.stem}"}
    for i, block in enumerate(BLOCK.findall(page.read_text())):
        exec(compile(block, f"{page.name}[block {i}]", "exec"), namespace)  # noqa: S102


@pytest.mark.parametrize("page", pages(DOCS), ids=lambda p: p.name)
def test_every_code_block_of_the_page_runs(page, tmp_path, monkeypatch):
    run_page(page, tmp_path, monkeypatch)


def test_every_page_with_code_is_tested():
    folders = {p.parent for p in DOCS.rglob("*.md") if "```python" in p.read_text()}
    assert folders <= {DOCS, DOCS / "how-to"}, f"pages in {folders} are not run by any test"


def test_the_api_reference_lists_every_export():
    import jaxilc.models
    import jaxilc.stage

    api = (DOCS / "api.md").read_text()
    missing = []
    for mod in (jaxilc, jaxilc.qp, jaxilc.executors, jaxilc.models, jaxilc.stage):
        exported = [n for n in vars(mod) if not n.startswith("_") and n != "annotations"
                    and not inspect.ismodule(getattr(mod, n))]
        missing += [f"{mod.__name__}.{n}" for n in exported if f"::: {mod.__name__}.{n}\n" not in api]
    assert not missing, f"docs/api.md lacks {missing}"
