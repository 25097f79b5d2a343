"""Identify a whole vehicle model from a flight: the checks on the flight, every channel, the model.

:func:`identify_model` refuses a flight identification cannot use (too short,
a log that covers too little of it, no command used enough), identifies each
channel (:func:`~stabcli.intention.identify.channel.identify_channel`; x and
y in the level axes when no command drives the angle) and assembles a
:class:`~stabcli.intention.vehicle.VehicleModel` whose ``extra`` holds the
fit report; :func:`check_loadable` makes sure ``--model`` will read it back.
"""

from __future__ import annotations

from stabcli.errors import InputError, ModelError
from stabcli.intention.identify.channel import IMPROVEMENT, ChannelFit, identify_channel
from stabcli.intention.identify.excitation import MIN_LEVELS, check_excitation, excitation, is_excited
from stabcli.intention.identify.problem import Array, level_axes, log_samples
from stabcli.intention.identify.report import fit_report, validation_json
from stabcli.intention.model_choice import model_kind
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel
from stabcli.io.models import model_from_json
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS, MotionTrack

#: Minimum flight length accepted, seconds.
MIN_SECONDS = 8.0


def load_fitting_libraries() -> None:
    """Import the scipy modules the fits use (about 0.7 s), ahead of the first fit.

    They are imported on first use otherwise (a process that only reads
    identification results need not pay for them); a process that will fit
    and has time to spare before (``--model auto``'s child, while the
    analysis pass runs) calls this first.
    """
    import scipy.optimize  # noqa: F401
    import scipy.signal  # noqa: F401


def identify_model(log: MotionTrack, source: str = "flight",
                   mapping: dict[str, tuple[str, ...]] | None = None,
                   min_levels: int = MIN_LEVELS) -> tuple[VehicleModel, list[ChannelFit]]:
    """Identify every channel and assemble a :class:`VehicleModel`.

    ``mapping``: channel -> commands to fit exactly (each must have enough
    excitation; none: the channel is not fitted), e.g. from ``--map x=roll+yaw``;
    the other channels' commands are found from every command/channel pair
    (:func:`~stabcli.intention.identify.channel.identify_channel`). The
    model's ``extra`` holds the fit report (held-out errors), the mapping found
    and the kind of vehicle it looks like
    (:func:`stabcli.intention.model_choice.model_kind`). ``min_levels``: the
    distinct amplitudes a command needs to be fitted
    (:data:`~stabcli.intention.identify.excitation.MIN_LEVELS`).
    """
    duration = float(log.time_s[-1] - log.time_s[0]) if len(log.time_s) else 0.0
    if duration < MIN_SECONDS or len(log.time_s) < 60:
        raise InputError(f"{source}: video too short for identification ({duration:.1f} s, {len(log.time_s)} frames; "
                         f"needs at least {MIN_SECONDS:.0f} s)")
    log_t = log_samples(log)[0]
    covered = (log.time_s >= log_t[0]) & (log.time_s <= log_t[-1] + 0.5)
    if covered.mean() < 0.8:
        raise InputError(f"{source}: the control log covers only {100 * covered.mean():.0f} % of the video "
                         f"(log {log_t[0]:.2f}-{log_t[-1]:.2f} s, video "
                         f"0-{duration:.2f} s): durations do not match (check --controls-offset)")
    if log.valid.mean() < 0.7:
        raise InputError(f"{source}: motion could be measured on only {100 * log.valid.mean():.0f} % of the frames")
    if mapping is not None:
        for channel, cmds in mapping.items():
            if channel not in COMMANDED_CHANNELS or any(c not in COMMAND_NAMES for c in cmds):
                raise InputError(f"{source}: mapping {channel} <- {'+'.join(cmds)}: unknown channel or command")
            check_excitation(log, channel, cmds, source, min_levels)
    if not any(is_excited(log, c, min_levels) for c in COMMAND_NAMES):
        shown = ", ".join(f"{c} {100 * excitation(log, c)[0]:.0f} %" for c in COMMAND_NAMES)
        raise InputError(f"{source}: too little excitation: no command is used enough to identify anything (above 0.1 "
                         f"in: {shown}); identification needs holds of at least 0.5 s at several amplitudes of both "
                         f"signs (stabcli synth --commands rich shows such a flight)")
    fits: list[ChannelFit] = []
    grids: dict[str, Array] = {}
    levelled = False
    for channel in COMMANDED_CHANNELS:
        if channel in ("x", "y") and not levelled and not any(cf.inputs for cf in fits if cf.channel == "angle"):
            log, levelled = level_axes(log), True
        if mapping is None or channel not in mapping:
            fits.append(identify_channel(log, channel, response_grids=grids, min_levels=min_levels))
        elif mapping[channel]:
            fits.append(identify_channel(log, channel, commands=mapping[channel], search=False,
                                         response_grids=grids, min_levels=min_levels))
    channels = {}
    for cf in fits:
        if cf.inputs:
            inputs = tuple(InputModel(f.command, f.static, Fopdt(f.kp, f.tp_s, f.td_s), validation_json(cf, f))
                           for f in cf.inputs)
            channels[cf.channel] = ChannelModel(cf.channel, inputs)
    if not channels:
        rejected = "; ".join(f"{cf.channel}: {cf.rejected}" for cf in fits if cf.rejected)
        why = (f"no credible fit ({rejected})" if rejected else
               f"no command lowers any channel's held-out error by {100 * IMPROVEMENT:.0f} %")
        raise InputError(f"{source}: the commands explain none of the measured motion ({why}): is this the "
                         f"flight's log? Check --controls-offset (or use --controls-offset auto) and --map, or fly "
                         f"with more varied commands")
    found = {ch: tuple(i.command for i in cm.inputs) for ch, cm in channels.items()}
    kind = model_kind(found)
    extra = {"identification": fit_report(fits), "mapping": {ch: list(c) for ch, c in found.items()}, "kind": kind}
    model = VehicleModel(channels=channels, description=f"identified by stabcli identify from {source}",
                         identified_fps=log.fps, identified_width=log.width, identified_height=log.height,
                         extra=extra)
    check_loadable(model, source)
    return model, fits


def check_loadable(model: VehicleModel, source: str) -> None:
    """What identify writes, stabilize must read: a degenerate fit (a gain or weight beyond the
    loader's limits) is an :class:`InputError` here rather than a saved model ``--model`` refuses."""
    try:
        model_from_json(model.to_json(), source)
    except ModelError as exc:
        raise InputError(f"{source}: the identified model is degenerate and was not written ({exc}); "
                         f"fly the identification with more varied commands") from None
