"""The registry of smoothing methods: one list for ``stabilize --method``, ``compare`` and the reports.

Each factory imports its module when called, so listing the names (``--help``,
option choices) costs no scipy import. :func:`build_smoother` gives every
method the options that ``stabilize`` and ``compare`` both use.

=================  ===========================  =======================================
name               module                       what
=================  ===========================  =======================================
``none``           :mod:`.filters`              intended = measured
``kalman-control`` :mod:`.filters`              the paper: Kalman filter with the MAV model
``kalman``         :mod:`.filters`              the same without input
``butterworth``    :mod:`.filters`              reference [1]: causal 2nd-order low-pass
``moving-average`` :mod:`.filters`              centred box filter (offline)
``gaussian``       :mod:`.filters`              Gaussian filter (offline)
``l1-optimal``     :mod:`.l1`                   Grundmann et al. 2011 (offline)
``subspace``       :mod:`.subspace`             Liu et al. 2011, simplified (offline)
=================  ===========================  =======================================
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from stabcli.errors import ConfigError

if TYPE_CHECKING:
    from stabcli.config import CompensationConfig, FilterConfig
    from stabcli.intention.vehicle import VehicleModel
    from stabcli.smoothers.base import Smoother


def _none(**options: Any) -> Smoother:
    from stabcli.smoothers.filters import NoSmoothing

    return NoSmoothing(**options)


def _kalman_control(**options: Any) -> Smoother:
    from stabcli.smoothers.filters import KalmanSmoother

    return KalmanSmoother(use_model=True, **options)


def _kalman(**options: Any) -> Smoother:
    from stabcli.smoothers.filters import KalmanSmoother

    return KalmanSmoother(use_model=False, **options)


def _butterworth(**options: Any) -> Smoother:
    from stabcli.smoothers.filters import ButterworthSmoother

    return ButterworthSmoother(**options)


def _moving_average(**options: Any) -> Smoother:
    from stabcli.smoothers.filters import MovingAverageSmoother

    return MovingAverageSmoother(**options)


def _gaussian(**options: Any) -> Smoother:
    from stabcli.smoothers.filters import GaussianSmoother

    return GaussianSmoother(**options)


def _l1_optimal(**options: Any) -> Smoother:
    from stabcli.smoothers.l1 import L1OptimalSmoother

    return L1OptimalSmoother(**options)


def _subspace(**options: Any) -> Smoother:
    from stabcli.smoothers.subspace import SubspaceSmoother

    return SubspaceSmoother(**options)


#: Registered methods, in the order reports list them.
SMOOTHERS: dict[str, Callable[..., Smoother]] = {
    "none": _none,
    "kalman-control": _kalman_control,
    "kalman": _kalman,
    "butterworth": _butterworth,
    "moving-average": _moving_average,
    "gaussian": _gaussian,
    "l1-optimal": _l1_optimal,
    "subspace": _subspace,
}
METHOD_NAMES: tuple[str, ...] = tuple(SMOOTHERS)
#: ``compare`` only: ``kalman-control`` with the model identified on each video (``stabilize --model auto``).
AUTO_METHOD = "kalman-control-auto"
#: What ``compare`` runs: the registry, and ``kalman-control`` with ``--model auto`` next to it.
COMPARE_METHODS: tuple[str, ...] = (*METHOD_NAMES[:2], AUTO_METHOD, *METHOD_NAMES[2:])
#: Methods the causal stabilizer runs frame by frame while encoding (one pass);
#: every other method measures the whole motion first (two passes).
STREAMING_METHODS: tuple[str, ...] = ("kalman-control", "kalman")


def make_smoother(name: str, **options: Any) -> Smoother:
    """Build the registered smoother ``name`` with its keyword ``options``.

    Raises
    ------
    ConfigError
        Unknown name, unknown option or invalid option value.
    """
    try:
        factory = SMOOTHERS[name]
    except KeyError:
        raise ConfigError(f"unknown smoother {name!r} (choose from {', '.join(SMOOTHERS)})") from None
    try:
        return factory(**options)
    except TypeError as exc:
        raise ConfigError(f"smoother {name!r}: {exc}") from None


def build_smoother(
    name: str,
    *,
    model: VehicleModel | None = None,
    filter_config: FilterConfig | None = None,
    compensation: CompensationConfig | None = None,
) -> Smoother:
    """The method ``name`` with the settings of a run (what ``stabilize`` and ``compare`` use).

    The Kalman methods get the filter settings (and ``kalman-control`` the
    vehicle model); ``l1-optimal`` solves within ``knee`` times the crop budget,
    the part of the budget the soft limit leaves unchanged.
    """
    options: dict[str, Any] = {}
    if name == "kalman-control":
        options["model"] = model
    if name in ("kalman-control", "kalman") and filter_config is not None:
        options["config"] = filter_config
    if name == "l1-optimal" and compensation is not None:
        options.update(compensation=compensation, budget=compensation.knee)
    return make_smoother(name, **options)
