"""stabcli: offline, causal, model-based video stabilization for micro aerial vehicles.

The method is Aguilar & Angulo, *Real-time model-based video stabilization for
micro aerial vehicles*: robust inter-frame similarity from a photometric
RANSAC homography, motion intention from a Kalman filter that includes the
pilot's commands through a learned vehicle model, and one-frame-lag
compensation.

Library entry points: :class:`stabcli.stabilizer.CausalStabilizer` (one frame at
a time, arrays in and out) and :func:`stabcli.jobs.run.stabilize_file` (files).
"""

#: The package version (``pyproject.toml`` reads it from here; a constant, so
#: start-up does not pay for ``importlib.metadata``).
__version__ = "0.1.0"

__all__ = ["__version__"]
