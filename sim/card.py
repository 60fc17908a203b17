"""The simulated card as hardware: ``racbot-sim card``, a process of its own behind a file.

The simulated robot (plant + strict HOSTMOT-4 register model, :class:`~sim.robot.SimulatedRobot`)
runs in this process on its own clock, and offers its registers the way the robot's card does:
as a memory-mapped file (layout: :mod:`racbotd.fpga.simcard`) that the daemon maps with the
unchanged :class:`~racbotd.fpga.mmap_window.MmapRegisterWindow` and drives with the unchanged
:class:`~racbotd.fpga.hostmot4.Hostmot4Driver`. Stopping, stalling or killing the daemon
therefore trips the card's watchdog exactly as on the robot.

    racbot-sim card [--config PATH] [--path FILE] [--log-level LEVEL]

The file (default ``racbotd.paths.sim_card_path(config)``, ``--path`` overrides) is made in a
temporary file beside its path, with a valid information page (state 0, starting), and only
then made visible (``os.link``, or ``os.replace`` over a stale file), so a daemon never maps a
half-made card. A path owned by a live card (:meth:`~racbotd.fpga.simcard.SimCardFile.alive`,
or a card still starting whose process lives) is refused (one line naming the path and the
owner's pid, exit 2); a stale file (dead pid, state stopped, not a card) is replaced; of two
cards started on one stale file at once, the one whose file was replaced exits at its first
step. A bad configuration: its errors, exit 2; a file that cannot be made or a truth port
that cannot be bound: one line, exit 1. ``card ready: PATH (pid N, R Hz)`` on stdout when
it runs; logs on stderr; SIGTERM/SIGINT: state 2 (stopped), truth feed closed, file removed
(only if it is still this card's), a summary line in the log (steps, late steps, watchdog
trips, step duration percentiles), exit 0; 1 if a step failed. It asks for SCHED_FIFO at
``scheduler.realtime_priority`` (0: not; no permission: one log line, runs on): the card is
hardware and must not fall behind when the machine is busy; and it keeps off the CPUs the
control loop is pinned to (``scheduler.cpu_affinity``), as an FPGA costs them nothing.

**The field**, N robots in one field (a team run: N daemons, robot ids 0..N-1)::

    racbot-sim field --config C0.toml --config C1.toml ... [--truth tcp://HOST:PORT]
                     [--no-walls] [--summary FILE] [--log-level LEVEL]

one card per configuration (its ``sim.card_path`` or the default path of its ``robot.id``,
its start pose and seed), each a card file as above, all stepped by ONE step thread at the
same deadline; after every step of them all, :class:`sim.field.ContactModel` resolves the
contacts of their plants (robots as discs of 0.09 m colliding with each other and with
the walls of the SSL Division B field, or only with each other: ``--no-walls``), and the
information pages of the plants it moved are rewritten. ONE truth feed carries every
robot (``--truth``; default: the first configuration's ``sim.truth_url``; empty: none) at
the first configuration's ``sim.truth_rate_hz``. ``racbot-sim card`` is the same process
with one card, no contacts. Refused before anything starts (one line, exit 2): a bad
configuration, ``sim.card_rate_hz`` that differ, a robot id or card path twice, a path a
live card owns, robots starting overlapping each other or a wall. ``field ready: N cards
(pid P, R Hz)`` on stdout when every card runs; SIGTERM/SIGINT: every card stopped and its
file removed as above, then ONE JSON line on stdout, ``{"field": {...}}``: per card
(``cards``: robot_id, steps, late_steps, stalled_steps, watchdog_trips, implied_reloads,
max_step_gap_s), ``rate_hz``, ``steps``, ``late_steps``, ``max_step_gap_s``, ``step_us``
(p50, p99, max of the whole step), ``jitter_p99_us`` and ``collisions``
(:meth:`~sim.field.ContactModel.as_dict`); ``--summary FILE``: the same line written to
FILE (aside, then renamed), for a caller whose stdout is elsewhere
(:func:`spawn_field`, :func:`read_field_summary`). It keeps off the CPUs of every
configuration's control loop and takes the first configuration's real-time priority.
Late steps are logged by the first card only (the cards of a field are late together).

What one step thread holds: a card costs some tens of microseconds a step, so the step
thread's CPU grows with N; ``racbot-sim bench --team`` measures the field of a running team
(``field_cpu_percent``, ``field_late_steps``); a team runs its field at 1 kHz.

Clock: a step every 1/``sim.card_rate_hz`` s (default 2 kHz) on absolute CLOCK_MONOTONIC
deadlines, read from a blocking timerfd by a thread of its own (an asyncio timer cost ~50 us
a wake-up here: a quarter of a core at 2 kHz); the process's asyncio loop serves the
ground-truth feed (``sim.truth_url`` at ``sim.truth_rate_hz``,
poses of the plant, published from the step when due, stamped with the step's time; empty
url: no feed). A step's time ``now`` is its deadline (it runs its start jitter later, tens
of microseconds): the plant advances on the exact grid, 2 sub-steps of 0.25 ms per 0.5 ms
step, and a missed deadline (the card held up) shows as a longer ``dt``.

A step at monotonic time ``now``, ``dt`` after the previous one (at most 1 s: after a longer
stall the plant skips ahead):

1. the plant advances by ``dt`` with the register values of the previous step (the host's
   writes take effect at the first step that sees them; ``SimulatedRobot.advance`` splits the
   interval at a watchdog trip and lets the motors coast from the trip instant on);
2. the host's writes are taken from the shared window into the strict model (below);
3. a mailbox request (``request_seq != done_seq``) is served: ``CardOp.GLITCH_COUNTER`` ->
   ``glitch_counter(channel, value)``, ``CardOp.FREEZE_COUNTER`` -> ``freeze_counter(channel,
   value != 0)``; unknown operations and channels are logged and skipped;
4. the card-owned register values are published into the window, the information page is
   rewritten under its seqlock (counter odd, write, counter even), and only then ``done_seq``
   is set, so a request's effect is visible in the window once it is acknowledged.

**Exception, the card's own stall**: when a step comes later than 2 periods after the previous
one, the watchdog would run out within ``dt`` and the host was reloading (a reload pending in
GContReg, or applied by the previous step: the card may have been held up inside that step,
after taking its time but before reading GContReg), the card itself was held up (a busy
machine) while the host kept reloading. Then the host's writes are applied *first*, and the
plant advances in pieces of at most half the watchdog timeout with the reload re-applied
after each: the card's stall is never blamed on the host (its watchdog does not run down
over its own gap; a host that fell silent just before the stall trips one timeout after it).
Such steps are counted (``stalled`` in the exit log) with every step later than 2 periods
(``late_steps``), and the longest gap is kept (``max_step_gap_s``).

Register semantics through the shared window (the model's own are in
:mod:`sim.hostmot4_model`; the card keeps a copy of what it last published, the *shadow*):

- Writable registers (PWMVAL0..3, PCR0..3, CCR0..3, SecCCR0..3, PORTA/PORTB data and DDR,
  GModeReg, IRQDivSel, RATE, WDTimeOut, LEDView): a host write is detected as "the shared value
  differs from the shadow", and applied to the model with its ``write16``/``write32``, so the
  model's side effects happen (CCR bit 2 clears that counter, port changes stamp kicker
  pulses). Plain registers first (ports: data, then DDR), then GModeReg, then GContReg: within
  one card period only the last value of each register is seen, and GContReg's actions act
  after the plain writes of that period. Writing the value a register already holds is no
  event (for stored registers it changes nothing). Consequences of sampling: a kicker pulse
  shorter than one card period can be missed, and a register written twice within a period
  shows only its second value.
- CCR bit 2 (local clear) is self-clearing: after applying it the card writes the CCR back
  without bit 2, so the host reads it back clear and a second clear is a new write. CCR live
  A/B bits and the PCR live-output bit are not published (they read as the host wrote them).
- GContReg (0xC0, write-only, self-clearing actions): a non-zero value is applied (``write16``)
  and 0 written back. The read-then-clear is not atomic: a host write landing between the two
  is lost. The driver writes the same bits every tick and clears the PWMVALs explicitly on a
  Halt, so a lost bit costs at most one tick of watchdog age (a lost latch-all costs nothing:
  see the counters). A reload starts the watchdog at the step that applies it (up to one card
  period after the host wrote it). GContReg writes within one card period overwrite each
  other, so one exception: when the host arms the watchdog (a GModeReg write setting SOT or
  the global PWM enable) and GContReg holds another action than a reload in the same step,
  the reload is applied too (counted, ``implied_reloads`` in the exit log). The driver
  reloads right before it arms, and a host that latches its baseline at once after
  configure()'s writes overwrites that reload before the card can see it: without this rule
  such a start would trip the watchdog at the next step. (configure() now also waits until
  WDTimer runs, i.e. the card saw its reload, so today's driver does not depend on the rule;
  a host that arms without any reload and without another GContReg write still trips.)
- Published back when the model itself changed them: GModeReg (the watchdog trip clears the
  global PWM enable bit; IRQ status bits read 0), PWMVAL0..3 (GContReg clear-all-PWMs: they
  read back 0, so writing the old value again is seen), the port data registers (their input
  bits: 0 here, no inputs are simulated). Not atomic either: a host write to the same register
  in between is lost (rare: only in the step of a trip, a clear-all-PWMs or a write of bits
  the model does not store; the driver rewrites the PWMs every tick).
- Read-only registers published every step: Counter0..3 and SecCounter0..3 carry the model's
  LIVE count, not the latched one. A latch-all written by the host therefore reads the sample
  of the card's last step (at most one card period old), and the two counters of one latch
  can straddle a card step (one read before, one after it: their instants differ by one card
  period). WDTimer: the microseconds left. A host write to a read-only register or to an
  offset that is no register is logged once and overwritten (the strict model's
  RegisterAccessError cannot reach another process; the window still checks alignment, bounds
  and value ranges on the host's side, but not the register's width).

Information page (:data:`~racbotd.fpga.simcard.INFO`, every step): pid, state (0 starting,
1 running, 2 stopped), robot id, rate, steps, card time (CLOCK_MONOTONIC of the step), sim
time, true pose (unwrapped heading) and twist of the plant, effective duty and enable of the
two motor bridges (``pwm_output`` of the wiring's channels, before the motor's mirroring),
watchdog trips, ``last_reload_s`` (the step that applied a reload), ``last_cut_s`` (the step
at which the outputs were found cut after a trip), ``max_step_gap_s``, ``late_steps``, kicker
pulses completed, ``last_pwm_zero_s`` (the step that first saw both motor PWMVALs go from
non-zero to 0); NaN where nothing happened yet. The seqlock relies on the store order of x86
(no barriers from Python).

Helpers: :func:`build_robot` (the robot a configuration describes, shared with the lock-step
simulator), :func:`spawn_card` and :func:`spawn_field` (start a card or field process and
wait until its cards run; stop it with :func:`sim._procs.stop_process`),
:func:`read_field_summary` (the summary a stopped field wrote).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import mmap
import os
import random
import signal
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Coroutine, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from racbotd.fpga import hostmot4 as hm
from racbotd.fpga.simcard import (
    CARD_FILE_BYTES,
    CARD_MAGIC,
    INFO,
    INFO_OFFSET,
    LAYOUT_VERSION,
    MAILBOX_OFFSET,
    REGISTER_WINDOW_BYTES,
    CardOp,
    SimCardError,
    SimCardFile,
)
from racbotd.realtime.process import affinity_cpus

if TYPE_CHECKING:
    from racbotd.config import RacbotdConfig
    from sim.disturbances import Disturbance
    from sim.field import ContactModel, FieldGeometry
    from sim.robot import SimulatedRobot
    from sim.truth import TruthPublisher

__all__ = [
    "MAX_STEP_S",
    "CardBusyError",
    "SharedCard",
    "add_parser",
    "build_robot",
    "card_command",
    "create_card_file",
    "field_command",
    "field_problem",
    "read_field_summary",
    "spawn_card",
    "spawn_field",
]

log = logging.getLogger("sim.card")

MAX_STEP_S = 1.0
"""Longest interval the plant integrates in one step [s] (as the daemon's MAX_SYNC_STEP_S):
after a longer stall (a debugger, a suspended process) the plant skips ahead."""

LATE_LOG_S = 10.0
"""Late steps are logged at most this often [s] (counted on the information page)."""

STATE_STARTING, STATE_RUNNING, STATE_STOPPED = 0, 1, 2

_NAN = math.nan
_W = REGISTER_WINDOW_BYTES
_SEQ_OFFSET = INFO_OFFSET + 16  # the seqlock counter inside INFO ("<8sII" before it)
_RELOAD = hm.GCONT_RELOAD_WATCHDOG
_ARM = hm.GMODE_STOP_ON_WATCHDOG | hm.GMODE_PWM_ENABLE
_CCR_CLEAR = hm.CCR_LOCAL_CLEAR
_CCRS = tuple(hm.CCR_BASE + 2 * c for c in range(4)) + tuple(
    hm.SEC_CCR_BASE + 2 * c for c in range(4)
)
_PWMVALS = tuple(hm.pwmval_offset(c) for c in range(4))
_PLAIN16 = (
    _CCRS
    + _PWMVALS
    + tuple(hm.pcr_offset(c) for c in range(4))
    + (hm.REG_IRQDIVSEL, hm.REG_RATE, hm.REG_WDTIMEOUT, hm.REG_LEDVIEW)
)
_OTHER16 = tuple(o for o in _PLAIN16 if o not in _PWMVALS)
_GCONT_WORD = hm.REG_GCONTREG >> 1
_PLAIN32 = (hm.REG_PORTA, hm.REG_PORTA_DDR, hm.REG_PORTB, hm.REG_PORTB_DDR)
_PORTS = (hm.REG_PORTA, hm.REG_PORTB)
_COUNTERS = tuple(hm.COUNTER_BASE + 4 * c for c in range(4)) + tuple(
    hm.SEC_COUNTER_BASE + 4 * c for c in range(4)
)
_COUNTER_WORDS = tuple(o >> 2 for o in _COUNTERS)
_RO16 = (hm.REG_WDTIMER,)
_WDTIMER_WORD = hm.REG_WDTIMER >> 1
_REGISTERS = [(o, 2) for o in (*_PLAIN16, hm.REG_GCONTREG, hm.REG_GMODEREG, *_RO16)] + [
    (o, 4) for o in (*_PLAIN32, *_COUNTERS)
]


def _gaps() -> tuple[tuple[int, int], ...]:
    """Byte ranges of the window that hold no register (they must stay 0)."""
    used = bytearray(_W)
    for offset, width in _REGISTERS:
        used[offset : offset + width] = b"\x01" * width
    gaps, start = [], None
    for i in range(_W + 1):
        free = i < _W and not used[i]
        if free and start is None:
            start = i
        elif not free and start is not None:
            gaps.append((start, i))
            start = None
    return tuple(gaps)


_GAPS = _gaps()


def build_robot(config: RacbotdConfig, schedule: Sequence[Disturbance] = ()) -> SimulatedRobot:
    """The simulated robot ``config`` describes, as the daemon's sim backend built it:
    power-up counts drawn from ``sim.seed``, the plant from ``control`` with the ``sim`` mass
    and inertia factors, the wiring ``fpga`` describes, the ``sim`` start pose; ``schedule``:
    disturbances (none for the card process)."""
    from sim.plant_config import plant_config_from_control
    from sim.robot import RobotWiring, SimulatedRobot

    simcfg = config.sim
    rng = random.Random(simcfg.seed)
    mask = (1 << config.control.encoder.counter_bits) - 1
    power_up = (rng.getrandbits(32) & mask, rng.getrandbits(32) & mask)
    return SimulatedRobot(
        plant_config_from_control(
            config.control,
            mass_factor=simcfg.mass_factor,
            inertia_factor=simcfg.inertia_factor,
            wheelbase_factor=simcfg.wheelbase_factor,
            wheel_radius_left_factor=simcfg.wheel_radius_left_factor,
            wheel_radius_right_factor=simcfg.wheel_radius_right_factor,
        ),
        RobotWiring.matching(config.fpga).with_faults(config.sim.wiring_faults),
        schedule,
        simcfg.start_x_m,
        simcfg.start_y_m,
        simcfg.start_heading_rad,
        power_up,
    )


# --- the card file ------------------------------------------------------------------------


class CardBusyError(Exception):
    """A live card already owns the path (``path``, ``pid``)."""

    def __init__(self, path: str, pid: int) -> None:
        super().__init__(f"{path} belongs to the running simulated card of pid {pid}")
        self.path = path
        self.pid = pid


def _owner(path: str) -> int | None:
    """The pid of the live card owning ``path`` (running, or starting with its process
    alive), or None (no file, stale: stopped or its process dead, not a card)."""
    try:
        with SimCardFile(path) as card:
            if card.alive():
                return card.info().pid
            info = card.info()
    except SimCardError:
        return None
    if info.state != STATE_STARTING:
        return None
    try:
        os.kill(info.pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    return info.pid


def _initial_info(pid: int, robot_id: int, rate_hz: float) -> tuple[object, ...]:
    return (
        CARD_MAGIC,
        LAYOUT_VERSION,
        pid,
        0,  # seq
        STATE_STARTING,
        robot_id,
        rate_hz,
        0,  # steps
        _NAN,
        0.0,
        *(0.0,) * 5,
        0.0,
        0.0,
        0,
        0,
        _NAN,
        _NAN,
        0.0,
        0,
        0,
        _NAN,
    )


def create_card_file(path: str, *, robot_id: int, rate_hz: float) -> tuple[mmap.mmap, int]:
    """Make the card file at ``path``: CARD_FILE_BYTES, information page valid (this pid,
    state starting) before it becomes visible. Returns (its shared mapping, its inode).

    Raises:
        CardBusyError: a live card owns ``path``.
        OSError: the directory is missing or not writable, ``path`` is a directory, ...
    """
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".racbot-card-", dir=directory)
    try:
        os.ftruncate(fd, CARD_FILE_BYTES)
        mapped = mmap.mmap(fd, CARD_FILE_BYTES, mmap.MAP_SHARED)
        inode = os.fstat(fd).st_ino
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    os.close(fd)
    try:
        INFO.pack_into(mapped, INFO_OFFSET, *_initial_info(os.getpid(), robot_id, rate_hz))
        for _attempt in range(10):
            pid = _owner(path)
            if pid is not None:
                raise CardBusyError(path, pid)
            if os.path.lexists(path):
                os.replace(tmp, path)  # over a stale file
                break
            try:
                os.link(tmp, path)  # atomic: fails if another card made it meanwhile
            except FileExistsError:
                continue
            except OSError:  # a file system without hard links
                os.replace(tmp, path)
                break
            os.unlink(tmp)
            break
        else:
            raise CardBusyError(path, _owner(path) or 0)
    except BaseException:
        mapped.close()
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return mapped, inode


# --- the card's step ------------------------------------------------------------------------


class SharedCard:
    """The card's step over a shared mapping: the robot's register model on one side, the
    window the host maps on the other (semantics: module docstring). No clock of its own:
    :meth:`step` is called with the monotonic time of each step.

    Args:
        robot: the simulated robot (its ``card`` is the strict model).
        mapped: the card file's shared mapping (CARD_FILE_BYTES).
        robot_id, rate_hz: for the information page (``rate_hz`` also sets what "late" is).
        pid: the pid the information page names.
    """

    def __init__(
        self,
        robot: SimulatedRobot,
        mapped: mmap.mmap,
        *,
        robot_id: int,
        rate_hz: float,
        pid: int | None = None,
    ) -> None:
        if sys.byteorder != "little":
            raise OSError("the simulated card needs a little-endian host (as the card's bus)")
        self.robot = robot
        self._card = robot.card
        self._map = mapped
        view = memoryview(mapped)
        window = view[:_W]
        self._m16 = window.cast("H")
        self._m32 = window.cast("I")
        self._seq_view = view[_SEQ_OFFSET : _SEQ_OFFSET + 8].cast("Q")
        self._mb32 = view[MAILBOX_OFFSET : MAILBOX_OFFSET + 8].cast("I")
        window.release()
        view.release()
        self._shadow = bytearray(mapped[:_W])
        shadow = memoryview(self._shadow)
        self._s16 = shadow.cast("H")
        self._s32 = shadow.cast("I")
        shadow.release()
        self.robot_id = robot_id
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        self._late_s = 2.000001 * self.period_s  # on the deadline grid: 2 deadlines missed
        self.pid = os.getpid() if pid is None else pid
        w = robot.wiring
        self._pwm_l, self._pwm_r = w.pwm_channel_left, w.pwm_channel_right
        self._pwmval_l = hm.pwmval_offset(w.pwm_channel_left)
        self._pwmval_r = hm.pwmval_offset(w.pwm_channel_right)
        # The live counts: SimulatedHostmot4 has no public accessor for them (its reads
        # return the latched sample in latched mode); the list is updated in place.
        self._counts = self._card._count
        self._last_counts = [-1] * 8
        self._dirty = True  # the model may have changed its own registers or outputs
        self._bridges = (0.0, 0.0, 0)
        self._seq = int(self._seq_view[0]) & ~1
        self.state = STATE_STARTING
        self.steps = 0
        self.card_time_s = _NAN
        self.watchdog_trips = 0
        self.last_reload_s = _NAN
        self.last_cut_s = _NAN
        self.last_pwm_zero_s = _NAN
        self.max_step_gap_s = 0.0
        self.late_steps = 0
        self.stalled_steps = 0
        self.implied_reloads = 0
        self.skipped_s = 0.0
        self._last_now: float | None = None
        self._tripped = False
        self._reloaded = False  # the last step applied a watchdog reload
        self._pwm_zero = True
        self._warned: set[str] = set()
        self._late_logged_s = -math.inf
        self.log_late = True  # False: counted only (a field's other cards, late together)
        self._late_pending = 0
        self._late_worst_s = 0.0
        self.truth: TruthPublisher | None = None
        self._truth_period_s = 0.0
        self._truth_due_s = 0.0

    # --- per step -----------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """One card step at monotonic time ``now`` (module docstring)."""
        card = self._card
        last = self._last_now
        self._last_now = now
        dt = 0.0 if last is None else now - last
        if last is not None:
            if dt > self.max_step_gap_s:
                self.max_step_gap_s = dt
            late = dt > self._late_s
            if late:
                self._late(now, dt)
        else:
            late = False
        if dt > MAX_STEP_S:
            self._warn_once("skip", "card %.2f s behind its clock: the plant skips ahead", dt)
            self.skipped_s += dt - MAX_STEP_S
            dt = MAX_STEP_S
        reloaded, self._reloaded = self._reloaded, False
        if (
            late
            and (reloaded or self._m16[_GCONT_WORD] & _RELOAD)
            and card.watchdog_time_to_trip_s() < dt
        ):
            self.stalled_steps += 1
            self._apply_host_writes(now)
            self._advance_stalled(dt)
            self._check_trip(now)
        else:
            if dt > 0.0:
                self._advance(dt)
            self._check_trip(now)
            self._apply_host_writes(now)
        self._tripped = card.watchdog_tripped
        done = self._serve_mailbox()
        self._publish(now)
        if done is not None:
            self._mb32[1] = done
        if self.truth is not None and now >= self._truth_due_s:
            self._truth_due_s = max(self._truth_due_s + self._truth_period_s, now)
            self.publish_truth(now)

    def _advance(self, dt: float) -> None:
        # SimulatedRobot.advance splits dt at a watchdog trip; a remainder of a few ulps
        # makes Plant.advance take 0 sub-steps (ZeroDivisionError): end at the trip instead.
        trip = self._card.watchdog_time_to_trip_s()
        if 0.0 < dt - trip < 1e-9:
            dt = trip
        self.robot.advance(dt)

    def _late(self, now: float, dt: float) -> None:
        """Count a late step; log them at most every LATE_LOG_S."""
        self.late_steps += 1
        self._late_pending += 1
        self._late_worst_s = max(self._late_worst_s, dt)
        if self.log_late and now - self._late_logged_s >= LATE_LOG_S:
            log.warning(
                "%d card step(s) later than 2 periods since the last report (longest gap "
                "%.1f ms); %d in all",
                self._late_pending,
                self._late_worst_s * 1e3,
                self.late_steps,
            )
            self._late_logged_s = now
            self._late_pending = 0
            self._late_worst_s = 0.0

    def _advance_stalled(self, dt: float) -> None:
        """The card was held up while the host reloaded: advance without letting the
        watchdog run down over the card's own gap (the reload is already applied)."""
        card = self._card
        chunk = max(0.5 * card.read16(hm.REG_WDTIMEOUT) * 1e-6, self.period_s)
        left = dt
        while left > 0.0:
            d = min(chunk, left)
            self._advance(d)
            left -= d
            if not card.watchdog_tripped:
                card.write16(hm.REG_GCONTREG, _RELOAD)

    def _check_trip(self, now: float) -> None:
        if self._card.watchdog_tripped and not self._tripped:
            self.watchdog_trips += 1
            self.last_cut_s = now
            self._tripped = True
            self._dirty = True

    def _apply_host_writes(self, now: float) -> None:
        mapped, shadow = self._map, self._shadow
        if mapped[:_W] == shadow:
            return
        self._dirty = True
        m16, s16, card = self._m16, self._s16, self._card
        i = _GCONT_WORD
        gcont = m16[i]
        if gcont:
            m16[i] = 0
        # The host's tick writes GContReg and the PWMVALs: look at those first, and at the
        # rest only if something else changed too.
        for offset in _PWMVALS:
            i = offset >> 1
            value = m16[i]
            if value != s16[i]:
                s16[i] = value
                card.write16(offset, value)
        armed = mapped[:_W] != shadow and self._apply_other_writes()
        if armed and gcont and not gcont & _RELOAD:
            # The host armed the watchdog (GModeReg) and wrote GContReg since: the reload
            # the driver makes right before arming was overwritten within this card period
            # (configure()'s writes, then at once a latch-all): take it as made.
            gcont |= _RELOAD
            self.implied_reloads += 1
        if gcont:
            card.write16(hm.REG_GCONTREG, gcont)
            if gcont & _RELOAD:
                self.last_reload_s = now
                self._reloaded = True

    def _apply_other_writes(self) -> bool:
        """Every register but GContReg and the PWMVALs, in the documented order; read-only
        registers and offsets that are no register are restored (logged once). Returns
        whether the host armed the watchdog: a GModeReg write that set SOT or the global
        PWM enable."""
        mapped, shadow = self._map, self._shadow
        m16, s16, m32, s32, card = self._m16, self._s16, self._m32, self._s32, self._card
        for offset in _OTHER16:
            i = offset >> 1
            value = m16[i]
            if value != s16[i]:
                s16[i] = value
                card.write16(offset, value)
                if value & _CCR_CLEAR and offset in _CCRS:
                    value &= ~_CCR_CLEAR
                    m16[i] = s16[i] = value
        for offset in _PLAIN32:
            i = offset >> 2
            value = m32[i]
            if value != s32[i]:
                s32[i] = value
                card.write32(offset, value)
        i = hm.REG_GMODEREG >> 1
        value = m16[i]
        armed = False
        if value != s16[i]:
            s16[i] = value
            before = card.read16(hm.REG_GMODEREG)
            card.write16(hm.REG_GMODEREG, value)
            armed = bool(value & ~before & _ARM)
        for offset in _RO16:
            i = offset >> 1
            if m16[i] != s16[i]:
                self._warn_once(f"ro{offset}", "host wrote read-only register 0x%02X", offset)
                m16[i] = s16[i]
        for offset in _COUNTERS:
            i = offset >> 2
            if m32[i] != s32[i]:
                self._warn_once(f"ro{offset}", "host wrote read-only register 0x%02X", offset)
                m32[i] = s32[i]
        for start, end in _GAPS:
            if mapped[start:end] != shadow[start:end]:
                self._warn_once(
                    f"gap{start}", "host wrote 0x%02X..0x%02X: no register there", start, end - 1
                )
                mapped[start:end] = bytes(shadow[start:end])
        return armed

    def _publish(self, now: float) -> None:
        card, counts, last = self._card, self._counts, self._last_counts
        m16, s16, m32, s32 = self._m16, self._s16, self._m32, self._s32
        if counts != last:
            for ch, i in enumerate(_COUNTER_WORDS):
                value = counts[ch]
                if value != s32[i]:
                    m32[i] = s32[i] = value
            last[:] = counts
        value = card.read16(hm.REG_WDTIMER)
        if value != s16[_WDTIMER_WORD]:
            m16[_WDTIMER_WORD] = s16[_WDTIMER_WORD] = value
        if self._dirty:  # registers the model may have changed itself, and the bridges
            self._dirty = False
            for offset in (hm.REG_GMODEREG, *_PWMVALS):
                i = offset >> 1
                value = card.read16(offset)
                if value != s16[i]:
                    m16[i] = s16[i] = value
            for offset in _PORTS:
                i = offset >> 2
                value = card.read32(offset)
                if value != s32[i]:
                    m32[i] = s32[i] = value
            zero = card.read16(self._pwmval_l) == 0 and card.read16(self._pwmval_r) == 0
            if zero and not self._pwm_zero:
                self.last_pwm_zero_s = now
            self._pwm_zero = zero
            duty_l, en_l = card.pwm_output(self._pwm_l)
            duty_r, en_r = card.pwm_output(self._pwm_r)
            self._bridges = (duty_l, duty_r, int(en_l) | int(en_r) << 1)
        self.steps += 1
        self.card_time_s = now
        self.state = STATE_RUNNING
        self.write_info()

    def write_info(self) -> None:
        """Rewrite the information page under its seqlock (odd while writing)."""
        robot = self.robot
        s = robot.state
        duty_l, duty_r, bridges = self._bridges
        seq = self._seq + 1
        self._seq_view[0] = seq
        # Packed aside, then copied in one slice: struct.pack_into would first zero the page
        # in place (CPython clears its target before packing), so a reader could meet a zero
        # magic, or a zero (even) seq around a torn page and take it as consistent.
        page = INFO.pack(
            CARD_MAGIC,
            LAYOUT_VERSION,
            self.pid,
            seq,
            self.state,
            self.robot_id,
            self.rate_hz,
            self.steps,
            self.card_time_s,
            s.time_s,
            s.x_m,
            s.y_m,
            s.h_unwrapped_rad,
            s.v_mps,
            s.w_radps,
            duty_l,
            duty_r,
            bridges,
            self.watchdog_trips,
            self.last_reload_s,
            self.last_cut_s,
            self.max_step_gap_s,
            self.late_steps,
            len(robot.kicker_pulses),
            self.last_pwm_zero_s,
        )
        self._map[INFO_OFFSET : INFO_OFFSET + INFO.size] = page
        self._seq = seq + 1
        self._seq_view[0] = seq + 1

    def _serve_mailbox(self) -> int | None:
        request, done = self._mb32[0], self._mb32[1]
        if request == done:
            return None
        op, channel, value = struct.unpack_from("<Iiq", self._map, MAILBOX_OFFSET + 8)
        card = self._card
        if not 0 <= channel < 8:
            log.warning("mailbox request %d: no counter channel %d", request, channel)
        elif op == CardOp.GLITCH_COUNTER:
            card.glitch_counter(channel, value)
            log.info("mailbox: counter %d glitched by %d counts", channel, value)
        elif op == CardOp.FREEZE_COUNTER:
            card.freeze_counter(channel, value != 0)
            log.info("mailbox: counter %d %s", channel, "frozen" if value else "counting again")
        else:
            log.warning("mailbox request %d: unknown operation %d", request, op)
        return request

    def _warn_once(self, key: str, message: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message + " (logged once)", *args)

    # --- ground truth -------------------------------------------------------------------------
    def attach_truth(
        self,
        publisher: TruthPublisher,
        rate_hz: float,
        publish: Callable[[float], None] | None = None,
    ) -> None:
        """Publish ``publisher``'s frames from the step, at ``rate_hz`` (it is stopped with
        the card: :meth:`stop`); ``publish(time)``: how a step hands one over (default:
        ``publisher.publish()`` at once, in the step's thread)."""
        self.truth = publisher
        self._truth_period_s = 1.0 / rate_hz
        self.publish_truth = publish if publish is not None else (lambda _t: publisher.publish())

    def publish_truth(self, now: float) -> None:
        """Hand one ground-truth frame over (replaced by :meth:`attach_truth`)."""

    async def stop(self) -> None:
        """State stopped on the information page, truth feed closed."""
        self.state = STATE_STOPPED
        self.write_info()
        if self.truth is not None:
            await self.truth.stop()
            self.truth = None

    def close(self) -> None:
        """Release the views and the mapping; idempotent."""
        for name in ("_m16", "_m32", "_seq_view", "_mb32", "_s16", "_s32"):
            view = getattr(self, name, None)
            if view is not None:
                view.release()
                setattr(self, name, None)
        if not self._map.closed:
            self._map.close()


# --- the process ----------------------------------------------------------------------------


def _away_from_the_control_loop(cpu_affinity: Sequence[int]) -> None:
    """Keep the card off the CPUs the control loop is pinned to (``scheduler.cpu_affinity``,
    read as the loop reads it): on the robot the card is an FPGA and costs the loop's CPU
    nothing; here a SCHED_FIFO Python process at 2 kHz on the loop's CPU would evict its
    caches between ticks. Nothing changes where the loop is not pinned or no CPU is left."""
    allowed = os.sched_getaffinity(0)
    rest = allowed - affinity_cpus(cpu_affinity, allowed)
    if rest == allowed or not rest:
        return
    try:
        os.sched_setaffinity(0, rest)
    except OSError as exc:
        log.warning("CPU affinity %s refused (%s): the card runs anywhere", sorted(rest), exc)
    else:
        log.info("CPU affinity %s (away from the control loop's)", sorted(rest))


def _realtime(priority: int) -> None:
    if priority <= 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        log.warning(
            "SCHED_FIFO %d refused (%s): the card runs on the normal scheduler", priority, exc
        )
    else:
        log.info("SCHED_FIFO priority %d", priority)


class _StartError(Exception):
    """The card cannot start (one line for the operator)."""


async def _start_truth(
    robots: Sequence[tuple[int, SimulatedRobot]], url: str, rate_hz: float
) -> TruthPublisher:
    """The ground-truth feed of the plants of ``robots`` (robot id, robot) on ``url``, one
    observation each, published by the owner (the step hands each frame over stamped with
    its own time: ``publish_sampled``)."""
    import protocol
    from sim.truth import TruthPublisher, parse_truth_url

    host, port = parse_truth_url(url)
    plants = tuple((robot_id, robot.plant) for robot_id, robot in robots)

    def poses_at(_time_s: float) -> list[protocol.Observation]:
        poses = []
        for robot_id, plant in plants:
            x, y, h = plant.pose()
            h = math.remainder(h, math.tau)
            poses.append(protocol.Observation(robot_id=robot_id, x_m=x, y_m=y, heading_rad=h))
        return poses

    publisher = TruthPublisher(
        poses_at, host=host, port=port, rate_hz=rate_hz, clock=time.monotonic, self_clocked=False
    )
    try:
        bound = await publisher.start()
    except OSError as exc:
        raise _StartError(f"truth feed {url}: {exc.strerror or exc}") from None
    log.info("ground truth on tcp://%s:%d at %g Hz", bound[0], bound[1], rate_hz)
    return publisher


class _Steps(threading.Thread):
    """The card's clock: a step every period on absolute CLOCK_MONOTONIC deadlines, read
    from a blocking timerfd in a thread of its own (the asyncio loop of the process serves
    only the truth feed). A step's time is its deadline; the kernel counts the deadlines
    that passed while the thread was held up, so a late step simply has a longer dt."""

    def __init__(
        self,
        rate_hz: float,
        on_step: Callable[[float], None],
        on_error: Callable[[BaseException], None],
        stats_window: int,
    ) -> None:
        super().__init__(name="card-steps", daemon=True)
        from racbotd.daemon.timer import LoopStatistics
        from racbotd.realtime.timerfd import timerfd_api

        self.period_ns = max(1, round(1e9 / rate_hz))
        self.rate_hz = 1e9 / self.period_ns
        self.stats = LoopStatistics(stats_window)
        self._on_step = on_step
        self._on_error = on_error
        self._api = timerfd_api()
        self._fd = self._api.create(nonblocking=False)
        self._halt = threading.Event()

    def run(self) -> None:
        fd, period = self._fd, self.period_ns
        t0 = (time.monotonic_ns() // period + 1) * period
        self._api.arm_absolute(fd, t0, period)
        index = 0
        record, on_step = self.stats.record, self._on_step
        perf = time.perf_counter
        try:
            while not self._halt.is_set():
                expirations = int.from_bytes(os.read(fd, 8), sys.byteorder)
                woke = time.monotonic()
                index += expirations
                deadline = (t0 + (index - 1) * period) / 1e9
                t = perf()
                on_step(deadline)
                record(woke - deadline, perf() - t, woke, expirations - 1)
        except BaseException as exc:
            self._on_error(exc)
        finally:
            os.close(fd)

    def stop(self) -> None:
        """End after the current step (within one period); waits for it."""
        self._halt.set()
        if self.is_alive():
            self.join(timeout=2.0)


async def _serve(config: RacbotdConfig, path: str) -> int:
    """``racbot-sim card``: the one card of ``config`` on ``path``, no walls."""
    return await _serve_cards([(config, path)], truth_url=config.sim.truth_url)


async def _serve_cards(
    cards: Sequence[tuple[RacbotdConfig, str]],
    *,
    truth_url: str,
    geometry: FieldGeometry | None = None,
    summary_path: str | None = None,
) -> int:
    """Run the cards (configuration, card path) on one step thread until SIGTERM/SIGINT.

    ``geometry`` None: ``racbot-sim card`` (one card, no contacts, its ready line and its
    log summary). Else ``racbot-sim field``: after each step of every card, the contacts of
    their plants in ``geometry``; the field's ready line, and at the end its JSON summary on
    stdout (and in ``summary_path``). The rate, the truth rate and the statistics window are
    the first configuration's (a field checks that the rates agree).
    """
    from sim.field import ContactModel

    first = cards[0][0]
    simcfg = first.sim
    for _config, path in cards:
        pid = _owner(path)  # before binding the truth port: a second card names its owner
        if pid is not None:
            raise CardBusyError(path, pid)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    failure: list[BaseException] = []
    shared: list[SharedCard] = []
    inodes: dict[str, int] = {}
    contacts: ContactModel | None = None
    publisher: TruthPublisher | None = None
    truth_period_s = 1.0 / simcfg.truth_rate_hz
    truth_due_s = 0.0

    def on_step(now: float) -> None:
        nonlocal truth_due_s
        for card in shared:
            card.step(now)
        if contacts is not None:
            for i in contacts.resolve(now):
                shared[i].write_info()  # the page shows the pose after the contact
        if publisher is not None and now >= truth_due_s:
            truth_due_s = max(truth_due_s + truth_period_s, now)
            poses = publisher.sample(now)  # in the step thread: sample now, send there
            if poses is not None:
                loop.call_soon_threadsafe(publisher.publish_sampled, now, poses)
        if shared[0].steps == 1:
            _check_ours()
            pid = shared[0].pid
            if geometry is None:
                path = cards[0][1]
                print(f"card ready: {path} (pid {pid}, {steps.rate_hz:g} Hz)", flush=True)
                log.info("card running on %s (timerfd, a thread of its own)", path)
            else:
                n = len(shared)
                print(f"field ready: {n} cards (pid {pid}, {steps.rate_hz:g} Hz)", flush=True)
                log.info(
                    "field of %d cards running on %s (timerfd, a thread of its own; %s)",
                    len(shared),
                    ", ".join(path for _config, path in cards),
                    f"{len(geometry.walls)} walls" if geometry.walls else "no walls",
                )

    def _check_ours() -> None:
        for _config, path in cards:
            try:
                ours = os.stat(path).st_ino == inodes[path]
            except OSError:
                ours = False
            if not ours:  # two cards started on one stale file at once: the other won
                raise CardBusyError(path, _owner(path) or 0)

    def on_error(exc: BaseException) -> None:  # in the step thread
        log.error("card step failed: %r", exc, exc_info=exc)
        failure.append(exc)
        loop.call_soon_threadsafe(stop.set)

    steps = _Steps(simcfg.card_rate_hz, on_step, on_error, first.scheduler.stats_window_ticks)
    robots = [build_robot(config) for config, _path in cards]
    if geometry is not None:
        contacts = ContactModel(
            geometry, [robot.plant for robot in robots], [c.robot.id for c, _p in cards]
        )
    if truth_url:
        publisher = await _start_truth(
            [(config.robot.id, robot) for (config, _p), robot in zip(cards, robots, strict=True)],
            truth_url,
            simcfg.truth_rate_hz,
        )
    # The step thread must get the interpreter at once when its timer fires: the loop
    # thread's work (a truth frame) gives it back within 0.2 ms, not the default 5 ms.
    sys.setswitchinterval(0.0002)
    try:
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(signum, stop.set)
        for (config, path), robot in zip(cards, robots, strict=True):
            robot_id = config.robot.id
            try:
                mapped, inodes[path] = create_card_file(
                    path, robot_id=robot_id, rate_hz=steps.rate_hz
                )
            except OSError as exc:
                raise _StartError(f"cannot create {path}: {exc.strerror or exc}") from None
            card = SharedCard(robot, mapped, robot_id=robot_id, rate_hz=steps.rate_hz)
            card.log_late = not shared  # the cards of a field are late together: logged once
            shared.append(card)
        steps.start()
        await stop.wait()
    finally:
        # The signal handlers stay until the files are gone: a second SIGTERM (a
        # supervisor's, after the terminal's SIGINT) must not kill the card half-way
        # through its cleanup.
        steps.stop()
        for card in shared:
            await card.stop()
        if publisher is not None:
            await publisher.stop()
        for card in shared:
            _log_summary(card, steps)
        if contacts is not None and len(shared) == len(cards):  # the field ran
            _field_summary(shared, steps, contacts, summary_path)
        for card in shared:
            card.close()
        for path, inode in inodes.items():
            with contextlib.suppress(FileNotFoundError):
                if os.stat(path).st_ino == inode:  # never remove a file another card made
                    os.unlink(path)
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(signum)
    return 1 if failure else 0


def _log_summary(shared: SharedCard, steps: _Steps) -> None:
    snap = steps.stats.snapshot()
    log.info(
        "card stopped: %d steps, %d late (longest gap %.1f ms), %d stalled, %d watchdog "
        "trips, %d implied reloads; step p50 %.0f us, p99 %.0f us, max %.0f us; start "
        "jitter p99 %.0f us",
        shared.steps,
        shared.late_steps,
        shared.max_step_gap_s * 1e3,
        shared.stalled_steps,
        shared.watchdog_trips,
        shared.implied_reloads,
        snap.tick_p50_us,
        snap.tick_p99_us,
        snap.tick_max_us,
        snap.jitter_p99_us,
    )


def _finite(value: float) -> float | None:
    """JSON has no NaN: None instead."""
    return value if math.isfinite(value) else None


def _field_figures(
    shared: Sequence[SharedCard], steps: _Steps, contacts: ContactModel
) -> dict[str, object]:
    """The field's end-of-run figures (the ``field`` object of its JSON line)."""
    snap = steps.stats.snapshot()
    return {
        "cards": [
            {
                "robot_id": card.robot_id,
                "steps": card.steps,
                "late_steps": card.late_steps,
                "stalled_steps": card.stalled_steps,
                "watchdog_trips": card.watchdog_trips,
                "implied_reloads": card.implied_reloads,
                "max_step_gap_s": card.max_step_gap_s,
            }
            for card in shared
        ],
        "rate_hz": steps.rate_hz,
        "steps": steps.stats.ticks,
        "late_steps": max((card.late_steps for card in shared), default=0),
        "max_step_gap_s": max((card.max_step_gap_s for card in shared), default=0.0),
        "step_us": {
            "p50": _finite(snap.tick_p50_us),
            "p99": _finite(snap.tick_p99_us),
            "max": _finite(snap.tick_max_us),
        },
        "jitter_p99_us": _finite(snap.jitter_p99_us),
        "collisions": contacts.as_dict(),
    }


def _field_summary(
    shared: Sequence[SharedCard],
    steps: _Steps,
    contacts: ContactModel,
    summary_path: str | None,
) -> None:
    """The JSON line on stdout, and in ``summary_path`` (written aside, then renamed)."""
    line = json.dumps({"field": _field_figures(shared, steps, contacts)})
    print(line, flush=True)
    if summary_path is None:
        return
    directory = os.path.dirname(os.path.abspath(summary_path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=".racbot-field-", dir=directory)
        with os.fdopen(fd, "w") as out:
            out.write(line + "\n")
        os.replace(tmp, summary_path)
    except OSError as exc:
        log.error("cannot write the summary to %s: %s", summary_path, exc.strerror or exc)


def _prepare(
    command: str, config_path: str | None, path: str | None
) -> tuple[RacbotdConfig, str] | int:
    """A configuration and its card path, checked as ``racbot-sim card`` checks them before
    anything starts; an exit status after printing the one refusal."""
    from racbotd.config_file import ConfigError, load_config
    from racbotd.paths import sim_card_path

    try:
        config = load_config(config_path)
    except ConfigError as exc:
        print(f"racbot-sim {command}: error: {exc}", file=sys.stderr)
        return 2
    path = path or sim_card_path(config)
    if config.sim.truth_url:
        from sim.truth import parse_truth_url

        try:
            parse_truth_url(config.sim.truth_url)
        except ValueError as exc:
            print(f"racbot-sim {command}: error: sim.truth_url: {exc}", file=sys.stderr)
            return 2
    try:
        pid = _owner(path)  # refused before it logs or asks for real-time priority
    except OSError as exc:
        print(f"racbot-sim {command}: error: {path}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    if pid is not None:
        print(f"racbot-sim {command}: error: {CardBusyError(path, pid)}", file=sys.stderr)
        return 2
    return config, path


def _run(
    command: str,
    scheduling: tuple[Sequence[int], int],
    serve: Callable[[], Coroutine[object, object, int]],
    log_level: str,
) -> int:
    """Log, schedule (CPU affinity away from the control loop, SCHED_FIFO priority), run."""
    from racbotd.cli import setup_logging
    from racbotd.eventloop import loop_factory

    setup_logging(log_level)
    _away_from_the_control_loop(scheduling[0])
    _realtime(scheduling[1])
    factory, _name = loop_factory()
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            return runner.run(serve())
    except CardBusyError as exc:
        print(f"racbot-sim {command}: error: {exc}", file=sys.stderr)
        return 2
    except (_StartError, OSError) as exc:
        print(f"racbot-sim {command}: error: {exc}", file=sys.stderr)
        return 1


def card_command(args: argparse.Namespace) -> int:
    """``racbot-sim card``: run the simulated card until SIGTERM/SIGINT (module docstring)."""
    from racbotd.cli import SINGLE_THREAD_ENV

    for name in SINGLE_THREAD_ENV:
        os.environ.setdefault(name, "1")
    prepared = _prepare("card", args.config, args.path)
    if isinstance(prepared, int):
        return prepared
    config, path = prepared
    scheduling = (config.scheduler.cpu_affinity, config.scheduler.realtime_priority)
    return _run("card", scheduling, lambda: _serve(config, path), args.log_level)


def field_problem(
    config_paths: Sequence[str], cards: Sequence[tuple[RacbotdConfig, str]], walls: bool
) -> str | None:
    """Why these cards (configuration, card path; read from ``config_paths``) cannot share
    one field, in one line; None when they can: rates that differ, a robot id or a card path
    twice, robots starting overlapping each other or (``walls``) a wall."""
    from sim.field import FieldGeometry, start_overlaps

    (config0, _path0), source0 = cards[0], config_paths[0]
    for (config, _path), source in zip(cards, config_paths, strict=True):
        if config.sim.card_rate_hz != config0.sim.card_rate_hz:
            return (
                f"sim.card_rate_hz differs: {config0.sim.card_rate_hz:g} Hz in {source0}, "
                f"{config.sim.card_rate_hz:g} Hz in {source} (one step thread steps them all)"
            )
    ids: dict[int, str] = {}
    paths: dict[str, str] = {}
    for (config, path), source in zip(cards, config_paths, strict=True):
        robot_id = config.robot.id
        if robot_id in ids:
            return f"robot.id {robot_id} twice: in {ids[robot_id]} and in {source}"
        ids[robot_id] = source
        real = os.path.realpath(path)
        if real in paths:
            return f"card path {path} twice: in {paths[real]} and in {source}"
        paths[real] = source
    geometry = FieldGeometry() if walls else FieldGeometry.no_walls()
    starts = [(c.robot.id, c.sim.start_x_m, c.sim.start_y_m) for c, _path in cards]
    reasons = start_overlaps(geometry, starts)
    if reasons:
        more = f" (and {len(reasons) - 1} more)" if len(reasons) > 1 else ""
        return reasons[0] + more
    return None


def field_command(args: argparse.Namespace) -> int:
    """``racbot-sim field``: run N cards in one field until SIGTERM/SIGINT (module
    docstring)."""
    from racbotd.cli import SINGLE_THREAD_ENV
    from sim.field import FieldGeometry

    for name in SINGLE_THREAD_ENV:
        os.environ.setdefault(name, "1")
    cards: list[tuple[RacbotdConfig, str]] = []
    for config_path in args.config:
        prepared = _prepare("field", config_path, None)
        if isinstance(prepared, int):
            return prepared
        cards.append(prepared)
    problem = field_problem(args.config, cards, not args.no_walls)
    if problem is not None:
        print(f"racbot-sim field: error: {problem}", file=sys.stderr)
        return 2
    truth_url = cards[0][0].sim.truth_url if args.truth is None else args.truth
    if truth_url:
        from sim.truth import parse_truth_url

        try:
            parse_truth_url(truth_url)
        except ValueError as exc:
            print(f"racbot-sim field: error: --truth: {exc}", file=sys.stderr)
            return 2
    geometry = FieldGeometry.no_walls() if args.no_walls else FieldGeometry()
    # Off the CPUs of every daemon's control loop; the first configuration's priority.
    loop_cpus = sorted({cpu for c, _p in cards for cpu in c.scheduler.cpu_affinity})
    scheduling = (loop_cpus, cards[0][0].scheduler.realtime_priority)
    return _run(
        "field",
        scheduling,
        lambda: _serve_cards(
            cards, truth_url=truth_url, geometry=geometry, summary_path=args.summary
        ),
        args.log_level,
    )


def add_parser(commands: argparse._SubParsersAction, command: str = "card") -> None:
    """Register ``card`` (or ``field``) on racbot-sim's subcommands (sim/cli.py calls this
    once for each)."""
    if command == "field":
        _add_field_parser(commands)
        return
    card = commands.add_parser(
        "card",
        help="the simulated card: plant + HOSTMOT-4 registers behind a file the daemon maps",
        description="Run the simulated robot (plant and HOSTMOT-4 register model) in this "
        "process on its own clock (sim.card_rate_hz), behind a card file that racbotd maps "
        "like the robot's card (racbotd/fpga/simcard.py); serves the ground truth on "
        "sim.truth_url. Refuses a path a running card owns (exit 2). Stop with Ctrl-C or "
        "SIGTERM (the file is removed).",
    )
    card.add_argument("--config", metavar="PATH", default=None, help="racbotd TOML file")
    card.add_argument(
        "--path",
        metavar="FILE",
        default=None,
        help="the card file (default: sim.card_path, else /dev/shm/racbot-card-<robot.id>)",
    )
    card.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    card.set_defaults(handler=card_command)


def _add_field_parser(commands: argparse._SubParsersAction) -> None:
    field = commands.add_parser(
        "field",
        help="N simulated cards in one field: robots collide with each other and the walls",
        description="Run one simulated card per --config (each on its sim.card_path, with "
        "its robot.id, start pose and seed) on one clock, in one field: after every step the "
        "robots (discs of 0.09 m) collide with each other and with the walls of the SSL "
        "Division B field (sim/field.py); one ground-truth feed carries every robot. Refuses "
        "(exit 2) rates that differ, a robot id or card path twice, a path a running card "
        "owns, robots starting overlapping. Stop with Ctrl-C or SIGTERM: the files are "
        'removed and one JSON line {"field": {...}} goes to stdout (and to --summary).',
    )
    field.add_argument(
        "--config",
        metavar="PATH",
        action="append",
        required=True,
        help="racbotd TOML file of one robot (repeat: one card per file)",
    )
    field.add_argument(
        "--truth",
        metavar="URL",
        default=None,
        help="the ground-truth feed, tcp://HOST:PORT, empty: none (default: the first "
        "configuration's sim.truth_url)",
    )
    field.add_argument(
        "--no-walls", action="store_true", help="no walls: the robots collide only with each other"
    )
    field.add_argument(
        "--summary",
        metavar="FILE",
        default=None,
        help="also write the JSON summary line to FILE at the end (replaced whole)",
    )
    field.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    field.set_defaults(handler=field_command)


# --- helpers for the demo, the tests and the benchmarks ------------------------------------


def _log_tail(log_path: str | None, lines: int = 5) -> str:
    if log_path is None:
        return ""
    try:
        text = Path(log_path).read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return ("; log: " + " | ".join(text[-lines:])) if text else ""


async def spawn_card(
    config_path: str | None,
    card_path: str,
    *,
    log_path: str | None = None,
    timeout_s: float = 15.0,
) -> asyncio.subprocess.Process:
    """Start ``python -m sim.cli card`` on ``card_path`` and wait until it runs (its pid on
    the information page, state running, at least one step). Stop it with
    :func:`sim._procs.stop_process`.

    Output: stdout and stderr to ``log_path`` (appended) when given; else stdout is dropped
    (the ready line only) and stderr is inherited.

    Raises:
        SimCardError: the card exited, or did not run within ``timeout_s`` (then it is killed);
            the message carries the exit status and the end of its log.
    """
    args = ["card", "--path", card_path]
    if config_path is not None:
        args += ["--config", config_path]
    what = f"the simulated card for {card_path}"
    return await _spawn(args, [card_path], what, log_path, timeout_s)


async def spawn_field(
    config_paths: Sequence[str],
    *,
    truth_url: str | None = None,
    walls: bool = True,
    log_path: str | None = None,
    summary_path: str | None = None,
    timeout_s: float = 20.0,
) -> asyncio.subprocess.Process:
    """Start ``python -m sim.cli field`` with one card per configuration of
    ``config_paths`` and wait until every card file runs (as :func:`spawn_card`).
    ``truth_url``: ``--truth`` (None: the first configuration's); ``walls`` False:
    ``--no-walls``. Stop it with :func:`sim._procs.stop_process`.

    Output: as :func:`spawn_card`. The final summary: ``summary_path`` (``--summary``) holds
    it once the process has exited (:func:`read_field_summary`); it is also the last
    stdout line, in ``log_path`` when given.

    Raises:
        SimCardError: a configuration cannot be read (nothing started), the field exited,
            or did not run within ``timeout_s`` (then it is killed); the message carries the
            exit status and the end of its log.
    """
    from racbotd.config_file import ConfigError, load_config
    from racbotd.paths import sim_card_path

    card_paths = []
    for config_path in config_paths:
        try:
            card_paths.append(sim_card_path(load_config(config_path)))
        except ConfigError as exc:
            raise SimCardError(str(exc).replace("\n", ";")) from None
    args = ["field"]
    for config_path in config_paths:
        args += ["--config", config_path]
    if truth_url is not None:
        args += ["--truth", truth_url]
    if not walls:
        args.append("--no-walls")
    if summary_path is not None:
        args += ["--summary", summary_path]
    what = f"the simulated field ({', '.join(card_paths)})"
    return await _spawn(args, card_paths, what, log_path, timeout_s)


def read_field_summary(summary_path: str) -> dict[str, object]:
    """The ``field`` object a stopped ``racbot-sim field --summary FILE`` wrote.

    Raises:
        SimCardError: no summary there (the field did not end cleanly), or not one.
    """
    try:
        document = json.loads(Path(summary_path).read_text())
        summary = document["field"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SimCardError(f"no field summary in {summary_path}: {exc}") from None
    if not isinstance(summary, dict):
        raise SimCardError(f"no field summary in {summary_path}: not an object")
    return summary


async def _spawn(
    args: list[str],
    card_paths: Sequence[str],
    what: str,
    log_path: str | None,
    timeout_s: float,
) -> asyncio.subprocess.Process:
    """Start ``python -m sim.cli ARGS`` and wait until every one of ``card_paths`` runs
    (this process's pid on its information page, state running, a step made)."""
    from sim._procs import child_env

    log_file = open(log_path, "ab") if log_path is not None else None  # noqa: SIM115
    try:
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "sim.cli",
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=log_file if log_file is not None else asyncio.subprocess.DEVNULL,
            stderr=log_file,
            env=child_env(),
        )
    finally:
        if log_file is not None:
            log_file.close()
    deadline = time.monotonic() + timeout_s
    waiting = list(card_paths)
    try:
        while True:
            if process.returncode is not None:
                raise SimCardError(
                    f"{what} exited with status {process.returncode} before it ran"
                    f"{_log_tail(log_path)}"
                )
            while waiting:
                with contextlib.suppress(SimCardError), SimCardFile(waiting[0]) as card:
                    info = card.info()
                    if info.pid == process.pid and info.running and info.steps > 0:
                        waiting.pop(0)
                        continue
                break
            if not waiting:
                return process
            if time.monotonic() > deadline:
                raise SimCardError(
                    f"{what} did not run within {timeout_s:g} s (killed){_log_tail(log_path)}"
                )
            await asyncio.sleep(0.02)
    except BaseException:
        if process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(5.0):
                    await process.wait()
        raise
