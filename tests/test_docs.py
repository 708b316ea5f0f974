"""The examples of docs/api.md run as written (doctest, one shared namespace, in page order)."""

import doctest
import logging
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_api_page_examples_run():
    import torchrl  # noqa: F401  (it sets its logger to INFO when first imported)

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines would read as example output
    failures, tried = doctest.testfile(
        str(ROOT / "docs" / "api.md"), module_relative=False, optionflags=doctest.NORMALIZE_WHITESPACE, verbose=False
    )
    assert tried >= 30, f"only {tried} examples found"
    assert failures == 0, f"{failures} of {tried} examples in docs/api.md failed (see the captured output)"
