"""What identification reports: the fit tables of the model JSON and the human-readable report.

:func:`fit_report` is the per-channel, per-input table stored in the model
JSON's ``extra`` (held-out errors, parameters with standard errors);
:func:`validation_json` the per-input ``validation`` record of the model;
:func:`format_report` the short text ``stabcli identify`` prints.
"""

from __future__ import annotations

from typing import Any

from stabcli.intention.identify.channel import IMPROVEMENT, ChannelFit, InputFit
from stabcli.intention.identify.problem import FOLDS
from stabcli.intention.model_choice import model_kind


def validation_json(cf: ChannelFit, f: InputFit) -> dict[str, Any]:
    """The per-input ``validation`` of the model JSON: held-out errors, model units."""
    return {"folds": FOLDS, "channel_rmse": round(cf.validation_rmse, 6), "no_input_rmse": round(cf.none_rmse, 6),
            "r2": round(cf.r2, 4), **f.validation}


#: How the report names each kind of vehicle :func:`~stabcli.intention.model_choice.model_kind` tells.
KIND_TEXT = {
    "default": "an angle-mode quadrotor with a forward camera (Table 1: scale <- pitch, x <- roll + yaw, "
               "y <- altitude; --model default)",
    "fpv": "an acro FPV quad with a hard-mounted camera (angle <- roll, x <- yaw, y <- pitch; --model fpv)",
    "other": "neither known kind (angle-mode forward camera, acro FPV)",
}


def fit_report(fits: list[ChannelFit]) -> dict[str, Any]:
    """Fit quality per channel and input (stored in the model JSON's ``extra``): held-out errors."""
    out: dict[str, Any] = {}
    for cf in fits:
        out[cf.channel] = {
            "validated_r2": round(cf.r2, 4), "validated_nrmse": round(cf.nrmse, 4),
            "validated_rmse": round(cf.validation_rmse, 6), "no_input_rmse": round(cf.none_rmse, 6),
            "candidates": cf.candidates, "stalled_s": round(cf.stalled_s, 2),
            "inputs": {
                f.command: {
                    "kp": f.kp, "kp_std": f.kp_std, "tp_s": f.tp_s, "tp_std": f.tp_std,
                    "td_s": f.td_s, "td_std": f.td_std, "limit": f.limit,
                    "gain_at_plus1": f.gain_at(1.0), "gain_at_minus1": f.gain_at(-1.0),
                    "static": f.static_kind, **{k: v for k, v in f.validation.items() if k != "static"},
                    "static_points": len(f.static_points[0]),
                } for f in cf.inputs
            },
        }
    return out


def _num(value: Any) -> str:
    """A held-out RMSE for the table, ``-`` where there is none."""
    return f"{value:9.5f}" if isinstance(value, float) else f"{'-':>9s}"


def format_report(fits: list[ChannelFit]) -> str:
    """A short human-readable fit report: the mapping found, the parameters, held-out errors."""
    lines = [f"held-out errors: {FOLDS}-fold over contiguous time blocks (model units per second)",
             ("channel  input     Kp (+-std)            Tp s (+-std)      Td s (+-std)      static      "
              "RMSE tanh   mlp       poly      val R2  no input")]
    for cf in fits:
        if not cf.inputs:
            lines.append(f"{cf.channel:8s} (none)    no command lowers its held-out RMSE {cf.none_rmse:.5f} by "
                         f"{100 * IMPROVEMENT:.0f} %")
        for f in cf.inputs:
            v = f.validation
            lines.append(
                f"{cf.channel:8s} {f.command:9s} {f.kp:9.4f} ({f.kp_std:8.4f})  {f.tp_s:6.3f} ({f.tp_std:6.3f})  "
                f"{f.td_s:6.3f} ({f.td_std:6.3f})  {f.static_kind:10s} {_num(v.get('rmse_tanh'))} "
                f"{_num(v.get('rmse_mlp'))} {_num(v.get('rmse_polynomial'))} {cf.r2:6.3f}  "
                f"{cf.none_rmse:9.5f}")
    stalls = [f"{cf.channel} {cf.stalled_s:.1f} s" for cf in fits if cf.stalled_s > 0]
    if stalls:
        lines.append("left out where the camera did not follow the commands (a limit, the ground): "
                     + ", ".join(stalls))
    found = {cf.channel: tuple(f.command for f in cf.inputs) for cf in fits if cf.inputs}
    given = {cf.channel for cf in fits if cf.inputs and not cf.candidates}  # fixed (--map), not searched
    lines.append("mapping found: " + (", ".join(f"{ch} <- {' + '.join(c)}" + (" (given)" if ch in given else "")
                                                for ch, c in found.items()) or "none"))
    lines.append(f"the flight looks like {KIND_TEXT[model_kind(found)]}")
    return "\n".join(lines)
