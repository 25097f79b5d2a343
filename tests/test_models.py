"""The model JSON loader: validated, never executed, only stabcli's own errors."""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stabcli.errors import ModelError
from stabcli.io.models import MAX_ABS_KP, default_model, load_model, model_from_json, save_model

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


INPUT = ("channels", "x", "inputs", 0)
STATIC = (*INPUT, "static")
#: Where each location is named in the loader's messages.
NAMES = {
    INPUT: "channels.x.inputs[0]",
    STATIC: "channels.x.inputs[0].static",
    ("identified_at",): "identified_at",
}

WRONG_TYPES = ["0.25", None, True, False]
NESTED = [[0.25], {"value": 0.25}, [[0.25]]]
NAN_LIKE = [float("nan"), float("inf"), float("-inf"), "NaN"]


def _name(path: tuple[object, ...]) -> str:
    if path in NAMES:
        return NAMES[path]
    if len(path) == 1:
        return str(path[0])
    parent, last = path[:-1], path[-1]
    return f"{_name(parent)}[{last}]" if isinstance(last, int) else f"{_name(parent)}.{last}"


def _cases() -> list[tuple[tuple[object, ...], str, object, str]]:
    """(location, kind, new value or the marker MISSING, what the message must contain)."""
    cases: list[tuple[tuple[object, ...], str, object, str]] = []
    numbers = [(*INPUT, "kp"), (*INPUT, "tp_s"), (*INPUT, "td_s"), (*STATIC, "b2"), (*STATIC, "w1", 0),
               (*STATIC, "w2", 4), ("identified_at", "fps"), ("identified_at", "width")]
    for path in numbers:
        for kind, values in (("wrong type", WRONG_TYPES), ("nested", NESTED), ("nan-like", NAN_LIKE)):
            # None is the valid "not recorded" for the identified_at metadata.
            cases += [(path, kind, v, _name(path)) for v in values if not (v is None and path[0] == "identified_at")]
    lists = [(*STATIC, "w1"), (*STATIC, "b1"), (*STATIC, "w2")]
    for path in lists:
        cases += [(path, "not a list", v, _name(path)) for v in (0.5, "1,2", None, {"0": 1.0}, [])]
        cases += [(path, "too long", [0.1] * 65, _name(path))]
    cases += [
        ((*STATIC, key), "length mismatch", [1.0, 2.0], f"{_name(STATIC)}: w1, b1 and w2 must have the same length")
        for key in ("w1", "b1", "w2")
    ]
    for key in ("command", "static", "kp", "tp_s", "td_s"):
        cases.append(((*INPUT, key), "missing", MISSING, f"{_name(INPUT)} lacks '{key}'"))
    for key in ("w1", "b1", "w2", "b2"):
        cases.append(((*STATIC, key), "missing", MISSING, f"{_name(STATIC)} lacks '{key}'"))
    cases.append(((*STATIC, "type"), "missing", MISSING, f"{_name(STATIC)} must be an object with a 'type'"))
    for value in (0.0, -1.0, 60.001, 1e9):
        cases.append(((*INPUT, "tp_s"), "out of range", value, f"{_name(INPUT)}.tp_s must be in (0, 60] s"))
    for value in (-1e-6, -1.0, 10.001):
        cases.append(((*INPUT, "td_s"), "out of range", value, f"{_name(INPUT)}.td_s must be in [0, 10] s"))
    for value in ("throttle", "Roll", None, 0, ["roll"]):
        cases.append(((*INPUT, "command"), "unknown", value, f"{_name(INPUT)}.command must be one of"))
    for value in ("lambda", None, 1, ["mlp"]):
        cases.append(((*STATIC, "type"), "unknown", value, f"{_name(STATIC)}.type must be 'tanh', 'mlp' or 'polynomial'"))
    for value in (None, 1.0, "mlp", [1.0]):
        cases.append((STATIC, "not an object", value, f"{_name(STATIC)} must be an object with a 'type'"))
    for value in (None, 0.3, "x", [{}]):
        cases.append((INPUT, "not an object", value, f"{_name(INPUT)} must be an object"))
    cases += [
        (("channels", "x", "inputs"), "not a list", {"0": {}}, "channels.x.inputs must be a list"),
        (("channels", "x"), "not an object", [], "channels.x.inputs must be a list"),
        (("channels",), "not an object", [], "'channels' must be an object"),
        (("channels", "roll"), "unknown channel", {"inputs": []}, "unknown channel 'roll'"),
        (("identified_at",), "not an object", [1, 2], "'identified_at' must be an object"),
        (("description",), "wrong type", 3, "'description' must be a string"),
        (("version",), "wrong", 2, "unsupported model version 2"),
        (("version",), "missing", MISSING, "unsupported model version None"),
        (("format",), "wrong", "stabcli-model ", "not a stabcli model"),
        (("format",), "missing", MISSING, "not a stabcli model"),
    ]
    return cases


MISSING = object()
CASES = _cases()


def _mutated(path: tuple[object, ...], value: object) -> dict[str, object]:
    doc = default_model().to_json()
    node = doc
    for key in path[:-1]:
        node = node[key]  # type: ignore[index]
    if value is MISSING:
        del node[path[-1]]  # type: ignore[attr-defined]
    else:
        node[path[-1]] = value  # type: ignore[index]
    return doc


def test_the_unmutated_document_loads() -> None:
    """The shipped file, read as plain JSON (not through the loader), loads unchanged."""
    raw = json.loads(resources.files("stabcli").joinpath("data/default_model.json").read_text(encoding="utf-8"))
    m = model_from_json(raw, "m.json")
    assert m.to_json() == raw
    assert default_model().to_json() == raw
    inp = raw["channels"]["x"]["inputs"][0]
    dyn = m.channels["x"].inputs[0].dynamics
    assert (dyn.kp, dyn.tp_s, dyn.td_s) == (inp["kp"], inp["tp_s"], inp["td_s"])


@pytest.mark.parametrize(
    ("path", "kind", "value", "names"), CASES, ids=[f"{_name(c[0])}-{c[1]}-{i}" for i, c in enumerate(CASES)]
)
def test_mutated_valid_model(path: tuple[object, ...], kind: str, value: object, names: str) -> None:
    doc = _mutated(path, value)
    assert doc != default_model().to_json() or kind == "nan-like"  # NaN != NaN: still a real change
    with pytest.raises(ModelError) as info:
        model_from_json(doc, "m.json")
    message = str(info.value)
    assert message.startswith("m.json: ")
    assert names in message, f"{kind} mutation of {_name(path)}: {message!r} does not name {names!r}"


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["kp", "tp_s", "td_s"]), json_values | st.floats(-1.0, 70.0) | st.integers(-2, 70))
def test_any_value_of_a_dynamics_key_is_loaded_exactly_or_rejected_by_name(key: str, value: object) -> None:
    doc = _mutated((*INPUT, key), value)
    try:
        m = model_from_json(doc, "m.json")
    except ModelError as exc:
        assert f"channels.x.inputs[0].{key}" in str(exc)
        return
    # Accepted: only a finite number within the key's range, loaded unchanged.
    assert isinstance(value, (int, float)) and not isinstance(value, bool)
    assert math.isfinite(value)
    assert {"kp": abs(value) <= MAX_ABS_KP, "tp_s": 0 < value <= 60, "td_s": 0 <= value <= 10}[key]
    got = getattr(m.channels["x"].inputs[0].dynamics, key)
    assert type(got) is float and got == value


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("version"), "unsupported model version None"),
        (lambda d: d.update(format="pickle"), "not a stabcli model"),
        (lambda d: d["channels"].update(pan={"inputs": []}), "unknown channel 'pan'"),
        (lambda d: d["channels"]["x"]["inputs"][0].update(kp=float("nan")), "NaN is not allowed"),
        (lambda d: d["channels"]["x"]["inputs"][0].update(tp_s=-1.0), "tp_s must be in"),
        (lambda d: d["channels"]["x"]["inputs"][0].update(command="throttle"), "command must be one of"),
        (lambda d: d["channels"]["x"]["inputs"][0]["static"].update(type="lambda"), "must be 'tanh', 'mlp' or 'polynomial'"),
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


def test_new_static_forms_validation_and_the_angle_round_trip(tmp_path: Path) -> None:
    """A tanh static part, a clipped network and polynomial, a per-input validation record and an
    angle channel are written and read back; files without them (older ones) still load."""
    from stabcli.intention.vehicle import (
        ChannelModel,
        Fopdt,
        InputModel,
        MlpStatic,
        PolynomialStatic,
        TanhStatic,
        VehicleModel,
    )
    from stabcli.io.models import load_model, save_model

    model = VehicleModel(channels={
        "angle": ChannelModel("angle", (InputModel("roll", TanhStatic(0.8), Fopdt(0.9, 0.1, 0.05),
                                                   {"static": "tanh", "rmse_tanh": 0.01, "rmse_mlp": None}),)),
        "y": ChannelModel("y", (InputModel("pitch", MlpStatic((1.0,), (0.0,), (0.5,), 0.0, (-0.8, 0.9)),
                                           Fopdt(0.2, 0.2, 0.1)),
                                InputModel("altitude", PolynomialStatic((0.1, 0.0, 0.3, 0.0), (-1.0, 0.5)),
                                           Fopdt(0.1, 0.3, 0.0)))),
    })
    p = tmp_path / "m.json"
    save_model(model, p)
    back = load_model(p)
    assert back.channels == model.channels
    assert json.loads(p.read_text())["units"]["angle"] == "rad per second"
    mlp = back.channels["y"].inputs[0].static
    assert float(mlp(np.array([5.0]))[0]) == pytest.approx(0.5 * np.tanh(0.9))  # flat beyond its range
    doc = json.loads(p.read_text())
    doc["channels"]["y"]["inputs"][0]["static"]["q_range"] = [0.5, 0.2]
    with pytest.raises(ModelError, match=r"channels.y.inputs\[0\].static.q_range must be \[low, high\]"):
        model_from_json(doc, "m.json")
    doc["channels"]["y"]["inputs"][0]["static"] = {"type": "tanh", "limit": 0}
    with pytest.raises(ModelError, match=r"channels.y.inputs\[0\].static.limit must be in \(0, 1000\]"):
        model_from_json(doc, "m.json")
    doc["channels"]["y"]["inputs"][0]["static"] = {"type": "tanh", "limit": 1}
    doc["channels"]["y"]["inputs"][0]["validation"] = [1]
    with pytest.raises(ModelError, match=r"channels.y.inputs\[0\].validation must be an object"):
        model_from_json(doc, "m.json")
