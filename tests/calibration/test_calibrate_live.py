"""racbotctl calibrate on a running daemon: the moves driven, the recording read, the fit."""

from __future__ import annotations

import asyncio
import json
import sys
import tomllib

import pytest

from racbotd.config import RacbotdConfig
from sim.plant_config import effective_inertia_kgm2, effective_mass_kg, plant_config_from_control
from tests.daemon.harness import running_stack, wait_until

pytestmark = [pytest.mark.slow, pytest.mark.asyncio]

RUN_TIMEOUT_S = 300.0
"""The dynamics moves take about 40 s of real time; a loaded machine several times that."""


async def test_calibrate_dynamics_drives_the_moves_and_measures_the_true_robot(tmp_path):
    sim = {"mass_factor": 1.3, "inertia_factor": 0.7}
    async with running_stack({"sim": sim}) as stack:
        await wait_until(lambda: stack.core.localised)
        fragment = tmp_path / "dynamics.toml"
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "racbotd.ctl",
            "--socket",
            stack.control_path,
            "calibrate",
            "dynamics",
            "--json",
            "--output",
            str(fragment),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        try:
            async with asyncio.timeout(RUN_TIMEOUT_S):
                out, err = await process.communicate()
        finally:
            if process.returncode is None:
                process.kill()
                await process.wait()
        assert process.returncode == 0, err.decode()[-2000:]
        result = json.loads(out)
        # The robot really drove: every move was sent over the control socket.
        assert err.decode().count("move ") >= 10
    control = RacbotdConfig().control
    plant = plant_config_from_control(control, **sim)
    mass, inertia = effective_mass_kg(plant), effective_inertia_kgm2(plant)
    values = tomllib.loads(fragment.read_text())["control"]["dynamics"]
    # Real time on a shared machine: missed ticks and late wake-ups, yet the 5 %.
    assert values["mass_kg"] == pytest.approx(mass, rel=0.05)
    assert values["inertia_kgm2"] == pytest.approx(inertia, rel=0.05)
    assert result["calibration"] == "dynamics" and "toml" in result
