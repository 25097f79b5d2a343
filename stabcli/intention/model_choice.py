"""Which vehicle model a run uses: ``--model`` (a file or a shipped name) and ``--map``'s channel routing.

:func:`resolve_model` turns what ``--model`` / ``--vehicle`` take (a
:data:`ModelSpec`) into the model and the name the summary gives it, reading
files and the shipped models through :mod:`stabcli.io.models`;
:func:`route_channels` reroutes a model's channels to the commands ``--map``
lists; :func:`model_kind` says which shipped kind a channel mapping looks
like (what ``stabcli identify`` reports). The vehicle maths is
:mod:`stabcli.intention.vehicle`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from stabcli.config import MODEL_NAMES
from stabcli.errors import ModelError
from stabcli.intention.vehicle import VEHICLE_KINDS, ChannelModel, VehicleModel
from stabcli.io.models import builtin_model, load_model
from stabcli.types import COMMANDED_CHANNELS

#: How the summary names the generic model.
DEFAULT_MODEL_SOURCE = "default (generic, not identified)"
#: How the summary names the other shipped models.
BUILTIN_MODEL_SOURCE = {"default": DEFAULT_MODEL_SOURCE, "fpv": "fpv (generic acro FPV, not identified)"}


@dataclass(frozen=True)
class ModelChoice:
    """A model (file, shipped name or None: the default) and which commands drive which channels
    (``--map angle=roll,x=yaw``): each listed channel keeps exactly the model's inputs of those
    commands (none: the channel has no command model); the other channels are the model's."""

    source: Path | str | None
    channels: dict[str, tuple[str, ...]]


#: What ``--model`` / ``--vehicle`` take: a model file, or the name of a shipped model (and with
#: ``--map`` channel items, a :class:`ModelChoice`).
ModelSpec = Path | str | ModelChoice | None


def model_file(spec: ModelSpec) -> Path | None:
    """The model file a spec reads, if any (an input the run must never write over)."""
    if isinstance(spec, ModelChoice):
        return model_file(spec.source)
    return spec if isinstance(spec, Path) else None


def resolve_model(spec: ModelSpec) -> tuple[VehicleModel, str]:
    """The model a run uses and how the summary names it.

    ``spec``: a model JSON file, a shipped model's name (:data:`~stabcli.io.models.BUILTIN_MODELS`:
    ``"default"``, ``"fpv"``), None (the generic default), or a
    :class:`ModelChoice` (one of those, with channels rerouted).
    """
    if isinstance(spec, ModelChoice):
        model, name = resolve_model(spec.source)
        return route_channels(model, spec.channels, name), name + " with " + ", ".join(
            f"{ch}={'+'.join(c) or 'none'}" for ch, c in spec.channels.items())
    if spec is None:
        spec = "default"
    if isinstance(spec, str):
        return builtin_model(spec), BUILTIN_MODEL_SOURCE.get(spec, spec)
    return load_model(spec), str(spec)


def route_channels(model: VehicleModel, channels: dict[str, tuple[str, ...]], name: str) -> VehicleModel:
    """``model`` with each channel of ``channels`` driven by exactly those commands (``--map`` channel items).

    The dynamics of a pair come from the model: a pair the model does not
    have is a :class:`ModelError` naming it (a model that has it: ``--model
    fpv``, one written by ``stabcli identify``, or a model JSON with that input).
    """
    out = dict(model.channels)
    for ch, cmds in channels.items():
        if ch not in COMMANDED_CHANNELS:
            raise ModelError(f"--map {ch}=...: unknown channel (expected one of {', '.join(COMMANDED_CHANNELS)})")
        have = {i.command: i for i in model.channels[ch].inputs} if ch in model.channels else {}
        missing = [c for c in cmds if c not in have]
        if missing:
            raise ModelError(
                f"--map {ch}={'+'.join(cmds)}: the model ({name}) has no {' or '.join(missing)} -> {ch} input "
                f"(it has: {_pairs(model)}); use a model that has it: "
                + "".join(f"--model {n} ({_pairs(m)}), " for n, m in _shipped_with(ch, cmds, name))
                + "a model written by stabcli identify, or a model JSON with that input")
        if cmds:
            out[ch] = ChannelModel(ch, tuple(have[c] for c in cmds))
        else:
            out.pop(ch, None)
    return VehicleModel(out, model.description, model.identified_fps, model.identified_width,
                        model.identified_height, model.extra)


def _pairs(model: VehicleModel) -> str:
    return ", ".join(f"{c} <- " + "+".join(i.command for i in cm.inputs) for c, cm in model.channels.items())


def _shipped_with(channel: str, commands: tuple[str, ...], current: str) -> list[tuple[str, VehicleModel]]:
    """The shipped models, other than ``current``, that have every ``commands -> channel`` input."""
    out = []
    for n in MODEL_NAMES:
        m = builtin_model(n)
        have = {i.command for i in m.channels[channel].inputs} if channel in m.channels else set()
        if set(commands) <= have and not current.startswith(n):
            out.append((n, m))
    return out


def model_kind(channels: dict[str, tuple[str, ...]]) -> str:
    """Which known kind a channel mapping looks like: ``default`` (angle mode, forward camera,
    Table 1), ``fpv`` (acro, hard-mounted camera) or ``other``.

    A mapping is of a kind when every pair it has belongs to that kind and it
    has most (at least two thirds) of the kind's pairs.
    """
    pairs = {(ch, c) for ch, cmds in channels.items() for c in cmds}
    best, share = "other", 0.0
    for name, table in VEHICLE_KINDS.items():
        kind_pairs = {(ch, c) for ch, cmds in table.items() for c in cmds}
        if pairs and pairs <= kind_pairs:
            got = len(pairs) / len(kind_pairs)
            if got >= 2 / 3 and got > share:
                best, share = name, got
    return best
