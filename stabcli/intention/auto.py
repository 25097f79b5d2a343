"""``--model auto``: the vehicle model identified from the flight being stabilized.

stabcli is an offline batch tool, so it can afford an analysis pass before
the causal filter runs: the measured path and the log go to
:func:`stabcli.intention.identify.identify_model` (every command/channel pair
screened by 5-fold held-out error over contiguous time blocks), and each
channel keeps its fitted inputs only where that validation says the fit is
good: the channel's held-out RMSE at least :data:`AUTO_IMPROVEMENT` below the
error with no input (the same margin ``identify`` selects commands by), a
held-out R^2 clearly positive and every input's dynamics determined and
inside the fit's bounds (:func:`stabcli.intention.identify.channel.input_doubt`;
an unrelated log's "fit" fails these). Every other channel runs the
no-command filter. Only the model's parameters come
from the whole flight; the filter that uses them stays causal.

:func:`self_identify` returns the model and, per channel, what was used and
why (the summary's ``model.auto``, the CLI's final line).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from stabcli.errors import InputError
from stabcli.intention.identify import (
    IMPROVEMENT,
    MIN_ACTIVE_SHARE,
    ChannelFit,
    excitation,
    identify_model,
)
from stabcli.intention.vehicle import VehicleModel
from stabcli.types import COMMANDED_CHANNELS, MotionTrack

#: Distinct amplitudes a command needs to be fitted here. ``identify`` asks for three
#: (:data:`~stabcli.intention.identify.MIN_LEVELS`), so that a model meant for other flights
#: tells the static part from a gain. The model of ``--model auto`` only ever meets the commands
#: of the flight it was fitted on, so one amplitude held long enough is enough: a pilot who holds
#: yaw at 0.4 and 0.9 for half the flight gives the filter that much to use
#: (docs/decisions.md: AUTO_MIN_LEVELS).
AUTO_MIN_LEVELS = 1

#: A channel's fitted inputs are used when its held-out RMSE is below (1 - this) x the no-input RMSE.
AUTO_IMPROVEMENT = IMPROVEMENT

#: The per-channel outcomes (``model.auto.CHANNEL.status``).
USED = "used"
LITTLE_EXCITATION = "too little excitation"
UNEXPLAINED = "no command explains it"
BAD_FIT = "fit not good enough"
NOT_IDENTIFIED = "not identified"
MAPPED_NONE = "none (--map)"


@dataclass(frozen=True)
class AutoModel:
    """The outcome of ``--model auto`` on one flight.

    Attributes
    ----------
    model : VehicleModel or None
        The channels whose fit validated (None: none did; the run is the no-command filter).
    channels : dict
        Per channel (angle, scale, x, y): ``used`` (the commands that drive it,
        empty for the no-command filter), ``status`` (:data:`USED`,
        :data:`LITTLE_EXCITATION`, ...), ``reason`` (a sentence), and the
        held-out RMSE with and without the commands where they were measured.
    error : str or None
        Why identification refused the whole flight (every channel then runs without commands).
    """

    model: VehicleModel | None
    channels: dict[str, dict[str, Any]]
    error: str | None = None
    fits: list[ChannelFit] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The summary's ``model.auto``."""
        return dict(self.channels)

    def line(self) -> str:
        """One line for the CLI (:func:`auto_line`)."""
        return auto_line(self.channels)


def auto_line(channels: dict[str, dict[str, Any]]) -> str:
    """``model auto: x <- roll+yaw; angle, y: no commands (too little excitation)``: per channel
    what ``--model auto`` used, and why the others run without commands (the summary's ``model.auto``)."""
    used = [f"{ch} <- {'+'.join(r['used'])}" for ch, r in channels.items() if r.get("used")]
    others: dict[str, list[str]] = {}
    for ch, r in channels.items():
        if not r.get("used"):
            others.setdefault(str(r.get("status", "")), []).append(ch)
    parts = used + [f"{', '.join(chs)}: no commands ({status})" for status, chs in others.items()]
    return "model auto: " + "; ".join(parts)


def _rmse(x: float) -> float | None:
    return round(x, 6) if math.isfinite(x) else None


def _channel_outcome(cf: ChannelFit) -> dict[str, Any]:
    held_out, none = cf.validation_rmse, cf.none_rmse
    errors = {"held_out_rmse": _rmse(held_out), "no_input_rmse": _rmse(none)}
    cmds = [f.command for f in cf.inputs]
    if cmds:
        if math.isfinite(held_out) and held_out < (1.0 - AUTO_IMPROVEMENT) * none:
            return {"used": cmds, "status": USED, **errors, "validated_r2": round(cf.r2, 4),
                    "reason": f"held-out RMSE {held_out:.4g} against {none:.4g} with no input "
                              f"({100 * (1 - held_out / none):.0f} % lower)"}
        return {"used": [], "status": BAD_FIT, "fitted": cmds, **errors,
                "reason": f"the fit of {'+'.join(cmds)} is not clearly better than no input on held-out data "
                          f"(RMSE {held_out:.4g} against {none:.4g}; needs {100 * AUTO_IMPROVEMENT:.0f} % lower)"}
    if cf.rejected:
        return {"used": [], "status": BAD_FIT, **errors, "validated_r2": round(cf.r2, 4),
                "reason": f"the fit is no fit ({cf.rejected})"}
    tried = {c: r for c, r in cf.candidates.items() if isinstance(r, dict)}
    if not tried:
        return {"used": [], "status": LITTLE_EXCITATION, "no_input_rmse": _rmse(none),
                "reason": f"no command is used enough on this flight (above 0.1 in "
                          f"{100 * MIN_ACTIVE_SHARE:.0f} % of it)"}
    best = min(tried, key=lambda c: float(tried[c]["rmse"]))
    unused = [c for c, r in cf.candidates.items() if not isinstance(r, dict)]
    return {"used": [], "status": UNEXPLAINED, "no_input_rmse": _rmse(none),
            "best_candidate": best, "best_candidate_rmse": _rmse(float(tried[best]["rmse"])),
            "reason": f"no command lowers its held-out RMSE {none:.4g} by {100 * AUTO_IMPROVEMENT:.0f} % (best: "
                      f"{best}, {float(tried[best]['rmse']):.4g})"
                      + (f"; too little excitation: {', '.join(unused)}" if unused else "")}


def self_identify(track: MotionTrack, source: str,
                  mapping: dict[str, tuple[str, ...]] | None = None) -> AutoModel:
    """Identify the vehicle on ``track`` (a flight with its log) and keep the channels whose fit validates.

    ``mapping``: channel -> commands to fit exactly (``--map`` channel items;
    empty: that channel runs without commands). A flight identification
    refuses (too short, a log that covers too little of it, no command used
    enough) gives every channel the no-command filter, with the reason.
    """
    # A --map channel whose commands are too rarely used runs without commands (identify would
    # refuse the whole flight); the other channels are still identified.
    weak: dict[str, str] = {}
    if mapping:
        mapping = dict(mapping)
        for ch, cmds in mapping.items():
            try:
                levels = {c: excitation(track, c) for c in cmds}
            except InputError:
                break  # no log samples: identify_model says so below
            short = [f"'{c}' above 0.1 in {100 * a:.0f} % of the flight at {n} amplitude(s)"
                     for c, (a, n) in levels.items() if a < MIN_ACTIVE_SHARE or n < AUTO_MIN_LEVELS]
            if short:
                weak[ch] = f"--map {ch}={'+'.join(cmds)}: too little excitation ({'; '.join(short)})"
        mapping.update({ch: () for ch in weak})
    try:
        identified, fits = identify_model(track, source, mapping=mapping, min_levels=AUTO_MIN_LEVELS)
    except InputError as exc:
        text = str(exc).removeprefix(f"{source}: ")
        return AutoModel(None, {ch: {"used": [], "status": NOT_IDENTIFIED, "reason": text}
                                for ch in COMMANDED_CHANNELS}, error=text)
    outcome: dict[str, dict[str, Any]] = {}
    by_channel = {cf.channel: cf for cf in fits}
    for ch in COMMANDED_CHANNELS:
        if ch in weak:
            outcome[ch] = {"used": [], "status": LITTLE_EXCITATION, "reason": weak[ch]}
        elif ch in by_channel:
            outcome[ch] = _channel_outcome(by_channel[ch])
        else:
            outcome[ch] = {"used": [], "status": MAPPED_NONE, "reason": f"--map {ch}=none"}
    channels = {ch: cm for ch, cm in identified.channels.items() if outcome[ch]["status"] == USED}
    if not channels:
        return AutoModel(None, outcome, fits=fits)
    model = VehicleModel(channels=channels, description=f"identified by stabilize --model auto from {source}",
                         identified_fps=identified.identified_fps, identified_width=identified.identified_width,
                         identified_height=identified.identified_height,
                         extra={**identified.extra, "auto": outcome})
    return AutoModel(model, outcome, fits=fits)
