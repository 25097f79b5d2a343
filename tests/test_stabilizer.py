"""The causal stabilizer: causality, failure policies, determinism."""

from __future__ import annotations

import math
from pathlib import Path

import av
import numpy as np
import pytest

from stabcli.config import StabilizerConfig
from stabcli.geometry import Similarity
from stabcli.io.logs.csvlog import read_controls_csv
from stabcli.io.models import default_model
from stabcli.io.records import params_row
from stabcli.stabilizer import CausalStabilizer, ReplayEstimator, stabilize_arrays
from stabcli.types import FrameResult, MotionEstimate, Status


def _frames(path: Path) -> tuple[list[np.ndarray], list[int]]:
    greys, ts = [], []
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        for f in c.decode(s):
            greys.append(f.to_ndarray(format="gray"))
            ts.append(int(round(f.pts * s.time_base * 1e6)))
    return greys, ts


def _run(greys: list[np.ndarray], ts: list[int], cmds: list[np.ndarray]) -> list[list[object]]:
    h, w = greys[0].shape
    st = CausalStabilizer(StabilizerConfig(), w, h, 1 / 30, default_model())
    return [params_row(o.result) for o in stabilize_arrays(st, greys, ts, cmds)]


def test_first_k_results_do_not_depend_on_later_frames_or_commands(small_flight: Path) -> None:
    greys, ts = _frames(small_flight / "flight.mp4")
    series = read_controls_csv(small_flight / "controls.csv")
    cmds = [series.at(t).command.as_array() for t in ts]
    k = 60
    full = _run(greys, ts, cmds)
    prefix = _run(greys[:k], ts[:k], cmds[:k])
    assert prefix == full[:k]
    # Different future frames (reversed) and different future commands change nothing before k.
    rng = np.random.default_rng(0)
    other_cmds = cmds[:k] + [rng.uniform(-1, 1, 4) for _ in cmds[k:]]
    other = _run(greys[:k] + greys[k:][::-1], ts, other_cmds)
    assert other[:k] == full[:k]
    assert other[k:] != full[k:]


def test_same_input_twice_gives_identical_rows(small_flight: Path) -> None:
    greys, ts = _frames(small_flight / "flight.mp4")
    greys, ts = greys[:30], ts[:30]
    cmds = [np.zeros(4)] * 30
    assert _run(greys, ts, cmds) == _run(greys, ts, cmds)


@pytest.mark.parametrize("policy", ["predict", "identity"])
def test_failed_frames_get_status_and_policy(small_flight: Path, policy: str) -> None:
    greys, ts = _frames(small_flight / "flight.mp4")
    greys = greys[:40]
    ts = ts[:40]
    greys[20] = np.zeros_like(greys[20])  # a black frame
    greys[21] = np.full_like(greys[21], 128)  # a flat frame
    h, w = greys[0].shape
    st = CausalStabilizer(StabilizerConfig(on_failure=policy), w, h, 1 / 30, None)  # type: ignore[arg-type]
    out = [o.result for o in stabilize_arrays(st, greys, ts)]
    assert out[0].status is Status.REFERENCE
    assert out[20].status is Status.BLANK and out[21].status is Status.BLANK
    assert all(r.status is Status.OK for r in out[22:])
    if policy == "identity":
        assert out[20].accumulated == out[19].accumulated
    # The path continues smoothly after the gap: frame 22 is compared with frame 19.
    jump = abs(out[22].accumulated.tx_px - out[19].accumulated.tx_px)
    assert jump < 30
    assert all(np.isfinite(r.correction.as_array()).all() for r in out)


def test_scene_cut_restarts_the_path_and_duplicates_hold(small_flight: Path) -> None:
    greys, ts = _frames(small_flight / "flight.mp4")
    greys, ts = greys[:60], ts[:60]
    other = [np.ascontiguousarray(g[::-1, ::-1]) for g in greys]  # another "shot"
    seq = greys[:30] + other[30:]
    seq[45] = seq[44].copy()  # a repeated frame
    h, w = seq[0].shape
    st = CausalStabilizer(StabilizerConfig(), w, h, 1 / 30, None)
    out = list(stabilize_arrays(st, seq, ts))
    res = [o.result for o in out]
    assert res[30].status is Status.CUT
    assert res[30].correction.as_array() == pytest.approx(np.zeros(4), abs=1e-9)
    assert all(r.status is Status.OK for r in res[31:45])
    assert res[45].status is Status.DUPLICATE and not res[45].status.failed
    np.testing.assert_array_equal(out[45].matrix, out[44].matrix)
    assert res[46].status is Status.OK


def _replayed(jump_inliers: int, matches: int = 300) -> list[FrameResult]:
    """30 frames of small shake and one 9-degree turn at frame 10, as replayed estimates."""
    rng = np.random.default_rng(3)
    estimates = [MotionEstimate(Status.REFERENCE)]
    for k in range(1, 30):
        angle = math.radians(9.0) if k == 10 else rng.normal(0, 0.002)
        inliers = jump_inliers if k == 10 else matches - 5
        sim = Similarity(angle, 0.0, float(rng.normal(0, 2)), float(rng.normal(0, 2)))
        estimates.append(MotionEstimate(Status.OK, similarity=sim, features=matches + 20, matches=matches,
                                        inliers=inliers, cost=2.0))
    st = CausalStabilizer(StabilizerConfig(), 640, 360, 1 / 30, None, ReplayEstimator(estimates, 1.0))
    grey = np.zeros((360, 640), np.uint8)
    return [st.step(grey, round(k * 1e6 / 30)).result for k in range(30)]


def test_a_large_jump_most_points_follow_is_motion_not_a_cut() -> None:
    # Strong vibration can turn a camera by 8-9 degrees in one frame; the tracked scene follows it.
    res = _replayed(jump_inliers=290)
    assert res[10].status is Status.OK
    assert abs(res[10].correction.angle_rad) > math.radians(1.0)  # the turn is corrected (up to the 1.5° budget)
    # A jump only a few matched points follow (a cut the matcher bridged) starts a new segment.
    res = _replayed(jump_inliers=30)
    assert res[10].status is Status.CUT
    assert res[10].correction.as_array() == pytest.approx(np.zeros(4), abs=1e-9)
