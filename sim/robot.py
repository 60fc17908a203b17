"""The simulated robot: the plant wired to a simulated HOSTMOT-4 card.

:meth:`SimulatedRobot.advance` is the only place where simulated time passes: it reads the
card's effective PWM outputs (what the bridges see), turns them into wheel duties through
the wiring (a mirrored motor turns the other way), integrates the plant, feeds the encoder
positions back to the card's counters (mirrored encoders count down) and lets the card's
watchdog count down. If the watchdog trips inside the interval, the interval is split at the
trip so the motors start coasting at the right instant.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

from racbotd.config import FpgaConfig
from sim.disturbances import Disturbance
from sim.hostmot4_model import SimulatedHostmot4
from sim.plant import Plant, PlantState
from sim.plant_config import PlantConfig

__all__ = ["RobotWiring", "SimulatedRobot"]


@dataclass(frozen=True, slots=True)
class RobotWiring:
    """How the physical robot is wired to the card (the truth the driver config describes).

    ``*_mirrored``: positive card duty drives that wheel BACKWARD, and its encoder counts
    DOWN when the wheel drives forward (one motor is mounted mirrored).
    """

    pwm_channel_left: int = 0
    pwm_channel_right: int = 1
    counter_channel_left: int = 0
    counter_channel_right: int = 1
    motor_mirrored_left: bool = False
    motor_mirrored_right: bool = False
    encoder_mirrored_left: bool = False
    encoder_mirrored_right: bool = False
    kicker_port: str = "A"
    kicker_bit: int = 0
    encoder_dead_left: bool = False
    encoder_dead_right: bool = False
    watchdog_cuts_outputs: bool = True

    def with_faults(self, faults: Sequence[str]) -> RobotWiring:
        """This wiring with ``faults`` (``sim.wiring_faults`` names) made on top of it: what a
        mis-wired robot is, whatever the daemon's configuration believes."""
        data = {f.name: getattr(self, f.name) for f in fields(self)}
        for fault in faults:
            if fault in ("pwm_inverted_left", "pwm_inverted_right"):
                key = "motor_mirrored_" + fault.rsplit("_", 1)[1]
                data[key] = not data[key]
            elif fault in ("counter_inverted_left", "counter_inverted_right"):
                key = "encoder_mirrored_" + fault.rsplit("_", 1)[1]
                data[key] = not data[key]
            elif fault == "counter_channels_swapped":
                data["counter_channel_left"], data["counter_channel_right"] = (
                    data["counter_channel_right"],
                    data["counter_channel_left"],
                )
            elif fault == "pwm_channels_swapped":
                data["pwm_channel_left"], data["pwm_channel_right"] = (
                    data["pwm_channel_right"],
                    data["pwm_channel_left"],
                )
            elif fault in ("encoder_dead_left", "encoder_dead_right"):
                data[fault] = True
            elif fault == "watchdog_does_not_cut":
                data["watchdog_cuts_outputs"] = False
            else:
                raise ValueError(f"unknown wiring fault {fault!r}")
        return RobotWiring(**data)

    @classmethod
    def matching(cls, fpga: FpgaConfig) -> RobotWiring:
        """The wiring that ``fpga`` (the daemon's configuration) describes correctly."""
        return cls(
            fpga.pwm_channel_left,
            fpga.pwm_channel_right,
            fpga.counter_channel_left,
            fpga.counter_channel_right,
            fpga.pwm_invert_left,
            fpga.pwm_invert_right,
            fpga.counter_invert_left,
            fpga.counter_invert_right,
            fpga.kicker_port,
            fpga.kicker_bit,
        )


class SimulatedRobot:
    """Plant + card + wiring; the card is the :class:`RegisterWindow` the driver talks to.

    Args:
        plant_config: the true robot.
        wiring: channel mapping and polarities (default: the default ``FpgaConfig``).
        schedule: disturbances.
        x_m, y_m, h_rad: start pose.
        encoder_power_up: counter values (left, right) at power-up (before wiring signs).
    """

    __slots__ = (
        "_ch_l",
        "_ch_r",
        "_enc_l",
        "_enc_r",
        "_kick_mask",
        "_kick_port",
        "_kick_start",
        "_power_up",
        "_pwm_l",
        "_pwm_r",
        "_sign_l",
        "_sign_r",
        "card",
        "kicker_pulses",
        "plant",
        "wiring",
    )

    def __init__(
        self,
        plant_config: PlantConfig | None = None,
        wiring: RobotWiring | None = None,
        schedule: Sequence[Disturbance] = (),
        x_m: float = 0.0,
        y_m: float = 0.0,
        h_rad: float = 0.0,
        encoder_power_up: tuple[int, int] = (0, 0),
    ) -> None:
        self.wiring = w = wiring if wiring is not None else RobotWiring()
        self.plant = Plant(plant_config, schedule, x_m, y_m, h_rad)
        self.card = SimulatedHostmot4(on_port_change=self._port_changed)
        self.card.watchdog_cuts_outputs = w.watchdog_cuts_outputs
        self._pwm_l, self._pwm_r = w.pwm_channel_left, w.pwm_channel_right
        self._ch_l, self._ch_r = w.counter_channel_left, w.counter_channel_right
        self._sign_l = -1.0 if w.motor_mirrored_left else 1.0
        self._sign_r = -1.0 if w.motor_mirrored_right else 1.0
        self._enc_l = -1 if w.encoder_mirrored_left else 1
        self._enc_r = -1 if w.encoder_mirrored_right else 1
        self._kick_port = w.kicker_port
        self._kick_mask = 1 << w.kicker_bit
        self._kick_start: float | None = None
        self.kicker_pulses: list[tuple[float, float]] = []
        self._power_up = encoder_power_up
        p_l, p_r = self.plant.encoder_positions()
        self.card.reset_encoder(self._ch_l, self._enc_l * p_l + encoder_power_up[0])
        self.card.reset_encoder(self._ch_r, self._enc_r * p_r + encoder_power_up[1])
        if w.encoder_dead_left:
            self.card.freeze_counter(self._ch_l)
        if w.encoder_dead_right:
            self.card.freeze_counter(self._ch_r)

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        return self.plant.time_s

    @property
    def state(self) -> PlantState:
        """Ground truth of the plant."""
        return self.plant.state

    @property
    def kicker_on(self) -> bool:
        """The kicker output is driven high now."""
        return self._kick_start is not None

    def _port_changed(self, port: str, outputs: int) -> None:
        if port != self._kick_port:
            return
        high = bool(outputs & self._kick_mask)
        if high and self._kick_start is None:
            self._kick_start = self.plant.time_s
        elif not high and self._kick_start is not None:
            self.kicker_pulses.append((self._kick_start, self.plant.time_s))
            self._kick_start = None

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of simulated time pass (PWM held, watchdog trip resolved exactly)."""
        card = self.card
        trip = card.watchdog_time_to_trip_s()
        if trip < dt_s:
            if trip > 0.0:
                self._advance(trip)
            else:
                card.advance(0.0)  # trips now
            dt_s -= trip
        self._advance(dt_s)

    def _advance(self, dt_s: float) -> None:
        card = self.card
        d_l, en_l = card.pwm_output(self._pwm_l)
        d_r, en_r = card.pwm_output(self._pwm_r)
        self.plant.advance(dt_s, self._sign_l * d_l, self._sign_r * d_r, en_l, en_r)
        p_l, p_r = self.plant.encoder_positions()
        off_l, off_r = self._power_up
        card.feed_encoder(self._ch_l, self._enc_l * p_l + off_l)
        card.feed_encoder(self._ch_r, self._enc_r * p_r + off_r)
        card.advance(dt_s)
