"""Tests of stabcli.intention.sync: log-to-video offset by cross-correlation.

Measured paths are built without rendering video: the synthetic vehicle's
intended path (:func:`stabcli.synth.simulate.intended_pose`) for pilot commands plus the
synthetic camera jitter and a pixel of Gaussian noise, on the video's clock;
the command log is put on its own clock, shifted by a known offset.
"""

from __future__ import annotations

import functools
from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pytest
from numpy.typing import NDArray

from stabcli.errors import ConfigError, ControlLogError
from stabcli.intention.sync import SyncResult, estimate_offset, offset_from_creation_time
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel
from stabcli.io.models import default_model, synthetic_vehicle
from stabcli.synth.commands import generate_commands
from stabcli.synth.config import SynthConfig
from stabcli.synth.simulate import intended_pose, jitter_pose

Array = NDArray[np.float64]
WIDTH = 640
Case = tuple[Array, Array, Array, Array]  # video times, poses, log times, commands


@functools.cache
def _case(fps: float, offset_s: float, seed: int = 1, seconds: float = 22.0, lead_s: float = 2.0) -> Case:
    """A pilot flight on an absolute clock; the video starts at ``lead_s``,
    and log time ``t`` is video time ``t + offset_s``."""
    cfg = SynthConfig(seconds=seconds + lead_s + 3.0, fps=fps, width=WIDTH, height=360, seed=seed)
    rng = np.random.default_rng(seed)
    ctimes, controls = generate_commands(cfg, rng)
    video_t = np.arange(int(seconds * fps)) / fps
    absolute_t = video_t + lead_s
    poses = intended_pose(ctimes, controls, absolute_t, WIDTH, synthetic_vehicle())
    poses = poses - poses[0] + jitter_pose(cfg, rng, absolute_t)
    poses[:, 2:] += rng.normal(0.0, 1.0, (video_t.shape[0], 2))
    log_t = ctimes - lead_s - offset_s  # video time = absolute - lead = log time + offset
    for a in (video_t, poses, log_t, controls):
        a.setflags(write=False)
    return video_t, poses, log_t, controls


def _sync(case: Case, model: VehicleModel | None = None, **kwargs: object) -> SyncResult:
    video_t, poses, log_t, controls = case
    return estimate_offset(video_t, poses, WIDTH, log_t, controls, default_model() if model is None else model,
                           **kwargs)  # type: ignore[arg-type]


def _modified(model: VehicleModel, gain: float = 1.0, tp_factor: float = 1.0, td_delta: float = 0.0,
              flip: tuple[str, ...] = ()) -> VehicleModel:
    channels = {}
    for name, ch in model.channels.items():
        inputs = []
        for inp in ch.inputs:
            d = inp.dynamics
            sign = -1.0 if inp.command in flip else 1.0
            inputs.append(InputModel(inp.command, inp.static,
                                     Fopdt(sign * gain * d.kp, d.tp_s * tp_factor, max(0.0, d.td_s + td_delta))))
        channels[name] = ChannelModel(name, tuple(inputs))
    return VehicleModel(channels)


# ------------------------------------------------------------------ accuracy


@pytest.mark.parametrize(("fps", "offset"), [(30.0, 1.37), (30.0, -1.37), (10.0, 2.6), (10.0, -0.85)])
def test_offset_within_one_frame(fps: float, offset: float) -> None:
    r = _sync(_case(fps, offset))
    assert abs(r.offset_s - offset) < 1.0 / fps
    assert r.method == "cross-correlation"
    assert r.channels == ("scale", "x", "y")
    assert 0.5 <= r.confidence <= r.correlation <= 1.0
    offsets, rho = r.curve
    assert offsets.shape == rho.shape and offsets.shape[0] == round(20.0 * fps) + 1
    assert offsets[0] == pytest.approx(-10.0) and offsets[-1] == pytest.approx(10.0)
    assert np.all(np.diff(offsets) > 0) and np.all((rho >= 0) & (rho <= 1))
    assert abs(offsets[np.argmax(rho)] - r.offset_s) <= 1.0 / fps


def test_true_model_is_sub_frame_accurate() -> None:
    for fps in (30.0, 10.0):
        r = _sync(_case(fps, 1.37), synthetic_vehicle())
        assert abs(r.offset_s - 1.37) < 0.2 / fps  # measured: under 9 ms
        assert r.correlation > 0.9


def test_log_starting_long_before_the_video() -> None:
    # The log runs 8 s before the first frame: log time 8 s is video time 0.
    r = _sync(_case(30.0, -8.0, seed=2, lead_s=8.0))
    assert abs(r.offset_s + 8.0) < 1.0 / 30.0


def test_sign_flipped_model_still_syncs() -> None:
    case = _case(30.0, 1.37)
    reference = _sync(case)
    for flip in (("roll", "pitch", "yaw", "altitude"), ("yaw",)):
        r = _sync(case, _modified(default_model(), flip=flip))
        assert abs(r.offset_s - 1.37) < 1.0 / 30.0
        assert r.offset_s == pytest.approx(reference.offset_s, abs=1e-3)
        assert r.confidence >= 0.5


@pytest.mark.parametrize("fps", [30.0, 10.0])
def test_wrong_gains_and_time_constants_still_sync(fps: float) -> None:
    # Gains are irrelevant; a time-constant error shifts the offset by a part
    # of it (about dTd + 0.6 dTp), here about 10 ms.
    case = _case(fps, -1.37)
    for model in (_modified(default_model(), gain=2.0, tp_factor=1.15, td_delta=-0.02),
                  _modified(default_model(), gain=0.5, tp_factor=0.85, td_delta=0.02)):
        r = _sync(case, model)
        assert abs(r.offset_s + 1.37) < 1.0 / fps
        assert r.confidence >= 0.5


def test_invalid_frames_are_skipped() -> None:
    video_t, poses, log_t, controls = _case(30.0, 1.37)
    bad = poses.copy()
    valid = np.ones(video_t.shape[0], dtype=bool)
    valid[100:110] = False
    valid[400] = False
    bad[~valid, 2:] = 1e6  # garbage where the estimation failed
    r = estimate_offset(video_t, bad, WIDTH, log_t, controls, default_model(), valid=valid)
    assert abs(r.offset_s - 1.37) < 1.0 / 30.0


def test_finer_resolution_grid() -> None:
    r = _sync(_case(30.0, 1.37), resolution_s=0.01)
    offsets = r.curve[0]
    assert float(np.max(np.diff(offsets))) <= 0.01 + 1e-12
    assert abs(r.offset_s - 1.37) < 1.0 / 30.0


# ------------------------------------------------------------------ refusals


def test_unrelated_motion_is_too_weak() -> None:
    video_t, _, log_t, controls = _case(30.0, 1.37)
    unrelated = _case(30.0, 1.37, seed=51)[1]  # another flight's motion
    rng = np.random.default_rng(7)
    noise = np.zeros_like(unrelated)
    noise[:, 1] = rng.normal(0.0, 0.003, video_t.shape[0])
    noise[:, 2:] = rng.normal(0.0, 3.0, (video_t.shape[0], 2))
    for poses in (unrelated, noise):
        with pytest.raises(ControlLogError, match="too weak") as info:
            estimate_offset(video_t, poses, WIDTH, log_t, controls, default_model())
        message = str(info.value)
        assert message.startswith("control log: cannot find the log-to-video offset: correlation ")
        assert "--controls-offset" in message
        r = estimate_offset(video_t, poses, WIDTH, log_t, controls, default_model(), min_confidence=0.0)
        assert r.confidence < 0.3


def test_zero_commands_raise() -> None:
    video_t, poses, log_t, controls = _case(30.0, 1.37)
    with pytest.raises(ControlLogError, match="no command activity") as info:
        estimate_offset(video_t, poses, WIDTH, log_t, np.zeros_like(controls), default_model(), source="flight.csv")
    assert str(info.value).startswith("flight.csv: cannot find the log-to-video offset")


def test_short_video_raises() -> None:
    video_t, poses, log_t, controls = _case(30.0, 1.37)
    with pytest.raises(ControlLogError, match="too short"):
        estimate_offset(video_t[:90], poses[:90], WIDTH, log_t, controls, default_model())


def test_still_video_raises() -> None:
    video_t, poses, log_t, controls = _case(30.0, 1.37)
    with pytest.raises(ControlLogError, match="no motion"):
        estimate_offset(video_t, np.zeros_like(poses), WIDTH, log_t, controls, default_model())


def test_commands_outside_every_candidate_offset_raise() -> None:
    video_t, poses, log_t, controls = _case(30.0, 1.37)
    with pytest.raises(ControlLogError, match="no command activity falls within the video"):
        estimate_offset(video_t, poses, WIDTH, log_t + 100.0, controls, default_model())


def test_window_limits_the_search() -> None:
    case = _case(30.0, 6.0)
    assert abs(_sync(case).offset_s - 6.0) < 1.0 / 30.0  # inside the default window
    assert abs(_sync(case, window_s=(5.0, 7.0)).offset_s - 6.0) < 1.0 / 30.0
    with pytest.raises(ControlLogError, match="too weak"):
        _sync(case, window_s=(-3.0, 3.0))
    r = _sync(case, window_s=(-3.0, 3.0), min_confidence=0.0)
    assert -3.0 <= r.offset_s <= 3.0
    assert r.confidence < 0.5
    assert r.curve[0][0] == pytest.approx(-3.0) and r.curve[0][-1] == pytest.approx(3.0)


def test_peak_on_the_window_edge_is_not_trusted() -> None:
    case = _case(30.0, 3.5)
    with pytest.raises(ControlLogError, match="edge of the search window"):
        _sync(case, window_s=(-3.0, 3.0))
    r = _sync(case, window_s=(-3.0, 3.0), min_confidence=0.0)
    assert r.offset_s == pytest.approx(3.0)
    assert r.confidence == 0.0


def test_bad_settings_and_shapes() -> None:
    case = _case(30.0, 1.37)
    with pytest.raises(ConfigError):
        _sync(case, window_s=(3.0, -3.0))
    with pytest.raises(ConfigError):
        _sync(case, min_confidence=1.5)
    with pytest.raises(ConfigError):
        _sync(case, resolution_s=0.0)
    video_t, poses, log_t, controls = case
    with pytest.raises(ValueError):
        estimate_offset(video_t, poses[:, :3], WIDTH, log_t, controls, default_model())
    with pytest.raises(ValueError):
        estimate_offset(video_t[::-1], poses, WIDTH, log_t, controls, default_model())


# ------------------------------------------------------------------ absolute clocks


def test_offset_from_creation_time() -> None:
    start = datetime(2024, 5, 1, 12, 0, 0, 250_000, tzinfo=UTC)
    epoch_ns = int((start - datetime(1970, 1, 1, tzinfo=UTC)).total_seconds()) * 10**9 + 250_000_000
    # The log started 2.5 s after the video: its time 0 is video time 2.5 s.
    assert offset_from_creation_time(start, epoch_ns + 2_500_000_000) == pytest.approx(2.5, abs=1e-9)
    assert offset_from_creation_time(start, epoch_ns - 1_000) == pytest.approx(-1e-6, abs=1e-12)
    naive = start.replace(tzinfo=None)  # taken as UTC, as the MP4 tag is
    assert offset_from_creation_time(naive, epoch_ns) == 0.0
    local = start.astimezone(timezone(timedelta(hours=2)))
    assert offset_from_creation_time(local, epoch_ns + 10**9) == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(TypeError):
        offset_from_creation_time("2024-05-01", epoch_ns)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        offset_from_creation_time(start, 1.5e18)  # type: ignore[arg-type]


def test_offsets_where_the_log_covers_little_of_the_video_are_never_chosen() -> None:
    from stabcli.intention.sync import MIN_OVERLAP, _overlap

    share = _overlap(np.array([-20.0, -8.0, 0.0, 5.0, 8.0]), 0.0, 10.0, 0.0, 10.0)
    np.testing.assert_allclose(share, [0.0, 0.2, 1.0, 0.5, 0.2])
    video_t, poses, log_t, controls = _case(30.0, 0.0, seconds=10.0)
    r = _sync((video_t, poses, log_t, controls), window_s=(-10.0, 10.0))
    assert _overlap(np.array([r.offset_s]), 0.0, float(video_t[-1]), float(log_t[0]), float(log_t[-1]))[0] \
        >= MIN_OVERLAP
    assert abs(r.offset_s) < 1.0 / 30.0


def test_a_log_covering_less_than_half_the_video_is_refused() -> None:
    video_t, poses, log_t, controls = _case(30.0, 0.0)
    keep = (log_t > 3.0) & (log_t < 9.0)  # 6 s of log for a 22 s video
    with pytest.raises(ControlLogError, match="covers less than 50% of the video"):
        estimate_offset(video_t, poses, WIDTH, log_t[keep], controls[keep], default_model())
