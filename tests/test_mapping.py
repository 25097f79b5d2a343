"""The ``--map`` language: offsets parsed in linear time, and a whole spec checked without a log."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stabcli.errors import ConfigError
from stabcli.io.logs.mapping import CSV_MAPPING, Source, check_map_spec, parse_mapping

# (body, field, offset): what the offset form parses to; the sign is the first one after which
# only a number follows, as the regular expression it replaces matched it.
OFFSETS = [
    ("(C1-1500)", "C1", -1500.0),
    ("(C1 - 1500)", "C1", -1500.0),
    ("(CH1(us)-1500)", "CH1(us)", -1500.0),
    ("(thrust_body[2]+0.5)", "thrust_body[2]", 0.5),
    ("(C1-1e-5)", "C1", -1e-5),
    ("(C1e-5)", "C1e", -5.0),
    ("(a-b-5)", "a-b", -5.0),
    ("(x+-5)", "x+", -5.0),
    ("(a+1+2)", "a+1", 2.0),
    ("(x-5 )", "x", -5.0),
    ("(x - .5)", "x", -0.5),
    ("(x-5.)", "x", -5.0),
    ("( rc  command -  7 )", "rc  command", -7.0),
]


@pytest.mark.parametrize(("body", "field", "offset"), OFFSETS, ids=[o[0] for o in OFFSETS])
def test_offsets(body: str, field: str, offset: float) -> None:
    assert parse_mapping(f"roll={body}/500", base=CSV_MAPPING).roll == Source(field, 1 / 500, offset)


@pytest.mark.parametrize("body", ["(-x-5)", "(x)", "(x-)", "(x-5e)", "(x-5", "( -5)", "(x-1e999)"])
def test_bad_offsets(body: str) -> None:
    with pytest.raises(ConfigError, match=r"control mapping roll=.*: (expected \(FIELD\+NUMBER\)|the offset is not)"):
        parse_mapping(f"roll={body}", base=CSV_MAPPING)


_HUGE = r"""
import sys
from stabcli.errors import ConfigError
from stabcli.io.logs.mapping import check_map_spec
n = 100_000
for spec in ("roll=(" + " " * n + "x)", "roll=(x" + " " * n + "-5)", "roll=(x-" + " " * n + "5)",
             "roll=(" + "-" * n + "x-5)", "roll=(" + "+1" * n + ")", "roll=(" + "x" * n + "-" + "1" * n + "e)"):
    try:
        check_map_spec(spec)
        print("parsed")
    except ConfigError as exc:
        print("refused", str(exc)[:60])
"""


def test_a_spec_of_100k_spaces_or_signs_is_parsed_or_refused_at_once() -> None:
    """100k spaces inside the parentheses took minutes (a regular expression that backtracked over
    them, cubic in their number). The parse is linear; the timeout only guards against a hang."""
    r = subprocess.run([sys.executable, "-c", _HUGE], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert [ln.split(" ", 1)[0] for ln in lines] == ["refused", "parsed", "parsed", "refused", "refused", "refused"]
    assert all(ln.startswith("refused control mapping roll='(") for ln in lines if ln != "parsed"), lines


def test_check_map_spec_splits_like_split_channel_items_once_every_item_parsed() -> None:
    assert check_map_spec(None) == (None, {})
    assert check_map_spec("angle=roll,x=roll+yaw") == (None, {"angle": ("roll",), "x": ("roll", "yaw")})
    assert check_map_spec("roll=(C1-1500)/500, scale=none, time=0.001*t") == (
        "roll=(C1-1500)/500, time=0.001*t", {"scale": ()})


@pytest.mark.parametrize(("spec", "problem"), [
    ("roll=roll/0", "divisor '0' must be a finite, non-zero number"),  # read the log first, and exit 1, before
    ("x=banana", "a channel item names the commands"),
    ("roll=1e999*roll", "scale factor is not finite"),
    ("pitch=2", "a constant command must be within [-1, 1]"),
    ("time=5", "time must come from a column or the log"),
    ("foo=1", "unknown name 'foo'"),
    ("roll", "is not NAME=SOURCE"),
    ("roll=a,roll=b", "'roll' is given more than once"),
    ("angle=roll,angle=yaw", "channel 'angle' is given more than once"),
    ("roll=(x-)", "expected (FIELD+NUMBER)"),
    ("", "empty control mapping"),
    ("  ", "empty control mapping"),
])
def test_check_map_spec_refuses_every_syntax_error_without_a_log(spec: str, problem: str) -> None:
    with pytest.raises(ConfigError) as err:
        check_map_spec(spec)
    assert problem in str(err.value) and "\n" not in str(err.value)
