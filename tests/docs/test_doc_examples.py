"""The Python examples of the documentation pages and the README can fail when they go wrong.

The pages' ``.. doctest::`` blocks run in the doctest build, which compares what they print;
a block that prints nothing fails only if it raises. The README is no page of that build, so
its example runs here.
"""

import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
PAGES = sorted((ROOT / "docs").glob("*.rst"))
_DOCTEST = re.compile(r"^( *)\.\. doctest::[^\n]*\n((?:\n|\1   .*\n)+)", re.M)


def doctest_blocks(page: Path) -> list[str]:
    return [block for _, block in _DOCTEST.findall(page.read_text())]


BLOCKS = [(page, block) for page in PAGES for block in doctest_blocks(page)]


@pytest.mark.parametrize(("page", "block"), BLOCKS,
                         ids=[f"{page.name}:{n}" for n, (page, _) in enumerate(BLOCKS)])
def test_doctest_block_shows_output_to_compare(page, block):
    output = [line for line in (line.strip() for line in block.splitlines())
              if line and not line.startswith((">>>", "..."))]
    first = next(line.strip() for line in block.splitlines() if line.strip())
    assert output, f"{page.name}: the block starting {first!r} prints nothing to compare"


def test_the_reader_finds_the_blocks():
    # A reader that found no block would pass the test above.
    pages = {page.name for page, _ in BLOCKS}
    assert {"getting-started.rst", "concepts.rst", "stereo.rst"} <= pages


def test_readme_example_runs_and_gives_a_confidence_map():
    (example,) = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    namespace: dict = {}
    exec(compile(example, "README.md", "exec"), namespace)
    confidence, logits = namespace["confidence"], namespace["logits"]
    assert confidence.shape == (2, 1, 64, 64)
    assert ((confidence >= 0) & (confidence <= 1)).all()
    assert torch.isfinite(namespace["loss"]) and namespace["loss"].ndim == 0
    assert logits.grad is not None and torch.isfinite(logits.grad).all()
    assert namespace["pred"].grad is not None
