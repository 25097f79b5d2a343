"""stabcli.config: the defaults, every validation error, copies and the JSON form."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from stabcli.config import (
    BORDERS,
    DEFAULT_ANALYSIS_SCALE,
    FAILURE_POLICIES,
    FEATURES,
    MAX_ANALYSIS_WIDTH,
    RANSAC_VARIANTS,
    CompensationConfig,
    EncoderConfig,
    EstimationConfig,
    FilterConfig,
    StabilizerConfig,
)
from stabcli.errors import ConfigError, StabcliError

# --- defaults ---------------------------------------------------------------------------------------------------


def test_estimation_defaults() -> None:
    assert dataclasses.asdict(EstimationConfig()) == {
        "features": "klt", "ransac": "photometric", "hypotheses": 32, "patience": None, "analysis_scale": None,
        "cost_width": 128,
        "max_features": 400, "min_matches": 12, "inlier_threshold_px": 2.0, "seed": 0, "noise_probe_every": 4,
    }


def test_filter_defaults() -> None:
    assert dataclasses.asdict(FilterConfig()) == {
        "jitter_xy": 0.004, "jitter_angle_deg": 0.6, "jitter_log_scale": 0.004,
        "drift_xy": 0.001, "drift_angle_deg": 0.15, "drift_log_scale": 0.002,
        "model_xy": 0.01, "model_log_scale": 0.01, "model_angle_deg": 1.5,
        "free_accel_xy": 0.015, "free_accel_angle_deg": 1.0, "free_accel_log_scale": 0.03,
        "fallback": True, "fallback_evidence_low": 0.1, "fallback_evidence_high": 0.5, "innovation_window_s": 0.3,
        "horizon": "auto", "horizon_roll_deg": 2.0, "noise": "fixed", "model_noise": "auto", "lookahead": 0.0,
        "smoothness_s": None,
    }


def test_compensation_encoder_and_stabilizer_defaults() -> None:
    assert dataclasses.asdict(CompensationConfig()) == {
        "margin": 0.04, "max_shift_px": None, "max_rotation_deg": None, "max_zoom": 0.02, "border": "crop", "knee": 0.6, "crop": "fit", "fit_percentile": 99.0, "project": True,
        "interpolation": "cubic", "zoom_window_s": 2.0,
    }
    assert dataclasses.asdict(EncoderConfig()) == {
        "codec": "libx264", "crf": 18, "preset": "medium", "side_by_side": True, "side_by_side_scale": None,
        "side_by_side_preset": "superfast", "side_by_side_crf": 20, "output_format": "mp4", "pix_fmt": None,
        "data_streams": True,
    }
    s = StabilizerConfig()
    assert (s.estimation, s.filter, s.compensation) == (EstimationConfig(), FilterConfig(), CompensationConfig())
    assert (s.on_failure, s.use_controls) == ("predict", True)
    # Each default instance is its own object (default_factory, not one shared default).
    assert StabilizerConfig().estimation is not s.estimation


def test_name_lists_match_the_literal_types() -> None:
    assert FEATURES == ("klt", "orb", "sift") == tuple(DEFAULT_ANALYSIS_SCALE)
    assert RANSAC_VARIANTS == ("photometric", "inliers")
    assert FAILURE_POLICIES == ("predict", "identity")
    assert BORDERS == ("crop", "black", "replicate", "reflect")
    for f in FEATURES:
        EstimationConfig(features=f)  # type: ignore[arg-type]
    for r in RANSAC_VARIANTS:
        EstimationConfig(ransac=r)  # type: ignore[arg-type]
    for b in BORDERS:
        CompensationConfig(border=b)  # type: ignore[arg-type]
    for p in FAILURE_POLICIES:
        StabilizerConfig(on_failure=p)  # type: ignore[arg-type]


# --- derived values ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("features", "scale", "width", "expected"),
    [
        ("klt", None, 640, 1.0),
        ("klt", None, 1280, 1.0),
        ("klt", None, 3840, 1280 / 3840),  # 4K is analysed at most 1280 px wide
        ("orb", None, 1920, 0.5),
        ("sift", None, 3840, 1280 / 3840),
        ("orb", 0.3, 640, 0.3),  # an explicit scale wins over the per-feature default
        ("klt", 0.8, 3200, 0.4),  # ... but not over the width cap
        ("klt", None, 0, 1.0),  # no width: the base scale
    ],
)
def test_effective_scale(features: str, scale: float | None, width: int, expected: float) -> None:
    cfg = EstimationConfig(features=features, analysis_scale=scale)  # type: ignore[arg-type]
    assert cfg.effective_scale(width) == pytest.approx(expected, rel=1e-12)
    if width:
        assert cfg.effective_scale(width) * width <= MAX_ANALYSIS_WIDTH + 1e-9


def test_shift_bounds() -> None:
    assert CompensationConfig().shift_bounds_px(640, 360) == pytest.approx((25.6, 14.4))
    assert CompensationConfig(margin=0.1).shift_bounds_px(1920, 1080) == pytest.approx((192.0, 108.0))
    assert CompensationConfig(margin=0.1, max_shift_px=7.5).shift_bounds_px(1920, 1080) == (7.5, 7.5)
    assert CompensationConfig(margin=0.0).shift_bounds_px(640, 360) == (0.0, 0.0)


# --- validation -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"features": "surf"}, "unknown feature type 'surf' \\(choose from klt, orb, sift\\)"),
        ({"ransac": "lmeds"}, "unknown RANSAC variant 'lmeds'"),
        ({"hypotheses": 0}, "hypotheses must be between 1 and 1000"),
        ({"hypotheses": 1001}, "hypotheses must be between 1 and 1000"),
        ({"analysis_scale": 0.049}, "analysis scale must be in \\[0.05, 1\\]"),
        ({"analysis_scale": 1.01}, "analysis scale must be in \\[0.05, 1\\]"),
        ({"analysis_scale": float("nan")}, "analysis scale must be in \\[0.05, 1\\]"),
        ({"cost_width": 31}, "cost width must be in \\[32, 4096\\] px"),
        ({"cost_width": 4097}, "cost width must be in \\[32, 4096\\] px"),
        ({"min_matches": 3}, "min_matches must be at least 4"),
        ({"max_features": 11}, "max_features must be at least min_matches"),
        ({"max_features": 20, "min_matches": 21}, "max_features must be at least min_matches"),
    ],
)
def test_estimation_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=f"^{message}"):
        EstimationConfig(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"hypotheses": 1}, {"hypotheses": 1000}, {"analysis_scale": 0.05}, {"analysis_scale": 1.0},
        {"cost_width": 32}, {"cost_width": 4096}, {"min_matches": 4, "max_features": 4},
    ],
)
def test_estimation_limits_are_inclusive(kwargs: dict[str, object]) -> None:
    cfg = EstimationConfig(**kwargs)  # type: ignore[arg-type]
    assert all(getattr(cfg, k) == v for k, v in kwargs.items())


#: The noise levels and thresholds: positive numbers (the look-ahead may be 0 or "all", the smoothness None).
FILTER_FLOATS = [f.name for f in dataclasses.fields(FilterConfig) if isinstance(f.default, float) and f.name != "lookahead"]


def test_every_float_filter_setting_is_checked() -> None:
    assert len(FILTER_FLOATS) == 16 and "fallback" not in FILTER_FLOATS and "horizon" not in FILTER_FLOATS


@pytest.mark.parametrize("key", FILTER_FLOATS)
@pytest.mark.parametrize("value", [0.0, -0.5, float("nan"), float("inf"), -float("inf")])
def test_filter_errors_name_the_setting(key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=f"^filter setting {key} must be a positive number$"):
        FilterConfig(**{key: value})  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [-0.5, float("nan"), float("inf"), 61.0, "half", True])
def test_lookahead_is_seconds_or_all(value: object) -> None:
    with pytest.raises(ConfigError, match="^look-ahead must be 'all' or a number of seconds in \\[0, 60\\]$"):
        FilterConfig(lookahead=value)  # type: ignore[arg-type]
    assert FilterConfig(lookahead="all").looks_ahead and FilterConfig(lookahead=0.5).looks_ahead
    assert not FilterConfig().looks_ahead


@pytest.mark.parametrize("value", [0.0, 0.01, 31.0, float("nan"), True])
def test_smoothness_is_a_time_constant_in_range(value: object) -> None:
    with pytest.raises(ConfigError, match="^smoothness must be between 0.02 and 30 s$"):
        FilterConfig(smoothness_s=value)  # type: ignore[arg-type]


@pytest.mark.parametrize("value", [0, -1])
def test_filter_rejects_non_positive_integers(value: int) -> None:
    with pytest.raises(ConfigError):
        FilterConfig(jitter_xy=value)


@pytest.mark.parametrize(("low", "high"), [(2.0, 2.0), (2.5, 2.0)])
def test_filter_fallback_evidence_thresholds_must_be_ordered(low: float, high: float) -> None:
    with pytest.raises(ConfigError, match="^fallback_evidence_high must exceed fallback_evidence_low$"):
        FilterConfig(fallback_evidence_low=low, fallback_evidence_high=high)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"margin": -0.01}, "margin must be in \\[0, 0.3\\]"),
        ({"margin": 0.31}, "margin must be in \\[0, 0.3\\]"),
        ({"margin": float("nan")}, "margin must be in \\[0, 0.3\\]"),
        ({"max_shift_px": -1.0}, "max shift must be in \\[0, 10000\\] px"),
        ({"max_shift_px": 10000.5}, "max shift must be in \\[0, 10000\\] px"),
        ({"max_shift_px": float("nan")}, "max shift must be in \\[0, 10000\\] px"),
        ({"max_rotation_deg": -0.1}, "max rotation must be in \\[0, 30\\] degrees"),
        ({"max_rotation_deg": 30.5}, "max rotation must be in \\[0, 30\\] degrees"),
        ({"max_zoom": -0.01}, "max zoom must be in \\[0, 0.3\\]"),
        ({"max_zoom": 0.31}, "max zoom must be in \\[0, 0.3\\]"),
        ({"border": "wrap"}, "unknown border mode 'wrap'"),
        ({"knee": 1.0}, "knee must be in \\[0, 1\\)"),
        ({"knee": -0.1}, "knee must be in \\[0, 1\\)"),
    ],
)
def test_compensation_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=f"^{message}$"):
        CompensationConfig(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kwargs",
    [{"margin": 0.0}, {"margin": 0.3}, {"max_shift_px": 0.0}, {"max_shift_px": 10000.0}, {"max_rotation_deg": 0.0},
     {"max_rotation_deg": 30.0}, {"max_zoom": 0.0}, {"max_zoom": 0.3}, {"knee": 0.0}, {"knee": 0.999}],
)
def test_compensation_limits_are_inclusive(kwargs: dict[str, object]) -> None:
    CompensationConfig(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"crf": -1}, "crf must be in \\[0, 63\\]"),
        ({"crf": 64}, "crf must be in \\[0, 63\\]"),
        ({"side_by_side_scale": 0.09}, "side-by-side scale must be in \\[0.1, 1\\]"),
        ({"side_by_side_scale": 1.01}, "side-by-side scale must be in \\[0.1, 1\\]"),
        ({"side_by_side_crf": 64}, "side-by-side crf must be in \\[0, 63\\]"),
    ],
)
def test_encoder_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=f"^{message}$"):
        EncoderConfig(**kwargs)  # type: ignore[arg-type]


def test_encoder_limits_are_inclusive() -> None:
    assert [EncoderConfig(crf=c).crf for c in (0, 63)] == [0, 63]
    assert [EncoderConfig(side_by_side_scale=s).side_by_side_scale for s in (0.1, 1.0)] == [0.1, 1.0]
    # The default: half size, at most 640 px per half; a given scale is kept at any size.
    assert [EncoderConfig().side_by_side_scale_for(w) for w in (640, 1280, 1920, 3840)] == [0.5, 0.5, 1 / 3, 1 / 6]
    assert EncoderConfig(side_by_side_scale=0.5).side_by_side_scale_for(3840) == 0.5


def test_stabilizer_failure_policy_error() -> None:
    with pytest.raises(ConfigError, match="^unknown failure policy 'skip'$"):
        StabilizerConfig(on_failure="skip")  # type: ignore[arg-type]


def test_config_errors_are_stabcli_errors() -> None:
    """The CLI maps every StabcliError to exit code 1 with its message."""
    assert issubclass(ConfigError, StabcliError) and not issubclass(ConfigError, ValueError)


# --- copies -----------------------------------------------------------------------------------------------------


def _non_default() -> StabilizerConfig:
    return StabilizerConfig(
        estimation=EstimationConfig(features="orb", ransac="inliers", hypotheses=7, analysis_scale=0.5, cost_width=64,
                                    max_features=99, min_matches=9, inlier_threshold_px=1.5, seed=11),
        filter=FilterConfig(jitter_xy=0.01, drift_angle_deg=0.3, fallback=False, fallback_evidence_low=0.2,
                            fallback_evidence_high=0.8, innovation_window_s=0.6),
        compensation=CompensationConfig(margin=0.1, max_shift_px=12.0, max_rotation_deg=3.0, max_zoom=0.05,
                                        border="reflect", knee=0.5),
        on_failure="identity",
        use_controls=True,
    )


def test_replace_keeps_every_other_field() -> None:
    cfg = _non_default()
    copy = dataclasses.replace(cfg, use_controls=False)
    assert copy.use_controls is False
    for f in dataclasses.fields(StabilizerConfig):
        if f.name != "use_controls":
            assert getattr(copy, f.name) == getattr(cfg, f.name), f.name
    assert copy.estimation is cfg.estimation and copy.filter is cfg.filter and copy.compensation is cfg.compensation
    nested = dataclasses.replace(cfg, compensation=dataclasses.replace(cfg.compensation, border="black"))
    assert nested.compensation.border == "black"
    assert dataclasses.asdict(nested.compensation) == {**dataclasses.asdict(cfg.compensation), "border": "black"}
    assert nested.estimation == cfg.estimation and nested.on_failure == "identity"


def test_replace_validates_again() -> None:
    with pytest.raises(ConfigError, match="knee"):
        dataclasses.replace(CompensationConfig(), knee=1.5)
    with pytest.raises(ConfigError, match="max_features must be at least min_matches"):
        dataclasses.replace(EstimationConfig(max_features=20), min_matches=21)


def test_configs_are_frozen_and_hashable_by_value() -> None:
    cfg = _non_default()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.use_controls = False  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.compensation.margin = 0.2  # type: ignore[misc]
    assert hash(cfg) == hash(_non_default()) and cfg == _non_default() and cfg != StabilizerConfig()


# --- JSON -------------------------------------------------------------------------------------------------------


def test_to_json_is_plain_json_with_every_field() -> None:
    cfg = _non_default()
    doc = cfg.to_json()
    text = json.dumps(doc, allow_nan=False)  # plain JSON: no objects, no NaN
    assert json.loads(text) == doc
    assert set(doc) == {f.name for f in dataclasses.fields(StabilizerConfig)}
    assert doc["estimation"] == dataclasses.asdict(cfg.estimation)
    assert doc["filter"]["jitter_xy"] == 0.01 and doc["filter"]["fallback"] is False
    assert doc["compensation"] == {"margin": 0.1, "max_shift_px": 12.0, "max_rotation_deg": 3.0, "max_zoom": 0.05,
                                   "border": "reflect", "knee": 0.5, "crop": "fit", "fit_percentile": 99.0,
                                   "project": True, "interpolation": "cubic", "zoom_window_s": 2.0}
    assert (doc["on_failure"], doc["use_controls"]) == ("identity", True)
    assert StabilizerConfig().to_json()["estimation"]["analysis_scale"] is None


def test_to_json_round_trips() -> None:
    cfg = _non_default()
    doc = json.loads(json.dumps(cfg.to_json()))
    back = StabilizerConfig(
        estimation=EstimationConfig(**doc.pop("estimation")),
        filter=FilterConfig(**doc.pop("filter")),
        compensation=CompensationConfig(**doc.pop("compensation")),
        **doc,
    )
    assert back == cfg
    assert math.isclose(back.filter.drift_angle_deg, 0.3)
