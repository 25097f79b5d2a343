"""``--model`` with ``--map`` channel items: a pair the model lacks names the shipped models that have it."""

from __future__ import annotations

import pytest

from stabcli.errors import ModelError
from stabcli.intention.model_choice import ModelChoice, resolve_model


def test_a_missing_pair_suggests_the_shipped_model_that_has_it() -> None:
    with pytest.raises(ModelError) as err:
        resolve_model(ModelChoice("fpv", {"scale": ("pitch",)}))
    text = str(err.value)
    assert "--model default (scale <- pitch" in text and "--model fpv" not in text
    with pytest.raises(ModelError) as err:
        resolve_model(ModelChoice("default", {"angle": ("roll",)}))
    assert "--model fpv (angle <- roll" in str(err.value) and "--model default" not in str(err.value)


def test_a_pair_no_shipped_model_has_suggests_none() -> None:
    with pytest.raises(ModelError) as err:
        resolve_model(ModelChoice("default", {"angle": ("altitude",)}))
    text = str(err.value)
    assert "--model default" not in text and "--model fpv" not in text and "stabcli identify" in text
