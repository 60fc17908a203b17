"""Shared scenario runs: each (scenario, seed) is simulated once per test session."""

from __future__ import annotations

import functools

import pytest

from sim.scenarios_lib import run_scenario


@functools.cache
def _cached(name: str, seed: int):
    return run_scenario(name, seed)


@pytest.fixture(scope="session")
def scenario_run():
    """``scenario_run(name, seed) -> ScenarioResult``, memoised across the session."""
    return _cached
