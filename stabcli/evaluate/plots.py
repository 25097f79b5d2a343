"""PNG figures (matplotlib, optional: ``pip install 'stabcli[plot]'``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stabcli.errors import ConfigError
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
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for cf in fits:
        fig, axes = plt.subplots(1, len(cf.inputs), figsize=(5 * len(cf.inputs), 4), squeeze=False)
        for ax, f in zip(axes[0], cf.inputs):
            q, v = f.static_points
            ax.plot(q, v, "o", color="tab:green", label="steady-state data")
            grid = np.linspace(-1, 1, 201)
            if f.polynomial is not None:
                ax.plot(grid, f.polynomial(grid), color="tab:red",
                        label=f"polynomial (RMSE {f.polynomial_rmse:.4f})")
            if f.network is not None:
                ax.plot(grid, f.kp * f.network(grid), color="tab:blue",
                        label=f"network (RMSE {f.network_rmse:.4f})")
            ax.set_xlabel(f"{f.command} command")
            ax.set_ylabel(f"{cf.channel} steady-state velocity")
            ax.set_title(f"static model: {cf.channel} <- {f.command}")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        p = folder / f"static_{cf.channel}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
        fig, ax = plt.subplots(figsize=(10, 3.5))
        ax.plot(cf.time_s, cf.measured_velocity, color="black", lw=1, label="measured (filtered)")
        ax.plot(cf.time_s, cf.model_velocity, color="tab:blue", lw=1, label=f"model (R2 {cf.r2:.3f})")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{cf.channel} velocity")
        ax.set_title(f"dynamic model: {cf.channel}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = folder / f"dynamic_{cf.channel}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


def plot_paths(out_dir: Path, results: list[Any], track_poses: FloatArray, time_s: FloatArray,
               truth_intended: FloatArray | None, stem: str) -> list[Path]:
    """Fig. 7/10-like plots: each parameter's measured path with every method's intended path,
    and the correction each applies."""
    plt = pyplot()
    names = ["angle (deg)", "scale", "x (px)", "y (px)"]

    def conv(a: FloatArray, i: int) -> FloatArray:
        return np.degrees(a[:, i]) if i == 0 else (np.exp(a[:, i]) if i == 1 else a[:, i])

    written = []
    for kind in ("paths", "corrections"):
        fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
        for i, ax in enumerate(axes):
            if kind == "paths":
                ax.plot(time_s, conv(track_poses, i), color="black", lw=1.2, label="measured")
                if truth_intended is not None:
                    ax.plot(time_s, conv(truth_intended, i), color="red", lw=1,
                            ls="--", label="true intended")
            for r in results:
                if r.error:
                    continue
                ax.plot(time_s, conv(r.intended if kind == "paths" else r.corrections, i), lw=0.9, label=r.method)
            ax.set_ylabel(names[i])
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=7, ncol=4)
        axes[-1].set_xlabel("time (s)")
        fig.suptitle(f"{stem}: {'intended paths' if kind == 'paths' else 'corrections'}")
        fig.tight_layout()
        p = out_dir / f"{stem}.{kind}.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)
    return written
