"""The estimator registry says what each built-in filter can do, and it is true of the filter it makes."""

from __future__ import annotations

import numpy as np
import pytest

from estimator import registry
from sim.compose import RunOptions, Setup, make_estimator, make_plant, resolve
from sim.scenario import load_scenario
from tests.conftest import PAPER10

REWIND = ("checkpoint", "rewind")  # estimator/replay.py's Rewindable, beyond the protocol


@pytest.mark.parametrize("kind", registry.BUILT_IN_NAMES)
def test_the_declared_capabilities_are_the_filters(kind):
    setup = Setup.from_scenario(load_scenario(PAPER10))
    run = resolve(setup, RunOptions(estimator=kind))
    plant = make_plant(run, setup.formation.reference, np.zeros((10, 2)), np.random.default_rng(0))
    f = make_estimator(run, plant)
    able = registry.get(kind).capabilities("double_integrator")
    assert able.exposes_innovations == callable(getattr(f, "innovations", None)), kind
    assert able.replays_late == all(callable(getattr(f, m, None)) for m in REWIND), kind
    assert able.fuses_broadcasts == hasattr(f, "broadcast_horizon_steps"), kind
    assert registry.protocol_gaps(f) == []


def test_a_kind_without_a_double_integrator_filter_is_left_out_of_messages_not_a_crash():
    def unicycle_only(context):
        raise AssertionError("never made here")

    registry.register(registry.EstimatorKind("only_unicycle", "user", {
        "unicycle": registry.Variant(unicycle_only, registry.Capabilities())}))  # fmt: skip
    try:
        from sim.scenario.rules import _able

        assert "only_unicycle" not in _able("replays_late") and "joint" in _able("replays_late")
        assert registry.get("only_unicycle").capabilities().replays_late is False  # its first model
    finally:
        registry.unregister("only_unicycle")
