"""Shared fixtures: small synthetic flights rendered once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight

SHARED_VIDEOS = Path(__file__).resolve().parents[1].parent / "shared" / "videos"


@pytest.fixture(scope="session")
def small_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4 s, 480x270, 30 fps pilot flight with ground truth."""
    out = tmp_path_factory.mktemp("flight")
    write_synthetic_flight(out, SynthConfig(seconds=4.0, fps=30.0, width=480, height=270, seed=3))
    return out


@pytest.fixture(scope="session")
def tiny_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 1.5 s, 192x108 flight for CLI plumbing tests."""
    out = tmp_path_factory.mktemp("tiny")
    write_synthetic_flight(out, SynthConfig(seconds=1.5, fps=20.0, width=192, height=108, seed=5))
    return out
