"""The card boundary: every driver the hard core is given is a CardDriver, with one set of
signatures, and the core's stage names (what a fault's ``failures`` say, where a replay
raises) are exactly the protocol's methods."""

from __future__ import annotations

import ast
import inspect
import mmap
from collections.abc import Callable
from pathlib import Path

import pytest

from racbotd.config import FpgaConfig
from racbotd.flight.replay import ReplayDriver
from racbotd.fpga import CardDriver, Hostmot4Driver, MmapRegisterWindow
from racbotd.fpga.hostmot4 import pwm_word_to_register, register_to_pwm_word
from racbotd.realtime import core
from sim.hostmot4_model import SimulatedHostmot4
from sim.lockstep import Lockstep

MEMBERS = tuple(
    name for name, value in vars(CardDriver).items() if callable(value) and name[0] != "_"
)
"""The protocol's methods, in declaration order."""
ARGUMENTS: dict[str, tuple[object, ...]] = {"write_pwm": (0, 0), "set_kicker": (False,)}
"""What to call the methods that take arguments with."""


def _on_register_model() -> Hostmot4Driver:
    return Hostmot4Driver(SimulatedHostmot4(), FpgaConfig())


def test_the_protocol_is_what_the_hard_core_calls() -> None:
    assert MEMBERS == (
        "configure",
        "latch_and_read_counts",
        "watchdog_tripped",
        "write_pwm",
        "set_kicker",
        "reload_watchdog",
        "clear_all_pwm",
        "shutdown",
    )
    tree = ast.parse(Path(core.__file__).read_text())
    called: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            target = node.func.value
            if (isinstance(target, ast.Name) and target.id == "driver") or (
                isinstance(target, ast.Attribute) and target.attr == "driver"
            ):
                called.add(node.func.attr)
    assert called == set(MEMBERS)  # nothing else of a driver is used, and all of it is


def test_every_driver_the_core_gets_is_a_card_driver(tmp_path: Path) -> None:
    card = tmp_path / "card"  # the robot's card and the simulated card's file: an mmap
    card.write_bytes(bytes(mmap.ALLOCATIONGRANULARITY))
    with MmapRegisterWindow(str(card), 0, 256) as window:
        # Static: a type checker rejects any of these lines if a signature drifts.
        real: CardDriver = Hostmot4Driver(window, FpgaConfig())
        model: CardDriver = _on_register_model()
        lockstep: CardDriver = Lockstep(seed=1).driver  # the scenarios' and --lockstep's
        replay: CardDriver = ReplayDriver()
        # Runtime (structural, names only): the same four.
        for driver in (real, model, lockstep, replay):
            assert isinstance(driver, CardDriver), type(driver).__name__

    class NoReload:
        def configure(self) -> None: ...

    assert not isinstance(NoReload(), CardDriver)


@pytest.mark.parametrize("name", MEMBERS)
@pytest.mark.parametrize("impl", [Hostmot4Driver, ReplayDriver], ids=lambda c: c.__name__)
def test_signatures_are_the_protocols(impl: type, name: str) -> None:
    def sig(cls: type) -> inspect.Signature:
        method: Callable[..., object] = getattr(cls, name)
        return inspect.signature(method, eval_str=True)

    assert sig(impl) == sig(CardDriver)


def test_stage_names_are_card_accesses_and_replay_raises_at_the_same_names() -> None:
    # HardCore labels each card access with the method it is about to call ...
    tree = ast.parse(Path(core.__file__).read_text())
    stages = {
        node.value.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign)
        and any(isinstance(t, ast.Attribute) and t.attr == "_stage" for t in node.targets)
        and isinstance(node.value, ast.Constant)
    }
    # (shutdown is the last call, outside any tick: it raises to its caller, unstaged)
    assert stages - {""} == set(MEMBERS) - {"shutdown"}
    # ... and the replay driver raises a recorded failure at the method of that name.
    for name in MEMBERS:
        driver = ReplayDriver()
        driver.load([(1, 2)], False, [(name, "RegisterAccessError: refused")])
        for other in MEMBERS:
            call, args = getattr(driver, other), ARGUMENTS.get(other, ())
            if other == name:
                with pytest.raises(Exception, match="refused"):
                    call(*args)
            else:
                call(*args)


def test_pwm_word_register_encoding() -> None:
    assert pwm_word_to_register(-1) == 0xFFFF and pwm_word_to_register(-32767) == 0x8001
    assert pwm_word_to_register(12345) == 12345
    assert register_to_pwm_word(0x8001) == -32767 and register_to_pwm_word(0x7FFF) == 32767
    for w in (-32768, -1, 0, 1, 32767):
        assert register_to_pwm_word(pwm_word_to_register(w)) == w
    with pytest.raises(ValueError):
        pwm_word_to_register(40000)
    with pytest.raises(ValueError):
        register_to_pwm_word(-1)
