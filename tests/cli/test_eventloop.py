"""The daemon prefers uvloop and falls back to asyncio with exactly one warning."""

from __future__ import annotations

import asyncio
import builtins
import logging

from racbotd.eventloop import loop_factory


def test_uvloop_is_used_when_it_imports():
    factory, name = loop_factory()
    assert name == "uvloop"
    with asyncio.Runner(loop_factory=factory) as runner:
        assert type(runner.get_loop()).__module__.startswith("uvloop")


def test_falls_back_to_asyncio_with_one_warning(monkeypatch, caplog):
    real_import = builtins.__import__

    def no_uvloop(name, *args, **kwargs):
        if name == "uvloop":
            raise ImportError("simulated: no uvloop here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_uvloop)
    with caplog.at_level(logging.WARNING, logger="racbotd.eventloop"):
        factory, name = loop_factory()
    assert name == "asyncio" and factory is asyncio.new_event_loop
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "uvloop unavailable" in warnings[0].getMessage()
    with asyncio.Runner(loop_factory=factory) as runner:
        assert runner.run(asyncio.sleep(0, result=42)) == 42
