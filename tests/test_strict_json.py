"""Every JSON stabcli writes is strict JSON: no NaN or Infinity (``JSON.parse`` and jq-free readers refuse
them). Each command's files and JSON lines are parsed with a parser that raises on those constants."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.io.reports import finite_or_null, strict_json
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight


def _strict(text: str) -> Any:
    def refuse(constant: str) -> Any:
        raise ValueError(f"non-strict JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def _run(*args: str) -> str:
    r = CliRunner().invoke(cli, list(args))
    assert r.exit_code == 0, r.output
    return r.stdout


def test_strict_json_turns_every_kind_of_non_finite_number_into_null() -> None:
    doc = {"a": math.nan, "b": [np.float32("inf"), np.float64(-np.inf), 1.5], "c": np.int64(3), "d": np.bool_(True),
           "e": np.array([1.0, np.nan]), "f": (math.inf,)}
    assert _strict(strict_json(doc)) == {"a": None, "b": [None, None, 1.5], "c": 3, "d": True, "e": [1.0, None],
                                         "f": [None]}
    assert finite_or_null(np.float32(2.0)) == 2.0


def test_every_json_output_of_every_command_is_strict(tiny_flight: Path, tmp_path: Path) -> None:
    flight = tiny_flight / "flight.mp4"
    lines = _run("stabilize", str(flight), "--controls", str(tiny_flight / "controls.csv"), "-o",
                 str(tmp_path / "s"), "--no-side-by-side", "--json-lines", "-q")
    lines += _run("metrics", str(tmp_path / "s" / "flight.stabilized.mp4"), "--truth", str(tiny_flight / "truth.csv"),
                  "--json")
    _run("compare", str(flight), "--controls", str(tiny_flight / "controls.csv"), "--truth",
         str(tiny_flight / "truth.csv"), "-o", str(tmp_path / "c"), "-q")
    _run("synth", str(tmp_path / "y"), "--seconds", "0.5", "--width", "96", "--height", "64")
    train = tmp_path / "train"
    write_synthetic_flight(train, SynthConfig(seconds=9.0, fps=15.0, width=160, height=96, seed=2, commands="rich"))
    _run("identify", str(train / "flight.mp4"), "--controls", str(train / "controls.csv"), "-o",
         str(tmp_path / "model.json"), "-q")
    files = sorted(tmp_path.rglob("*.json"))
    names = {p.name for p in files}
    assert {"flight.summary.json", "compare.json", "synth.json", "model.json"} <= names, names
    for path in files:
        _strict(path.read_text())
    records = [_strict(line) for line in lines.splitlines() if line.strip()]
    assert len(records) == 2 and records[0]["ok"] is True
    # The model a run identified goes back into --model as written.
    summary = _strict((tmp_path / "s" / "flight.summary.json").read_text())
    model = summary["model"].get("identified")
    if model is not None:
        (tmp_path / "again.json").write_text(json.dumps(model))
        _run("stabilize", str(flight), "--controls", str(tiny_flight / "controls.csv"), "--model",
             str(tmp_path / "again.json"), "-o", str(tmp_path / "a"), "--no-side-by-side", "-q")
