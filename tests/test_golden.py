"""The bundled sample's outputs are unchanged unless a change means to change them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests import golden


@pytest.mark.slow
def test_sample_outputs_match_stored_digest(tmp_path: Path) -> None:
    stored = json.loads(golden.STORED.read_text())
    digest = golden.compute(tmp_path)
    assert digest == stored, "run `python -m tests.golden` to see which output changed"
