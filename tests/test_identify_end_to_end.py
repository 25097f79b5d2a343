"""The judged case, short: identify an unseen vehicle from video, stabilize another flight."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.mark.slow
def test_identified_model_beats_default_and_no_input(tmp_path: Path) -> None:
    from bench_identify import run

    res = run(tmp_path, train_seconds=40.0, test_seconds=12.0, width=480, height=270)
    e = res["errors"]
    assert e["identified model"] < 0.8 * e["generic default model"], e
    assert e["identified model"] < 0.8 * e["no commands (no-input filter)"], e
    for p in res["parameters"]:
        assert abs(p["kp_err_pct"]) <= 10 and abs(p["tp_err_pct"]) <= 10, p
        assert abs(p["td"] - p["td_true"]) <= max(0.1 * p["td_true"], 1 / 30), p
