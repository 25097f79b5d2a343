"""The first pass's tuning of the intention filter, for every caller that has a first pass.

Two settings are measured on a first pass over the whole video:

* ``--noise auto``: the jitter levels, from the shake of the measured path
  (:func:`~stabcli.intention.noise.choose_noise`);
* ``--model-noise auto``: per commanded channel, the model noise and the
  jitter around the model's path, by replaying what the commanded filter was
  given on that pass (:func:`~stabcli.intention.noise.choose_model_noise`).

The order is fixed: choose the jitter levels, run the pass with them
(recording), choose the model noise, and run the pass again if any factor
differs from 1. :func:`tune_filter` does the first three for the stabilizer's
plan (:mod:`stabcli.analysis.plan`) and the Kalman smoother
(:mod:`stabcli.smoothers.filters`) alike; each caller says how it runs one
pass (its own loop over frames), and reruns it when :attr:`FilterTuning.changed`.
Only the settings come from the whole video; the filter that uses them stays causal.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from stabcli.config import FilterConfig
from stabcli.intention.kalman import IntentionEstimator
from stabcli.intention.noise import choose_model_noise, choose_noise
from stabcli.types import MotionTrack

PassResult = TypeVar("PassResult")

#: One first pass: ``(filter settings, record) -> (the estimator that ran, what the pass produced)``.
RunPass = Callable[[FilterConfig, bool], tuple[IntentionEstimator, PassResult]]


@dataclass(frozen=True)
class FilterTuning(Generic[PassResult]):
    """What the first pass chose, and the pass itself.

    Attributes
    ----------
    config : FilterConfig
        The filter settings with the chosen jitter levels.
    model_noise_factor, model_jitter_factor : mapping
        Per commanded channel, the factors on the configured model noise and on
        the commanded filter's jitter (empty: the configured levels).
    noise_report : dict
        The summary's ``noise`` (how the jitter levels were chosen).
    model_noise_report : dict or None
        The summary's ``noise.model_noise`` (None: no commanded channel, nothing chosen).
    first_pass : PassResult or None
        What the recording pass produced (None: no pass was run).
    commanded : tuple of str
        The channels the pass filtered with the vehicle model.
    """

    config: FilterConfig
    model_noise_factor: Mapping[str, float] = field(default_factory=dict)
    model_jitter_factor: Mapping[str, float] = field(default_factory=dict)
    noise_report: dict[str, Any] = field(default_factory=dict)
    model_noise_report: dict[str, Any] | None = None
    first_pass: PassResult | None = None
    commanded: tuple[str, ...] = ()

    @property
    def changed(self) -> bool:
        """Whether a factor differs from 1 (the first pass must then run again with them)."""
        return any(f != 1.0 for f in (*self.model_noise_factor.values(), *self.model_jitter_factor.values()))

    def report(self) -> dict[str, Any]:
        """The summary's ``noise`` section: the jitter levels, and the model noise when chosen."""
        if self.model_noise_report is None:
            return dict(self.noise_report)
        return {**self.noise_report, "model_noise": self.model_noise_report}


def tune_filter(config: FilterConfig, track: MotionTrack | None, uses_model: bool,
                run_pass: RunPass[PassResult]) -> FilterTuning[PassResult]:
    """The filter settings a first pass over ``track`` chooses.

    Parameters
    ----------
    config : FilterConfig
        The configured settings (``noise``, ``model_noise``: ``auto`` or ``fixed``).
    track : MotionTrack or None
        The first pass's measured path (None: there is no first pass, the
        configured levels are used and no model noise is chosen).
    uses_model : bool
        Whether the filter runs a vehicle model (else there is no model noise to choose).
    run_pass : callable
        Runs the caller's pass with the given settings, recording the commanded
        filters' inputs when asked (``--model-noise auto``).
    """
    used, noise_report = choose_noise(config, track)
    if track is None or not uses_model:
        return FilterTuning(used, noise_report=noise_report)
    record = used.model_noise == "auto"
    intention, first = run_pass(used, record)
    commanded = tuple(intention.filters_model)
    if not commanded:
        return FilterTuning(used, noise_report=noise_report, first_pass=first)
    factors, jitter_factors, report = choose_model_noise(intention, used.model_noise if record else "fixed")
    return FilterTuning(used, factors, jitter_factors, noise_report, report, first, commanded)
