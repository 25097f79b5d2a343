"""stabcli: offline, causal, model-based video stabilization for micro aerial vehicles.

The method is Aguilar & Angulo, *Real-time model-based video stabilization for
micro aerial vehicles*: robust inter-frame similarity from a photometric
RANSAC homography, motion intention from a Kalman filter that includes the
pilot's commands through a learned vehicle model, and one-frame-lag
compensation.

Library entry points: :class:`stabcli.stabilizer.CausalStabilizer` (one frame at
a time, arrays in and out) and :func:`stabcli.jobs.stabilize_file` (files).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("stabcli")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
