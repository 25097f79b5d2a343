"""The registry of smoothing methods: one list for ``stabilize --method``, ``compare`` and the reports.

Each method is a :class:`MethodSpec`: its name, a factory that imports its
module when called (listing the names for ``--help`` and option choices costs
no scipy import), and what the rest of stabcli needs to know of it: whether it
runs frame by frame while encoding (``streaming``), whether it reads the
pilot's commands and runs the vehicle model (``uses_commands``), and whether
its model is always the one identified on each flight (``identifies_model``).
No other module compares method names: they ask the spec.

======================  ===========================  ==========================================
name                    module                       what
======================  ===========================  ==========================================
``none``                :mod:`.filters`              intended = measured
``kalman-control``      :mod:`.filters`              the paper: Kalman filter with the MAV model
``kalman-control-auto`` :mod:`.filters`              the same with the model identified on each
                                                     flight (``compare`` only; in ``stabilize``
                                                     it is ``--model auto``)
``kalman``              :mod:`.filters`              the same without input
``butterworth``         :mod:`.filters`              reference [1]: causal 2nd-order low-pass
``moving-average``      :mod:`.filters`              centred box filter (offline)
``gaussian``            :mod:`.filters`              Gaussian filter (offline)
``l1-optimal``          :mod:`.l1`                   Grundmann et al. 2011 (offline)
``subspace``            :mod:`.subspace`             Liu et al. 2011, simplified (offline)
======================  ===========================  ==========================================
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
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


def _no_options(model: VehicleModel | None, filter_config: FilterConfig | None,
                compensation: CompensationConfig | None) -> dict[str, Any]:
    return {}


def _model_filter_options(model: VehicleModel | None, filter_config: FilterConfig | None,
                          compensation: CompensationConfig | None) -> dict[str, Any]:
    return {"model": model, **({"config": filter_config} if filter_config is not None else {})}


def _filter_options(model: VehicleModel | None, filter_config: FilterConfig | None,
                    compensation: CompensationConfig | None) -> dict[str, Any]:
    return {"config": filter_config} if filter_config is not None else {}


def _crop_options(model: VehicleModel | None, filter_config: FilterConfig | None,
                  compensation: CompensationConfig | None) -> dict[str, Any]:
    # Solved within the part of the budget the soft limit leaves unchanged.
    return {} if compensation is None else {"compensation": compensation, "budget": compensation.knee}


OptionsFrom = Callable[["VehicleModel | None", "FilterConfig | None", "CompensationConfig | None"], dict[str, Any]]


@dataclass(frozen=True)
class MethodSpec:
    """One smoothing method and what the pipeline needs to know of it.

    Attributes
    ----------
    name : str
        The registry name (``--method``, ``compare --methods``, reports).
    factory : callable
        Builds the method's :class:`~stabcli.smoothers.base.Smoother` from keyword options.
    streaming : bool
        The causal stabilizer runs it frame by frame while encoding (one pass
        with a fixed crop); every other method reads the whole motion first.
    uses_commands : bool
        It runs the vehicle model on the pilot's commands (``--model`` applies;
        ``--model auto`` identifies the model on the flight).
    identifies_model : bool
        Its model is always the one identified on each flight (``compare``'s
        ``kalman-control-auto``).
    stabilize : bool
        Offered by ``stabilize --method`` (the auto variant is ``--model auto`` there).
    options_from : callable
        The options of a run that this method takes: ``(model, filter_config, compensation) -> dict``.
    runs_as : str or None
        The registry name of the method it builds (the auto variant builds ``kalman-control``).
    """

    name: str
    factory: Callable[..., Smoother]
    streaming: bool = False
    uses_commands: bool = False
    identifies_model: bool = False
    stabilize: bool = True
    options_from: OptionsFrom = _no_options
    runs_as: str | None = None

    @property
    def base(self) -> MethodSpec:
        """The spec of the method this one builds (itself, but for the auto variant)."""
        return self if self.runs_as is None else method(self.runs_as)

    def build(self, *, model: VehicleModel | None = None, filter_config: FilterConfig | None = None,
              compensation: CompensationConfig | None = None) -> Smoother:
        """The method with the settings of a run (what ``stabilize`` and ``compare`` use)."""
        return make_smoother(self.base.name, **self.base.options_from(model, filter_config, compensation))


#: Registered methods, in the order reports list them.
METHODS: tuple[MethodSpec, ...] = (
    MethodSpec("none", _none),
    MethodSpec("kalman-control", _kalman_control, streaming=True, uses_commands=True,
               options_from=_model_filter_options),
    MethodSpec("kalman-control-auto", _kalman_control, streaming=True, uses_commands=True, identifies_model=True,
               stabilize=False, options_from=_model_filter_options, runs_as="kalman-control"),
    MethodSpec("kalman", _kalman, streaming=True, options_from=_filter_options),
    MethodSpec("butterworth", _butterworth),
    MethodSpec("moving-average", _moving_average),
    MethodSpec("gaussian", _gaussian),
    MethodSpec("l1-optimal", _l1_optimal, options_from=_crop_options),
    MethodSpec("subspace", _subspace),
)
_BY_NAME: dict[str, MethodSpec] = {m.name: m for m in METHODS}
#: The smoothers ``make_smoother`` builds (the auto variant builds ``kalman-control``).
SMOOTHERS: dict[str, Callable[..., Smoother]] = {m.name: m.factory for m in METHODS if m.runs_as is None}
#: ``stabilize --method``.
METHOD_NAMES: tuple[str, ...] = tuple(m.name for m in METHODS if m.stabilize)
#: What ``compare`` runs: every registered method.
COMPARE_METHODS: tuple[str, ...] = tuple(m.name for m in METHODS)
#: ``stabilize``'s method with commands and without (``--method`` not given).
DEFAULT_WITH_COMMANDS = "kalman-control"
DEFAULT_WITHOUT_COMMANDS = "kalman"


def method(name: str) -> MethodSpec:
    """The registered method ``name``.

    Raises
    ------
    ConfigError
        Unknown name.
    """
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ConfigError(f"unknown method {name!r} (choose from {', '.join(_BY_NAME)})") from None


def default_method(has_commands: bool) -> MethodSpec:
    """``stabilize``'s method when ``--method`` is not given: the paper's filter with commands, else without."""
    return method(DEFAULT_WITH_COMMANDS if has_commands else DEFAULT_WITHOUT_COMMANDS)


def auto_variant() -> MethodSpec:
    """``compare``'s method whose model is identified on each flight."""
    return next(m for m in METHODS if m.identifies_model)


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
        smoother = factory(**options)
    except TypeError as exc:
        raise ConfigError(f"smoother {name!r}: {exc}") from None
    smoother.name = name
    return smoother
