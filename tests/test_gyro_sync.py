"""Sync by the log's gyro (intention/gyro.py): offset, drift, orientation and refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from stabcli.errors import ControlLogError
from stabcli.intention.gyro import confidence_of, sync_by_gyro

FPS = 30.0
FOCAL = 500.0
H = 1e-3  # the truth's time step, s


def _rates(rng: np.random.Generator, t: np.ndarray, *, periodic: bool = False) -> np.ndarray:
    """Camera rotation rates (roll, yaw, pitch; rad/s): a 3-15 Hz shake over slow manoeuvres."""
    sos = signal.butter(2, [3, 15], btype="band", fs=1 / H, output="sos")
    shake = signal.sosfiltfilt(sos, rng.normal(0, 1, (t.shape[0], 3)), axis=0) * 2.0
    if periodic:  # the same manoeuvre every 4.6 s, flown over and over, each time a little harder or softer
        cycle = np.floor(t / 4.6).astype(int)
        gain = rng.uniform(0.6, 1.4, (cycle.max() - cycle.min() + 1, 3))[cycle - cycle.min()]
        slow = np.column_stack([np.sin(2 * math.pi * t / 4.6 + p) for p in (0.0, 1.0, 2.0)]) * gain
        return np.asarray(slow + 0.5 * shake)
    sos2 = signal.butter(2, 0.5, fs=1 / H, output="sos")
    return np.asarray(shake + signal.sosfiltfilt(sos2, rng.normal(0, 1, (t.shape[0], 3)), axis=0) * 20.0)


def flight(seed: int, *, seconds: float = 40.0, offset: float = -15.0, drift_ms_min: float = 30.0,
           uptilt_deg: float = 30.0, noise_px: float = 0.3, periodic: bool = False,
           gyro_seed: int | None = None, bend_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Frame times, frame steps, gyro times (from the log's first sample), gyro rates, and the true offset.

    The log starts 10 s before the video; its clock runs fast by ``drift_ms_min``. The gyro is in
    flight-controller axes (roll, pitch, yaw) with the camera tilted up by ``uptilt_deg``: the camera's
    roll and yaw mix into the controller's roll and yaw.
    """
    rng = np.random.default_rng(seed)
    d = drift_ms_min / 60_000.0
    tt = np.arange(-12.0, seconds + 12.0, H)
    omega = _rates(rng, tt, periodic=periodic)
    theta = np.zeros_like(omega)
    theta[1:] = np.cumsum(0.5 * (omega[1:] + omega[:-1]), axis=0) * H
    tk = np.arange(0.0, seconds, 1.0 / FPS)
    th = np.column_stack([np.interp(tk, tt, theta[:, i]) for i in range(3)])
    steps = np.zeros((tk.shape[0], 3))
    steps[1:] = np.diff(th, axis=0) * np.array([1.0, FOCAL, -FOCAL])
    steps[1:] += rng.normal(0, 1, (tk.shape[0] - 1, 3)) * np.array([noise_px / FOCAL, noise_px, noise_px])
    if gyro_seed is not None:  # another flight's gyro: an unrelated log
        omega = _rates(np.random.default_rng(gyro_seed), tt, periodic=periodic)
    up = math.radians(uptilt_deg)
    to_fc = np.array([[math.cos(up), -math.sin(up), 0.0], [0.0, 0.0, -1.0], [math.sin(up), math.cos(up), 0.0]])
    tau0 = -10.0 * (1 + d) - offset  # log time at video time -10 s
    tau = np.arange(tau0, (seconds + 10.0) * (1 + d) - offset, 1.0 / 1000.0)
    om = np.column_stack([np.interp(_video_time(tau, offset, d, seconds, bend_s), tt, omega[:, i]) for i in range(3)])
    gyro = om @ to_fc.T + rng.normal(0, 0.02, om.shape) + np.array([0.01, -0.02, 0.005])
    return tk, steps, tau - tau0, gyro, offset + tau0  # log time from its first sample: the offset grows by tau0


def _video_time(tau: np.ndarray, offset: float, d: float, seconds: float, bend_s: float) -> np.ndarray:
    """The video time a log sample shows: the drift's line, bent by ``bend_s`` at the video's middle
    (a drift that changes over the flight, as a warming crystal's does)."""
    t = (tau + offset) / (1 + d)
    return np.asarray(t + bend_s * (1.0 - ((t - seconds / 2) / (seconds / 2)) ** 2))


@pytest.mark.slow
def test_a_drift_that_changes_is_followed_piecewise_through_the_windows() -> None:
    """A clock whose offset bends 10 ms away from any straight line: the windows' offsets follow it."""
    seconds, offset, d = 120.0, -15.0, 20.0 / 60_000
    tk, steps, gt, gr, true = flight(7, seconds=seconds, offset=offset, drift_ms_min=20.0, bend_s=0.010)
    r = sync_by_gyro(tk, steps, gt, gr, window_s=(true - 10, true + 10))
    tau0 = -10.0 * (1 + d) - offset  # the log's first sample (flight() starts it 10 s before the video)
    tau = gt[(gt > 12.0) & (gt < gt[-1] - 12.0)] + tau0  # log samples within the video
    truth = _video_time(tau, offset, d, seconds, 0.010)
    piecewise = np.max(np.abs(r.video_time(tau - tau0) - truth))
    line = np.max(np.abs((tau - tau0 + r.offset_s) / (1 + r.drift) - truth))
    assert piecewise < 0.002 < line


def test_the_offset_and_drift_are_found_to_well_under_2_ms() -> None:
    tk, steps, gt, gr, true = flight(0)
    r = sync_by_gyro(tk, steps, gt, gr, window_s=(true - 30, true + 30))
    assert abs(r.offset_s - true) < 0.002
    assert abs(r.drift_ms_per_min - 30.0) < 2.0
    assert r.confidence > 0.75 and r.correlation > 0.95
    assert len(r.windows) >= 2 and all(abs(w.residual_s) < 1.0 / FPS for w in r.windows)


def test_the_orientation_and_focal_length_come_out_of_the_fit() -> None:
    tk, steps, gt, gr, true = flight(1, drift_ms_min=0.0, uptilt_deg=25.0)
    r = sync_by_gyro(tk, steps, gt, gr, window_s=(true - 10, true + 10))
    assert abs(r.focal_px - FOCAL) < 0.02 * FOCAL
    # the video's roll row mixes the controller's roll and yaw by the uptilt: atan2 gives it back
    roll_row = r.mixing[0]
    assert abs(math.degrees(math.atan2(roll_row[2], roll_row[0])) - 25.0) < 1.0
    assert abs(roll_row[1]) < 0.02


def test_an_unrelated_gyro_is_refused_naming_the_best_candidate_and_the_option() -> None:
    tk, steps, gt, gr, true = flight(2, gyro_seed=99)
    with pytest.raises(ControlLogError, match=r"explains only .* of the video.s rotation.*best candidate .*--controls-offset"):
        sync_by_gyro(tk, steps, gt, gr, window_s=(true - 30, true + 30))


def test_a_periodic_pattern_does_not_refuse_a_clear_peak() -> None:
    """The side peak one period away correlates highly, yet stands many standard errors below the peak."""
    tk, steps, gt, gr, true = flight(3, periodic=True, drift_ms_min=0.0)
    r = sync_by_gyro(tk, steps, gt, gr, window_s=(true - 10, true + 10), drift=False)
    side = max(v for o, v in zip(*r.curve) if abs(o - true) > 1.0)
    assert side > 0.7  # the old rule's confidence, peak (1 - (side/peak)^2), would be below 0.5
    assert r.correlation * (1 - (side / r.correlation) ** 2) < 0.5
    assert r.confidence >= 0.5 and abs(r.offset_s - true) < 0.002


@pytest.mark.slow
def test_windows_that_disagree_are_refused_by_name() -> None:
    """A log whose second half jumped by 0.2 s (a gap) fits no single offset and drift."""
    tk, steps, gt, gr, true = flight(4, seconds=60.0, drift_ms_min=0.0)
    half = gt > gt[-1] / 2
    gt2 = gt.copy()
    gt2[half] += 0.2
    keep = np.r_[True, np.diff(gt2) > 0]
    with pytest.raises(ControlLogError, match=r"windows disagree.* s \([+-]"):
        sync_by_gyro(tk, steps, gt2[keep], gr[keep], window_s=(true - 10, true + 10))


def test_the_confidence_is_one_half_at_three_standard_errors() -> None:
    assert confidence_of(3.0) == 0.5 and confidence_of(0.0) == 0.0 and confidence_of(-1.0) == 0.0
    assert confidence_of(9.0) == 0.75


def test_frame_steps_are_the_steps_the_path_was_accumulated_from() -> None:
    from stabcli.geometry import Similarity, accumulate, image_centre, matrix_similarity, similarity_matrix
    from stabcli.intention.gyro import frame_steps

    rng = np.random.default_rng(7)
    c = image_centre(640, 360)
    true = np.column_stack([rng.normal(0, 0.02, 50), rng.normal(0, 0.01, 50), rng.normal(0, 5, 50),
                            rng.normal(0, 5, 50)])
    mats = [np.eye(3)] + [similarity_matrix(Similarity.from_array(true[k]), c) for k in range(1, 50)]
    poses = np.array([matrix_similarity(m, c).as_array() for m in accumulate(mats)])
    valid = np.ones(50, dtype=bool)
    valid[20] = False
    steps, ok = frame_steps(poses, valid, 640, 360)
    assert np.allclose(steps[1:], true[1:, [0, 2, 3]], atol=1e-9)
    assert not ok[0] and not ok[20] and not ok[21] and ok[22]


def test_the_final_line_names_the_offset_its_source_and_confidence() -> None:
    from stabcli.jobs.summary import sync_words

    gyro = {"offset_s": -14.9971, "offset_confidence": 0.934, "offset_source": "gyro", "drift_ms_per_min": 21.84,
            "sync_windows": [{}, {}]}
    assert sync_words(gyro) == "offset -14.997 s by gyro (confidence 0.93, drift +21.8 ms/min)"
    assert sync_words({"offset_s": 2.5, "offset_confidence": 0.61}) == "offset +2.500 s by commands (confidence 0.61)"
    assert sync_words({"offset_s": 2.5, "offset_method": "given"}) == ""


@pytest.mark.slow
def test_a_log_started_after_the_video_is_synced_on_the_part_it_covers() -> None:
    """The log begins 12 s into the video (a positive offset): the windows cut what it covers."""
    tk, steps, gt, gr, true = flight(6, seconds=40.0, offset=22.0, drift_ms_min=20.0)
    late = gt > gt[0] + 22.0 * (1 + 20.0 / 60_000)  # the log starts at video time 12 s
    gt2, gr2 = gt[late] - gt[late][0], gr[late]
    true2 = true + (gt[late][0] - gt[0])
    r = sync_by_gyro(tk, steps, gt2, gr2, window_s=(true2 - 20, true2 + 20))
    assert abs(r.offset_s - true2) < 0.002 and all(w.start_s >= 11.9 for w in r.windows)


def test_two_correlations_of_one_signal_differ_by_more_standard_errors_when_they_share_it() -> None:
    from stabcli.intention.correlation import MAX_SHARED, margins

    alone = margins(0.95, 0.5, 15.0, 100.0)[0]
    shared = margins(0.95, 0.5, 15.0, 100.0, between=0.6)[0]
    assert alone < shared <= alone / (1.0 - MAX_SHARED) ** 0.5 + 1e-9
    weak = margins(0.3, 0.1, 50.0, 100.0)[0]
    assert margins(0.3, 0.1, 50.0, 100.0, between=-0.5)[0] == weak  # never less than two independent ones


def test_each_window_has_its_own_confidence() -> None:
    tk, steps, gt, gr, true = flight(0)
    r = sync_by_gyro(tk, steps, gt, gr, window_s=(true - 30, true + 30))
    assert all(0.75 < w.confidence < 1.0 for w in r.windows)
