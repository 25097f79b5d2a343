"""Noise levels measured on each video: the jitter (``--noise auto``) and the command model's (``--model-noise auto``).

The Kalman filter's measurement noise R is the jitter it should remove. A
fixed level fits one kind of footage only (the shipped 0.004 of the frame
width is exactly the shake of stabcli's own ``synth``): on shakier footage
the filter then passes jitter, on calmer footage it lags for nothing. With
a first pass over the video (the fitted crop's, or ``--model auto``'s
analysis pass) the level is measured on the video's own path instead:

* per channel, the measured camera path minus its zero-phase Gaussian
  smoothing over :data:`HIGH_PASS_S` (the part above about 1.5 Hz: pilot
  intention is slower, drone and hand shake faster; a constant-velocity pan
  passes through the smoothing unchanged, so it leaves no residual);
* its robust RMS (:func:`robust_rms`: the MAD-based sigma clips outliers such
  as cuts, then the RMS of the clipped residual, so narrow vibration peaks
  and broadband shake are both measured right);
* within :data:`FLOOR` .. :data:`CEILING` times the configured level, so a
  still tripod or a failed measurement cannot switch the filter off or freeze it.

The levels are in the filter's own units (frame widths, degrees, log scale)
and are fps-free like the settings they replace (a band-limited shake has the
same sample RMS at 10, 30 or 60 fps; :func:`~stabcli.intention.state_space.measurement_noise`
turns it into a density). Only the filter's noise comes from the whole video;
the filter that uses it stays causal.

``--model-noise auto`` (:func:`choose_model_noise`, the default with commands and a
first pass) sets how far the commanded filter trusts the vehicle model on this
flight: its model noise and its jitter are chosen by the likelihood of its own
innovations over the first pass (innovation-based maximum likelihood), only ever
toward more trust than the configured levels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from stabcli.config import FilterConfig
from stabcli.intention.kalman import IntentionEstimator
from stabcli.intention.replay import likelihoods
from stabcli.types import COMMANDED_CHANNELS, POSE_COLUMN, BoolArray, FloatArray, MotionTrack

#: Standard deviation (s) of the Gaussian whose smoothing is taken as the slow (intended) path.
HIGH_PASS_S = 0.15
#: Bounds of a measured level, relative to the configured one.
FLOOR = 0.25
CEILING = 4.0
#: Fewest valid frames, and fewest seconds, to measure on.
MIN_FRAMES = 30
MIN_SECONDS = 2.0
#: Residuals beyond this many robust sigmas are clipped (cuts, failed frames).
CLIP_SIGMAS = 3.0



@dataclass(frozen=True)
class JitterEstimate:
    """The jitter measured on one video, in :class:`~stabcli.config.FilterConfig` units.

    Attributes
    ----------
    xy : float
        Translational jitter (RMS of x and y), frame widths.
    angle_deg : float
        Roll jitter, degrees.
    log_scale : float
        Scale jitter, log units.
    frames : int
        Valid frames it was measured on.
    """

    xy: float
    angle_deg: float
    log_scale: float
    frames: int

    def to_json(self) -> dict[str, Any]:
        return {"jitter_xy": self.xy, "jitter_angle_deg": self.angle_deg, "jitter_log_scale": self.log_scale,
                "frames": self.frames}


def gaussian_smooth(values: FloatArray, sigma_frames: float) -> FloatArray:
    """Zero-phase Gaussian smoothing; the ends are extended by odd reflection (a ramp stays a ramp)."""
    x = np.asarray(values, dtype=np.float64)
    radius = min(int(math.ceil(4.0 * sigma_frames)), len(x) - 1)
    if radius < 1:
        return x.copy()
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    padded = np.pad(x, radius, mode="reflect", reflect_type="odd")
    return np.asarray(np.convolve(padded, k / k.sum(), mode="valid"), dtype=np.float64)


def robust_rms(residual: FloatArray) -> float:
    """RMS of ``residual`` clipped at :data:`CLIP_SIGMAS` MAD-based sigmas (0 for no data)."""
    r = np.asarray(residual, dtype=np.float64)
    if len(r) == 0:
        return 0.0
    centred = r - float(np.median(r))
    sigma = 1.4826 * float(np.median(np.abs(centred)))
    if sigma <= 0.0:
        return float(np.sqrt(np.mean(centred**2)))
    clipped = np.clip(centred, -CLIP_SIGMAS * sigma, CLIP_SIGMAS * sigma)
    return float(np.sqrt(np.mean(clipped**2)))


def channel_path(track: MotionTrack, channel: str) -> FloatArray:
    """The measured path of ``channel`` in filter units (frame widths, degrees, log scale)."""
    p = np.asarray(track.poses[:, POSE_COLUMN[channel]], dtype=np.float64)
    if channel in ("x", "y"):
        return p / float(track.width)
    if channel == "angle":
        return np.degrees(p)
    return p


def estimate_jitter(track: MotionTrack, high_pass_s: float = HIGH_PASS_S) -> JitterEstimate | None:
    """The jitter of ``track``'s measured path (None: too few valid frames or seconds to tell)."""
    valid = np.asarray(track.valid, dtype=bool)
    if len(track.time_s) < 2 or int(valid.sum()) < MIN_FRAMES:
        return None
    if float(track.time_s[-1] - track.time_s[0]) < MIN_SECONDS:
        return None
    sigma = high_pass_s * track.fps
    levels = {}
    for channel in ("x", "y", "angle", "scale"):
        p = channel_path(track, channel)
        levels[channel] = robust_rms((p - gaussian_smooth(p, sigma))[valid])
    return JitterEstimate(xy=math.sqrt(0.5 * (levels["x"] ** 2 + levels["y"] ** 2)), angle_deg=levels["angle"],
                          log_scale=levels["scale"], frames=int(valid.sum()))


def path_shake(x_px: FloatArray, y_px: FloatArray, angle_deg: FloatArray, fps: float,
               valid: BoolArray | None = None, high_pass_s: float = HIGH_PASS_S) -> tuple[float, float]:
    """The shake of a camera path: the robust RMS of its high-pass residual (the path minus its
    ``high_pass_s`` Gaussian smoothing, as :func:`estimate_jitter` measures it), as (pixels, the
    shift's length; degrees). ``valid`` leaves out frames whose motion was not measured."""
    n = len(x_px)
    if n < 3 or fps <= 0:
        return 0.0, 0.0
    keep = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    sigma = high_pass_s * fps

    def residual(p: FloatArray) -> FloatArray:
        q = np.asarray(p, dtype=np.float64)
        return np.asarray((q - gaussian_smooth(q, sigma))[keep], dtype=np.float64)

    xy = math.hypot(robust_rms(residual(x_px)), robust_rms(residual(y_px)))
    return xy, robust_rms(residual(angle_deg))


def _bounded(measured: float, configured: float) -> float:
    return min(max(measured, FLOOR * configured), CEILING * configured)


def adapted_filter(config: FilterConfig, estimate: JitterEstimate) -> FilterConfig:
    """``config`` with its jitter levels replaced by the measured ones (within FLOOR..CEILING of them)."""
    return replace(config,
                   jitter_xy=_bounded(estimate.xy, config.jitter_xy),
                   jitter_angle_deg=_bounded(estimate.angle_deg, config.jitter_angle_deg),
                   jitter_log_scale=_bounded(estimate.log_scale, config.jitter_log_scale))


def noise_report(config: FilterConfig, used: FilterConfig, estimate: JitterEstimate | None,
                 how: str) -> dict[str, Any]:
    """The summary's ``noise``: the mode, the levels the filter used, what was measured and how."""
    return {
        "mode": config.noise,
        # Unrounded: with these levels (--noise fixed) a one-pass filter reproduces the run exactly.
        "used": {"jitter_xy": used.jitter_xy, "jitter_angle_deg": used.jitter_angle_deg,
                 "jitter_log_scale": used.jitter_log_scale},
        "measured": None if estimate is None else estimate.to_json(),
        "how": how,
    }


def choose_noise(config: FilterConfig, track: MotionTrack | None) -> tuple[FilterConfig, dict[str, Any]]:
    """The filter settings for a video (``config.noise``: ``auto`` measures them on ``track``,
    the first pass's measured path; ``fixed`` or no first pass: the configured levels), and the report."""
    if config.noise == "fixed":
        return config, noise_report(config, config, None, "the configured levels (--noise fixed)")
    if track is None:
        return config, noise_report(config, config, None,
                                    "the configured levels (one pass: no first pass to measure on)")
    estimate = estimate_jitter(track)
    if estimate is None:
        return config, noise_report(config, config, None,
                                    f"the configured levels (fewer than {MIN_FRAMES} valid frames or "
                                    f"{MIN_SECONDS:.0f} s to measure on)")
    used = adapted_filter(config, estimate)
    return used, noise_report(config, used, estimate,
                              f"measured on this video: high-pass ({HIGH_PASS_S:.2f} s Gaussian) residual of the "
                              f"measured path, robust RMS, within {FLOOR}x-{CEILING:.0f}x the configured levels")


#: The factors of the configured model noise ``--model-noise auto`` chooses from (per commanded
#: channel). None above 1: a larger likelihood under more model noise is as often shake the
#: configured jitter level understates (non-white shake, or a low frame rate, where the per-frame
#: jitter exceeds its 30 fps density) as model error, and more model noise would then pass more of
#: it (docs/decisions.md: MODEL_NOISE_FACTORS); a model that does not fit is the fallback's to drop. Below about 0.1 the likelihood is flat (the drift
#: state and the jitter then set the filter), so the grid stops there.
MODEL_NOISE_FACTORS = (0.1, 0.25, 0.5, 1.0)
#: The factors of the jitter (standard deviation) the commanded filter's measurement noise is chosen
#: from, with the model noise.
MODEL_JITTER_FACTORS = (1.0, 1.5, 2.0, 3.0)
#: Log-likelihood differences below this many nats are not evidence: the larger factor (the less
#: trusting filter, the configured one at most) wins such a tie.
LIKELIHOOD_TIE_NATS = 1.0


def choose_model_noise(intention: IntentionEstimator,
                       mode: str) -> tuple[dict[str, float], dict[str, float], dict[str, Any]]:
    """Per commanded channel, the factors of its configured model noise and of its measurement
    noise (jitter) that ``--model-noise auto`` uses in the commanded filter, and the summary's report.

    ``intention`` has run over the first pass with ``record=True`` and the
    configured levels. Per channel, its commanded filter is replayed on the same
    measurements and inputs with each pair of :data:`MODEL_NOISE_FACTORS` and
    :data:`MODEL_JITTER_FACTORS`; the pair whose innovations are likeliest
    (Student-t, as the fallback's evidence) is used; within
    :data:`LIKELIHOOD_TIE_NATS` of the best, the pair closest to the configured
    levels (in log factors). This is the innovation-based (maximum-likelihood)
    estimate of the model error and of the shake around the model's path on this
    flight: where the model predicts the measured path well the filter trusts it
    more (less of the shake passes). Channels with fewer than :data:`MIN_FRAMES`
    updates keep the configured levels. Only the noise comes from the whole
    video; the filter that uses it stays causal.
    """
    if mode == "fixed" or intention.trace is None:
        return {}, {}, {"mode": mode, "how": "the configured levels" + (
            " (--model-noise fixed)" if mode == "fixed" else " (one pass: no first pass to measure on)")}
    q_factors: dict[str, float] = {}
    r_factors: dict[str, float] = {}
    per_channel: dict[str, Any] = {}
    for ch in intention.filters_model:
        base_q = intention.configured_model_noise[ch]
        base_r = intention.configured_jitter[ch]
        grid = [(q, r) for q in MODEL_NOISE_FACTORS for r in MODEL_JITTER_FACTORS]
        lls, updates = likelihoods(intention, ch, [(base_q * q, base_r * r) for q, r in grid])
        scores = [(q, r, float(ll), updates) for (q, r), ll in zip(grid, lls)]
        if updates < MIN_FRAMES:
            per_channel[ch] = {"factor": 1.0, "jitter_factor": 1.0, "updates": updates,
                               "how": f"fewer than {MIN_FRAMES} updates"}
            continue
        best = max(ll for _, _, ll, _ in scores)
        q, r = min(((q, r) for q, r, ll, _ in scores if ll >= best - LIKELIHOOD_TIE_NATS),
                   key=lambda qr: abs(math.log(qr[0])) + abs(math.log(qr[1])))
        q_factors[ch], r_factors[ch] = q, r
        reference = next(ll for q0, r0, ll, _ in scores if q0 == 1.0 and r0 == 1.0)
        per_channel[ch] = {"factor": q, "jitter_factor": r, "updates": updates,
                           "log_likelihood_vs_configured": {f"{q0:g}x{r0:g}": round(ll - reference, 2)
                                                            for q0, r0, ll, _ in scores}}
    return q_factors, r_factors, {
        "mode": mode, "channels": per_channel,
        "how": f"maximum likelihood of the commanded filter's innovations on the first pass: model noise "
               f"{', '.join(f'{f:g}' for f in MODEL_NOISE_FACTORS)} x the configured, jitter "
               f"{', '.join(f'{f:g}' for f in MODEL_JITTER_FACTORS)} x (ties within {LIKELIHOOD_TIE_NATS:g} nat: "
               f"the closest to the configured)"}


#: Fewer noise probes than this on a video say too little of the estimator's noise: full corrections.
MIN_PROBES = 10
#: A causal correction up to this many times the shake's power (twice its standard deviation) is taken as
#: shake seen through the filter's own bandwidth; beyond it, the excess is the filter's lag
#: (docs/decisions.md: LAG_POWER_FACTOR).
LAG_POWER_FACTOR = 4.0


def shake_gains(track: MotionTrack, probes: FloatArray, intended: FloatArray | None = None,
                high_pass_s: float = HIGH_PASS_S) -> tuple[dict[str, float], dict[str, Any]]:
    """Per channel, how much of the correction to apply: the share of the measured shake that is
    shake, not the estimator's own noise ("do no harm").

    The correction of a frame is the high-passed measured path, which holds
    the camera's shake and the estimator's error alike; applied whole, the
    error is shown as motion the camera never made (on footage a gimbal or
    in-camera stabilisation already steadied, most of what is "corrected").
    With ``V`` the variance of the frame-to-frame increments of the measured
    path's high-pass residual (as :func:`estimate_jitter`) and ``E`` the
    estimator's noise variance per increment (half the mean square of
    ``probes``, the differences of a second RANSAC on the same matches), the
    least-squares (Wiener) share of shake is ``g = max(0, 1 - E / V)``.

    With the causal filter's ``intended`` path of the first pass (not with a
    look-ahead, which does not lag), the gain is also at most
    :data:`LAG_POWER_FACTOR` times the shake's power over the corrections'
    (``4 g var(residual) / var(M - N)``): a correction far larger than the
    shake it is meant to remove is mostly the filter's lag behind the camera's
    intended motion, which shown would move the picture more than the shake
    did (smooth footage under a pilot's manoeuvres).

    Parameters
    ----------
    track : MotionTrack
        The first pass's measured path.
    probes : array, shape (m, 4)
        The noise probes' differences (``angle_rad, log_scale, tx_px, ty_px``).

    Returns
    -------
    gains : dict
        Channel -> factor in [0, 1] on its correction (1: all of it).
    report : dict
        The summary's ``shake``: per channel the measured shake and the noise
        floor (standard deviations per frame), the gain, and how.
    """
    p = np.asarray(probes, dtype=np.float64).reshape(-1, 4)
    ok = np.asarray(track.valid, dtype=bool)
    if len(p) < MIN_PROBES or ok.sum() < MIN_FRAMES:
        return ({ch: 1.0 for ch in COMMANDED_CHANNELS},
                {"how": f"full corrections: fewer than {MIN_PROBES} noise probes or {MIN_FRAMES} measured frames"})
    dt = float(np.median(np.diff(track.time_s))) if track.n_frames > 1 else 1.0 / 30.0
    sigma = high_pass_s / dt if dt > 0 else high_pass_s * 30.0
    gains: dict[str, float] = {}
    channels: dict[str, Any] = {}
    for i, ch in enumerate(COMMANDED_CHANNELS):
        x = np.asarray(track.poses[:, i], dtype=np.float64)
        residual = x - gaussian_smooth(x, sigma)
        step_ok = ok[1:] & ok[:-1]
        inc = np.diff(residual)[step_ok]
        shake = float(np.var(inc)) if len(inc) else 0.0
        noise = float(np.mean(p[:, i] ** 2) / 2.0)
        g = max(0.0, 1.0 - noise / shake) if shake > 0 else 1.0
        entry: dict[str, Any] = {"shake_sd": _unit(ch, math.sqrt(shake)), "noise_sd": _unit(ch, math.sqrt(noise))}
        if intended is not None:
            corr = (x - np.asarray(intended[:, i], dtype=np.float64))[ok]
            power = float(np.var(corr)) if len(corr) > 1 else 0.0
            shake_power = g * float(np.var(residual[ok]))
            if power > LAG_POWER_FACTOR * shake_power > 0.0:
                g = LAG_POWER_FACTOR * shake_power / power
            entry["correction_sd"] = _unit(ch, math.sqrt(power))
        gains[ch] = g
        channels[ch] = {**entry, "gain": round(g, 4)}
    return gains, {"channels": channels, "probes": len(p),
                   "how": "per channel, the share of the measured shake that is not the estimator's own noise "
                          "(a second RANSAC on the same matches every few frames): 1 - noise / shake, at least 0"}


def _unit(channel: str, value: float) -> float:
    """A per-frame standard deviation in the summary's units: degrees for the angle, px, log scale."""
    return round(math.degrees(value), 6) if channel == "angle" else round(value, 6)
