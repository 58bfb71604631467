"""Every python block of the how-to guides runs (see test_docs.py)."""

import pytest
from test_docs import DOCS, pages, run_page


@pytest.mark.parametrize("page", pages(DOCS / "how-to"), ids=lambda p: p.name)
def test_every_code_block_of_the_guide_runs(page, tmp_path, monkeypatch):
    run_page(page, tmp_path, monkeypatch)
