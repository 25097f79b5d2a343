"""The crop fitted to each video (compensation/crop.py): bounds from the corrections it needs, a zoom that
hides every border, the causal filter unchanged."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.compensation.crop import Corrections, dynamic_zooms
from stabcli.compensation.warping import Bounds, bounded_correction, crop_zoom, fitted_bounds, needed_zoom
from stabcli.config import CompensationConfig
from stabcli.errors import ConfigError
from stabcli.geometry import IDENTITY, Similarity, apply_points, image_centre, similarity_matrix

W, H = 320, 180
BUDGET = Bounds(shift_x_px=12.8, shift_y_px=7.2, angle_rad=math.radians(1.5), log_scale=math.log1p(0.02), knee=0.6)


def test_fitted_bounds_are_the_percentile_within_the_budget() -> None:
    rng = np.random.default_rng(0)
    corr = np.column_stack([rng.normal(0, 0.002, 1000), rng.normal(0, 0.001, 1000),
                            rng.normal(0, 2.0, 1000), rng.normal(0, 50.0, 1000)])
    b = fitted_bounds(corr, BUDGET, 99.0)
    assert b.angle_rad == pytest.approx(np.percentile(np.abs(corr[:, 0]), 99))
    assert b.shift_x_px == pytest.approx(np.percentile(np.abs(corr[:, 2]), 99))
    assert b.shift_y_px == BUDGET.shift_y_px  # the budget caps it
    assert b.knee == BUDGET.knee
    assert fitted_bounds(np.zeros((0, 4)), BUDGET, 99.0) == BUDGET


def test_the_fitted_zoom_hides_every_border_of_a_known_correction_set() -> None:
    rng = np.random.default_rng(1)
    corr = np.column_stack([rng.normal(0, 0.004, 400), rng.normal(0, 0.002, 400),
                            rng.normal(0, 3.0, 400), rng.normal(0, 2.0, 400)])
    b = fitted_bounds(corr, BUDGET, 99.0)
    zoom = crop_zoom(b, W, H)
    assert 1.0 < zoom < crop_zoom(BUDGET, W, H)
    centre = image_centre(W, H)
    corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], dtype=np.float64)
    z = similarity_matrix(Similarity(0.0, -math.log(zoom), 0.0, 0.0), centre)
    for c in corr:
        bounded, _ = bounded_correction(Similarity.from_array(c), _identity_matrix(), b, centre)
        inv = np.linalg.inv(similarity_matrix(bounded, centre))
        src = apply_points(inv, apply_points(z, corners))
        assert np.all(src >= -0.5 - 1e-6) and np.all(src[:, 0] <= W - 0.5 + 1e-6) and np.all(src[:, 1] <= H - 0.5 + 1e-6)


def _identity_matrix() -> np.ndarray:
    return similarity_matrix(IDENTITY, image_centre(W, H))


def test_crop_settings_are_validated() -> None:
    with pytest.raises(ConfigError, match="unknown crop mode"):
        CompensationConfig(crop="tight")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="fit percentile"):
        CompensationConfig(fit_percentile=20.0)
    assert CompensationConfig().fitted and not CompensationConfig(crop="fixed").fitted
    assert not CompensationConfig(border="black").fitted


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_fit_keeps_the_causal_intended_path_and_crops_less(tiny_flight: Path, tmp_path: Path) -> None:
    """With ``--window clamp`` the fitted crop changes only the bounds and the zoom, never the filter
    (with the default ``project`` the filter is kept inside the fitted window: tests/test_plan.py)."""
    outs = {}
    for mode in ("fit", "fixed"):
        r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls",
                                     str(tiny_flight / "controls.csv"), "-o", str(tmp_path / mode), "-q",
                                     "--no-side-by-side", "--crop", mode, "--horizon", "follow", "--window", "clamp"])
        assert r.exit_code == 0, r.output
        outs[mode] = tmp_path / mode
    fit, fixed = (_rows(outs[m] / "flight.params.csv") for m in ("fit", "fixed"))
    cols = [c for c in fit[0] if c.startswith(("intended_", "acc_", "weight_"))]
    assert [[r[c] for c in cols] for r in fit] == [[r[c] for c in cols] for r in fixed]
    s_fit = json.loads((outs["fit"] / "flight.summary.json").read_text())
    s_fixed = json.loads((outs["fixed"] / "flight.summary.json").read_text())
    assert s_fit["crop"]["mode"] == "fitted" and s_fixed["crop"]["mode"] == "fixed"
    assert 1.0 <= s_fit["crop_factor"] < s_fixed["crop_factor"]
    assert s_fit["crop"]["cropped_fraction"] == pytest.approx(1 - 1 / s_fit["crop_factor"], abs=1e-6)


def test_a_still_camera_gets_almost_no_zoom(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "still"), "--seconds", "1", "--width", "192", "--height",
                                 "108", "--jitter", "0", "--commands", "none", "-q"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["stabilize", str(tmp_path / "still" / "flight.mp4"), "-o", str(tmp_path / "o"),
                                 "-q", "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "o" / "flight.summary.json").read_text())
    assert summary["crop_factor"] <= 1.01


def test_the_rotation_budget_of_a_level_horizon_under_a_fitted_crop() -> None:
    from stabcli.config import DEFAULT_MAX_ROTATION_DEG, LEVEL_MAX_ROTATION_DEG

    fit, fixed = CompensationConfig(), CompensationConfig(crop="fixed")
    assert fit.rotation_budget_deg() == fixed.rotation_budget_deg() == DEFAULT_MAX_ROTATION_DEG
    assert fit.rotation_budget_deg(level=True) == LEVEL_MAX_ROTATION_DEG > DEFAULT_MAX_ROTATION_DEG
    assert fixed.rotation_budget_deg(level=True) == DEFAULT_MAX_ROTATION_DEG  # sized from the first frame
    assert CompensationConfig(max_rotation_deg=1.0).rotation_budget_deg(level=True) == 1.0  # given: it holds


def test_a_level_horizon_is_held_beyond_the_default_budget_and_a_given_bound_holds(tmp_path: Path) -> None:
    """Roll shake whose corrections exceed 1.5 deg: the level horizon (chosen by auto) gets the
    fitted angle bound it needs (more than 1.5 deg, at most 5); --max-rotation given caps it."""
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "f"), "--seconds", "2", "--width", "256", "--height", "144",
                                 "--jitter", "4", "--commands", "none", "-q"])
    assert r.exit_code == 0, r.output
    out = {}
    for name, extra in (("auto", []), ("given", ["--max-rotation", "1.5"])):
        r = CliRunner().invoke(cli, ["stabilize", str(tmp_path / "f" / "flight.mp4"), "-o", str(tmp_path / name),
                                     "-q", "--no-side-by-side", *extra])
        assert r.exit_code == 0, r.output
        out[name] = json.loads((tmp_path / name / "flight.summary.json").read_text())
        assert out[name]["horizon"]["mode"] == "level"
    level, given = out["auto"]["crop"], out["given"]["crop"]
    assert 1.5 < level["bounds"]["angle_deg"] <= level["rotation_budget_deg"] == 5.0
    assert given["bounds"]["angle_deg"] <= given["rotation_budget_deg"] == 1.5
    # The corrections of the level run reach past 1.5 deg; the zoom hides them.
    corr = [abs(float(row["corr_angle_deg"])) for row in _rows(tmp_path / "auto" / "flight.params.csv")]
    assert max(corr) > 1.5
    assert level["zoom"] > given["zoom"]


def _covered(corr: np.ndarray, zoom: float, width: int, height: int) -> bool:
    """No border in the view: every corner of the output frame shrunk by ``1/zoom`` comes from inside."""
    centre = image_centre(width, height)
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], dtype=np.float64)
    view = apply_points(similarity_matrix(Similarity(0.0, -math.log(zoom), 0.0, 0.0), centre), corners)
    src = apply_points(np.linalg.inv(similarity_matrix(Similarity(*corr), centre)), view)
    return bool(np.all(src >= -0.5) and np.all(src[:, 0] <= width - 0.5) and np.all(src[:, 1] <= height - 0.5))


def test_the_zoom_each_frame_needs_is_the_smallest_that_hides_its_borders() -> None:
    from stabcli.compensation.warping import needed_zoom

    rng = np.random.default_rng(3)
    w, h = 640, 360
    corr = np.column_stack([rng.normal(0, 0.03, 300), rng.normal(0, 0.02, 300), rng.normal(0, 20, 300),
                            rng.normal(0, 12, 300)])
    zoom = needed_zoom(corr, w, h)
    for c, z in zip(corr, zoom):
        assert _covered(c, z * (1 + 1e-9), w, h)
        assert z == 1.0 or not _covered(c, z * (1 - 1e-4), w, h)
    assert needed_zoom(np.zeros((1, 4)), w, h)[0] == 1.0
    assert np.isinf(needed_zoom(np.array([[0.0, 0.0, 2.0 * w, 0.0]]), w, h)[0])  # the centre leaves the frame
    # The corners of a box of bounds need exactly the box's zoom (crop_zoom checks those extremes).
    b = Bounds(15.0, 10.0, math.radians(2.0), math.log1p(0.02), 0.6)
    box = np.array([(a, s, x, y) for a in np.linspace(-b.angle_rad, b.angle_rad, 9) for s in (-b.log_scale, b.log_scale)
                    for x in (-15.0, 15.0) for y in (-10.0, 10.0)])
    assert needed_zoom(box, w, h).max() == pytest.approx(crop_zoom(b, w, h), rel=1e-6)


def test_the_fitted_zoom_is_what_the_frames_need_not_the_box_of_the_bounds(tiny_flight: Path, tmp_path: Path) -> None:
    """The fitted crop's zoom is the largest any frame's correction needs: no frame shows a
    border, and it is not larger than the zoom of the box of the bounds."""
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls",
                                 str(tiny_flight / "controls.csv"), "-o", str(tmp_path), "-q", "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "flight.summary.json").read_text())
    zoom, b = summary["crop"]["zoom"], summary["crop"]["bounds"]
    w, h = summary["video"]["output_width"], summary["video"]["output_height"]
    box = crop_zoom(Bounds(b["x_px"], b["y_px"], math.radians(b["angle_deg"]), math.log(b["scale"]), 0.6), w, h)
    assert 1.0 <= zoom < box  # the four bounds' extremes do not meet in one frame
    rows = _rows(tmp_path / "flight.params.csv")
    corr = np.array([[math.radians(float(x["corr_angle_deg"])), math.log(float(x["corr_scale"])),
                      float(x["corr_x_px"]), float(x["corr_y_px"])] for x in rows])
    assert all(_covered(c, zoom * (1 + 1e-4), w, h) for c in corr)


def test_a_degenerate_correction_leaves_the_zoom_to_the_box_of_the_bounds(monkeypatch: pytest.MonkeyPatch) -> None:
    from stabcli.compensation import crop as analysis
    from stabcli.config import StabilizerConfig

    rng = np.random.default_rng(5)
    poses = np.column_stack([rng.normal(0, 0.01, 60), rng.normal(0, 0.005, 60), rng.normal(0, 5, 60),
                             rng.normal(0, 3, 60)])
    intended, valid = np.zeros_like(poses), np.ones(60, dtype=bool)
    good = analysis.corrections_of(poses, intended, valid, StabilizerConfig(), 320, 180)
    box = crop_zoom(good.bounds, 320, 180)
    assert 1.0 < good.zoom < box
    real = analysis.needed_zoom

    def one_not_finite(values: np.ndarray, width: int, height: int) -> np.ndarray:
        out = real(values, width, height)
        out[30] = np.nan
        return out

    monkeypatch.setattr(analysis, "needed_zoom", one_not_finite)
    bad = analysis.corrections_of(poses, intended, valid, StabilizerConfig(), 320, 180)
    assert bad.zoom == pytest.approx(box)


def _one_pan(n: int = 300, at: int = 150) -> Corrections:
    """Small corrections everywhere and one large stretch (a fast pan) in the middle."""
    rng = np.random.default_rng(7)
    values = np.column_stack([rng.normal(0, 0.0005, n), np.zeros(n), rng.normal(0, 1.0, n), rng.normal(0, 0.5, n)])
    values[at - 5: at + 5, 2] = 12.0
    zoom = float(np.max(needed_zoom(values, W, H)))
    return Corrections(values, np.zeros(n, dtype=bool), BUDGET, zoom)


def test_a_dynamic_zoom_hides_every_border_and_crops_one_pan_only_around_it() -> None:
    corr = _one_pan()
    time_s = np.arange(300) / 30.0
    dyn = dynamic_zooms(corr, time_s, 2.0, W, H)
    assert dyn.zooms is not None and dyn.zoom == pytest.approx(corr.zoom)
    need = needed_zoom(corr.values, W, H)
    assert np.all(dyn.zooms >= need - 1e-12)  # no frame shows a border
    for k in range(0, 300, 7):
        assert _covered(corr.values[k], float(dyn.zooms[k]), W, H)
    # Away from the pan (more than the window), each frame's zoom is what its own stretch needs.
    far = np.r_[0:100, 200:300]
    assert np.max(dyn.zooms[far]) < 1.0 + 0.5 * (corr.zoom - 1.0)
    assert np.median(dyn.zooms) < corr.zoom
    # It eases: no step between frames larger than the rise spread over the window's half-width (30 frames).
    assert np.max(np.abs(np.diff(dyn.zooms))) < (corr.zoom - 1.0) / 10
    assert dynamic_zooms(corr, time_s, 0.0, W, H) is corr  # 0: one fixed zoom


def test_the_look_ahead_gets_a_dynamic_zoom_and_the_causal_filter_one_fixed_zoom(tiny_flight: Path,
                                                                                 tmp_path: Path) -> None:
    runs = {}
    for name, extra in (("causal", []), ("ahead", ["--lookahead", "0.5", "--zoom-window", "0.5"]),
                        ("ahead_fixed", ["--lookahead", "0.5", "--zoom-window", "0"])):
        r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / name), "-q",
                                     "--no-side-by-side", *extra])
        assert r.exit_code == 0, r.output
        summary = json.loads((tmp_path / name / "flight.summary.json").read_text())
        zooms = [float(row["zoom"]) for row in _rows(tmp_path / name / "flight.params.csv")]
        runs[name] = (summary, zooms)
    for name in ("causal", "ahead_fixed"):
        summary, zooms = runs[name]
        assert "dynamic" not in summary["crop"]
        assert zooms == [pytest.approx(summary["crop_factor"], abs=1e-6)] * len(zooms)
    summary, zooms = runs["ahead"]
    dyn = summary["crop"]["dynamic"]
    assert dyn["max"] == pytest.approx(summary["crop_factor"], abs=1e-6) == pytest.approx(max(zooms), abs=1e-6)
    assert dyn["min"] == pytest.approx(min(zooms), abs=1e-6) and dyn["min"] < dyn["max"]
    assert summary["crop_factor"] <= runs["ahead_fixed"][0]["crop_factor"] + 1e-6


def test_the_final_line_says_a_dynamic_zoom_and_its_spread() -> None:
    from stabcli.jobs.summary import zoom_words

    assert zoom_words(1.05) == "zoom 1.050: 4.8 % of the width and height cropped"
    assert zoom_words(1.0) == "zoom 1.000: nothing cropped"
    dyn = {"window_s": 2.0, "min": 1.004, "median": 1.021, "max": 1.05}
    assert zoom_words(1.05, dyn) == ("dynamic zoom 1.004-1.050 (median 1.021): at most 4.8 % of the width and "
                                     "height cropped")
