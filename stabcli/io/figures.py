"""PNG figures (matplotlib, optional: ``pip install 'stabcli[plot]'``).

Drawn from arrays and from duck-typed results (the fits of ``identify``, the
per-method results of ``compare``), so this module needs nothing from the
layers that produce them; every figure is saved whole or not at all
(:func:`save_figure`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from stabcli.errors import ConfigError, OutputError
from stabcli.io.files import describe_os_error, make_folder, refuse_special, temporary_path
from stabcli.types import COMMANDED_CHANNELS, FloatArray


def pyplot() -> Any:
    """matplotlib's pyplot with the file-only Agg backend, or a ConfigError saying how to install it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError("plots need matplotlib: pip install 'stabcli[plot]' (or pip install matplotlib)") from None
    return plt


def identification_plot_paths(folder: Path) -> list[Path]:
    """Every file :func:`plot_identification` may write into ``folder``."""
    return [folder / f"{kind}_{ch}.png" for ch in COMMANDED_CHANNELS for kind in ("static", "dynamic")]


def plot_identification(fits: list[Any], folder: Path) -> list[Path]:
    """Fig. 4-like static models and Fig. 6-like measured vs model velocity, one PNG each per channel."""
    plt = pyplot()
    make_folder(folder)
    written = []
    for cf in fits:
        if not cf.inputs:
            continue
        fig, axes = plt.subplots(1, len(cf.inputs), figsize=(5 * len(cf.inputs), 4), squeeze=False)
        for ax, f in zip(axes[0], cf.inputs):
            q, v = f.static_points
            ax.plot(q, v, "o", color="tab:green", label="steady-state data")
            grid = np.linspace(-1, 1, 201)
            held = f.validation
            forms = [("tanh", "saturation L tanh(q/L)", f.kp * f.limit * np.tanh(grid / f.limit), "tab:purple"),
                     ("mlp", "monotone network", None if f.network is None else f.kp * f.network(grid), "tab:blue"),
                     ("polynomial", "polynomial (eq. 6)",
                      None if f.polynomial is None else f.kp * f.polynomial(grid), "tab:red")]
            for kind, text, curve, colour in forms:
                if curve is None:
                    continue
                held_out = held.get(f"rmse_{kind}")
                label = f"{text}, held-out RMSE {held_out:.4f}" if isinstance(held_out, float) else text
                ax.plot(grid, curve, color=colour, lw=2.2 if kind == f.static_kind else 1.0,
                        label=label + (" (chosen)" if kind == f.static_kind else ""))
            ax.set_xlabel(f"{f.command} command (normalised, -1 to 1)")
            ax.set_ylabel(f"{cf.channel} steady-state velocity ({VELOCITY_UNITS[cf.channel]})")
            ax.set_title(f"static model: {cf.channel} <- {f.command}")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        written.append(save_figure(fig, folder / f"static_{cf.channel}.png", dpi=110))
        fig, ax = plt.subplots(figsize=(10, 3.5))
        ax.plot(cf.time_s, cf.measured_velocity, color="black", lw=1, label="measured (filtered)")
        ax.plot(cf.time_s, cf.model_velocity, color="tab:blue", lw=1, label=f"model (held-out R2 {cf.r2:.3f})")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{cf.channel} velocity ({VELOCITY_UNITS[cf.channel]})")
        ax.set_title(f"dynamic model: {cf.channel}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        written.append(save_figure(fig, folder / f"dynamic_{cf.channel}.png", dpi=110))
    return written


#: Axis labels of the pose channels, with their units (the params CSV's units).
POSE_LABELS = ("angle (deg)", "scale (factor)", "x (px)", "y (px)")
#: Units of a channel's velocity in the vehicle model (see :mod:`stabcli.intention.vehicle`).
VELOCITY_UNITS = {"angle": "rad / s", "scale": "log-scale / s", "x": "frame widths / s", "y": "frame widths / s"}
#: The two reference curves keep their own look and are drawn over every method.
_MEASURED = {"color": "black", "lw": 1.0, "ls": ":", "zorder": 5, "label": "measured"}
_TRUTH = {"color": "magenta", "lw": 2.2, "ls": "-", "alpha": 0.55, "zorder": 6, "label": "true intended"}


def _display(poses: FloatArray, i: int) -> FloatArray:
    """Column ``i`` of (n, 4) poses in display units: degrees, a scale factor, pixels."""
    col = np.asarray(poses[:, i], dtype=np.float64)
    return np.degrees(col) if i == 0 else (np.exp(col) if i == 1 else col)


def save_figure(fig: Any, path: Path, dpi: int = 100) -> Path:
    """Save a figure whole or not at all (a temporary next to ``path``, then a rename) and close it.

    Raises :class:`~stabcli.errors.OutputError` when it cannot be written (or a special file is at ``path``)."""
    import matplotlib.pyplot as plt

    tmp = temporary_path(path)
    try:
        refuse_special([path])
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({describe_os_error(exc)})") from None
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)
    return path


def plot_paths(out_dir: Path, results: list[Any], track_poses: FloatArray, time_s: FloatArray,
               truth_intended: FloatArray | None, stem: str) -> list[Path]:
    """Fig. 7/10-like plots: each parameter's measured path with every method's intended path,
    and the correction each applies (the measurement and the truth drawn on top, in styles of
    their own)."""
    plt = pyplot()
    written = []
    for kind in ("paths", "corrections"):
        fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
        for i, ax in enumerate(axes):
            for r in results:
                if r.error:
                    continue
                ax.plot(time_s, _display(r.intended if kind == "paths" else r.corrections, i), lw=0.9,
                        label=r.method)
            if kind == "paths":
                ax.plot(time_s, _display(track_poses, i), **_MEASURED)
                if truth_intended is not None:
                    ax.plot(time_s, _display(truth_intended, i), **_TRUTH)
            ax.set_ylabel(POSE_LABELS[i])
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=5)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"{stem}: {'intended paths' if kind == 'paths' else 'corrections'}")
        fig.tight_layout()
        written.append(save_figure(fig, out_dir / f"{stem}.{kind}.png"))
    return written


def plot_run(path: Path, time_s: FloatArray, measured: FloatArray, intended: FloatArray, corrections: FloatArray,
             bounds: tuple[float, float, float, float], title: str) -> Path:
    """``stabilize --plot``: per channel the measured and intended paths (Fig. 7 style), and below
    each the correction with the crop budget it must stay within.

    Parameters
    ----------
    measured, intended, corrections : array, shape (n, 4)
        Poses ``[angle_rad, log_scale, tx_px, ty_px]`` from the params CSV.
    bounds : (angle_rad, log_scale, shift_x_px, shift_y_px)
        The crop budget of each correction.
    """
    plt = pyplot()
    fig, axes = plt.subplots(4, 2, figsize=(13, 10), sharex=True)
    for i in range(4):
        ax, bx = axes[i]
        ax.plot(time_s, _display(measured, i), **{**_MEASURED, "ls": "-", "lw": 0.8})
        ax.plot(time_s, _display(intended, i), color="tab:blue", lw=1.4, label="intended")
        ax.set_ylabel(POSE_LABELS[i])
        bx.plot(time_s, _display(corrections, i), color="tab:orange", lw=1.0, label="correction")
        b = bounds[i]
        lim = (math.degrees(b), -math.degrees(b)) if i == 0 else (
            (math.exp(b), math.exp(-b)) if i == 1 else (b, -b))
        for y in lim:
            bx.axhline(y, color="grey", ls="--", lw=0.8)
        bx.set_ylabel(f"correction: {POSE_LABELS[i]}")
        for a in (ax, bx):
            a.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    axes[0][1].legend(["correction", "crop budget"], fontsize=8)
    for a in axes[-1]:
        a.set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
