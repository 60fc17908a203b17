"""Kicker: power -> pulse width, output bit, refusal while pulsing or recharging."""

from __future__ import annotations

import pytest

from racbotd.config import KickerConfig
from racbotd.motion import Kicker, KickPulse, Refused

CFG = KickerConfig(min_pulse_s=0.002, max_pulse_s=0.010, recharge_s=2.0)


@pytest.mark.parametrize(("power", "width"), [(0.0, 0.002), (0.5, 0.006), (1.0, 0.010)])
def test_power_maps_linearly_to_pulse_width(power, width):
    pulse = Kicker(CFG).request(power, 3.0)
    assert pulse == KickPulse(3.0, pytest.approx(3.0 + width))


def test_output_is_high_only_during_the_pulse():
    k = Kicker(CFG)
    assert not k.output(0.0)
    k.request(1.0, 1.0)
    assert [k.output(t) for t in (0.999, 1.0, 1.005, 1.0099, 1.010, 1.5)] == [
        False,
        True,
        True,
        True,
        False,
        False,
    ]


def test_kick_during_pulse_or_recharge_is_refused_then_accepted_when_ready():
    k = Kicker(CFG)
    first = k.request(0.5, 1.0)
    assert isinstance(first, KickPulse)
    during = k.request(1.0, 1.003)
    assert isinstance(during, Refused) and during.code == "kicker_recharging"
    assert "pulse is running" in during.reason
    recharging = k.request(1.0, 2.5)
    assert isinstance(recharging, Refused) and recharging.code == "kicker_recharging"
    assert "recharging" in recharging.reason and "0.506" in recharging.reason
    assert k.output(2.5) is False  # a refused kick does not pulse
    ready = first.end_s + CFG.recharge_s
    assert k.ready_at_s() == pytest.approx(ready)
    assert isinstance(k.request(1.0, ready), KickPulse)


def test_cancel_drops_the_output_but_keeps_the_lock_out():
    k = Kicker(CFG)
    k.request(1.0, 0.0)
    k.cancel()
    assert not k.output(0.001)
    assert isinstance(k.request(1.0, 0.5), Refused)


def test_config_rejects_min_above_max():
    with pytest.raises(ValueError, match="min_pulse_s"):
        KickerConfig(min_pulse_s=0.02, max_pulse_s=0.01)
