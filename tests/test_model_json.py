"""The model JSON loader: validated, never executed, only stabcli's own errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stabcli.errors import ModelError
from stabcli.intention.vehicle import default_model, load_model, model_from_json, save_model

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_only_raise_model_error(tmp_path_factory: pytest.TempPathFactory, data: bytes) -> None:
    p = tmp_path_factory.mktemp("m") / "m.json"
    p.write_bytes(data)
    try:
        load_model(p)
    except ModelError as exc:
        assert str(exc).startswith(str(p))


@settings(max_examples=200, deadline=None)
@given(json_values)
def test_random_json_only_raises_model_error(obj: object) -> None:
    try:
        model_from_json(obj, "m.json")
    except ModelError:
        pass


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["kp", "tp_s", "td_s"]), json_values)
def test_mutated_valid_model(key: str, value: object) -> None:
    doc = default_model().to_json()
    doc["channels"]["x"]["inputs"][0][key] = value
    try:
        m = model_from_json(doc, "m.json")
    except ModelError:
        return
    assert isinstance(getattr(m.channels["x"].inputs[0].dynamics, key.replace("kp", "kp")), float)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("version"), "unsupported model version None"),
        (lambda d: d.update(format="pickle"), "not a stabcli model"),
        (lambda d: d["channels"].update(angle={"inputs": []}), "unknown channel 'angle'"),
        (lambda d: d["channels"]["x"]["inputs"][0].update(kp=float("nan")), "NaN is not allowed"),
        (lambda d: d["channels"]["x"]["inputs"][0].update(tp_s=-1.0), "tp_s must be in"),
        (lambda d: d["channels"]["x"]["inputs"][0].update(command="throttle"), "command must be one of"),
        (lambda d: d["channels"]["x"]["inputs"][0]["static"].update(type="lambda"), "must be 'mlp' or 'polynomial'"),
        (lambda d: d["channels"]["x"]["inputs"][0].pop("td_s"), "lacks 'td_s'"),
    ],
)
def test_schema_errors(tmp_path: Path, mutate: object, message: str) -> None:
    doc = default_model().to_json()
    mutate(doc)  # type: ignore[operator]
    p = tmp_path / "m.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match=message):
        load_model(p)


def test_nan_literal_and_huge_file_rejected(tmp_path: Path) -> None:
    p = tmp_path / "nan.json"
    p.write_text('{"format": "stabcli-model", "version": 1, "channels": {}, "x": NaN}')
    with pytest.raises(ModelError, match="invalid JSON"):
        load_model(p)
    big = tmp_path / "big.json"
    with big.open("wb") as fh:
        fh.seek(5 * 1024 * 1024)
        fh.write(b"0")
    with pytest.raises(ModelError, match="too large"):
        load_model(big)


def test_round_trip(tmp_path: Path) -> None:
    p = tmp_path / "m.json"
    save_model(default_model(), p)
    assert load_model(p).channels == default_model().channels
