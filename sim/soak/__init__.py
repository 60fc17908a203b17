"""``racbot-sim soak``: the live stack under a random command stream and injected faults.

Runs, on free loopback ports and a private temporary directory, the processes of
``racbot-sim demo`` (sim/live_demo.py): the simulated card (``racbot-sim card``: the plant
and the register model behind the card file the daemon maps, serving the truth feed; started
first, stopped last), the fake vision photographing the card's truth feed, ``racbotd`` on
the sim backend (its soft process and its control loop; default configuration but for the
ports, the control socket, the card file, a 5 s statistics window, and the flight recorder
writing into the run's directory with a 64 MiB budget, so that a long soak rotates and
deletes its files), and, in this process, the project's fake brain
(:class:`sim.brain_service.BrainService` on the brain library, on an empty scenario: every
brain command comes from the soak's stream, sent only while the daemon reports its brain
link up; :mod:`sim.soak.brain`). For ``--minutes`` it drives them with a seeded random
stream and seeded faults:

- **brain**: setVelocity streams at 20 Hz for 1-4 s (turned back towards the origin when the
  robot is more than 0.8 m out), setTrajectory, setPoint, Halt, Kick, StatusRequest;
- **control** (a :class:`~racbotd.control_client.ControlClient`): a StatusRequest every
  :data:`~sim.soak.plan.STATS_PERIOD_S` (the loop statistics) and, every 1.5-5 s, a StatusRequest,
  setPoint, a short setVelocity burst, a Kick or a Halt (an operator Halt latches: the
  brain's motion commands are refused until a control command releases it, which the stream
  sends 0.5-2 s later);
- **faults**, one after the other from the warm-up to :data:`SETTLE_S` before the end, one
  per ``--fault-every`` seconds on average (at most :data:`MAX_FAULTS`), cycling through
  :data:`FAULT_KINDS`: vision restart (down 0.2-2 s), vision freeze (SIGSTOP 0.5-2 s: no
  frames, the connection open, stale frames after SIGCONT), vision clock jump (the camera
  restarted with ``--clock-offset-s`` 0.5-3 s either way, restored after 2-5 s: the fake
  vision cannot jump within a run), brain disconnect/reconnect (the brain stopped after
  1 s without commands, a new one started after 0.2-2 s), and a hostile extra connection on
  the control socket (:data:`HOSTILE_KINDS`: garbage, a 4 GiB length prefix, bad Hellos,
  an unknown type, a NaN speed, 1000 waypoints, a truncated frame then silence, silence);
  plus camera **blackouts** (``--blackout``, 0.5-3 s, one per three fault periods), run by
  the cameras on their own schedule (so they may overlap a fault); the first camera starts
  before the soak's clock and has none.

Then the checks (each in the JSON under ``checks`` with its figures; exit status 1 if one
fails, ``passed`` null = not measurable in so short a run):

- ``no_crash``: every process alive until this process stopped it, every exit code 0 (the
  restarted cameras' too).
- ``rss_drift``: the VmRSS (/proc/PID/status) of the daemon's soft process and of its control
  loop, each, every :data:`~sim.soak.plan.RSS_PERIOD_S` (1 s for
  runs under a minute). Warm-up = the first 20 % or 30 s, whichever is less (start-up
  allocations, first reconnections, the estimator's history and the statistics ring
  filling). Drift = median of the last k samples - median of the first k after the
  warm-up, k = a fifth of them (at least 3): the medians ignore a sample taken while a
  fault's burst was being handled, which a fitted slope would not, and a leak still shows
  as a difference of the two ends; the least-squares slope [MiB/h] is reported beside it.
  Limit :data:`~sim.soak.report.RSS_DRIFT_LIMIT_MB` MiB.
- ``loop``: the daemon's 1 kHz control loop against the bench's floor (:mod:`sim.floor`: a
  bare timerfd loop in a process of its own under the control loop's own scheduling code,
  SCHED_FIFO at ``scheduler.realtime_priority``, mlockall, PM QoS) run with the card
  running just before the stack and just after it; the larger of the two floors is the
  reference (the machine's state changes during a long run). From the periodic Status polls
  (the daemon's statistics window is one poll period, windows wholly after the warm-up):
  ``overruns``: missed-tick fraction after the warm-up (Status ``loop.overruns``) <= the
  floor's + 0.1 %; ``tick_p99``: median window ``tick_p99_us`` (the control loop's own tick
  duration, Status counters) <= :data:`~sim.soak.report.TICK_P99_LIMIT_US`. Medians over
  windows, not the worst one: a fault's reconnection may cost a window; the worst window,
  both floors and the median window jitter p99 against 1.5 x the floor p99 (the bench's
  jitter rule, reported only) are beside them.
- ``commands_answered``: per source, every command got its Ack or Error (a Status for a
  StatusRequest) within :data:`~sim.soak.plan.REPLY_TIMEOUT_S`: answered == sent, nothing
  unanswered or pending at the end; for the brain also sent == commands the stream wrote +
  commands it re-sent because Telemetry showed a fault (summed over the brain instances'
  summaries).
- ``recovered``: after the last fault and :data:`SETTLE_S`, the daemon is localised, both
  links are up and its mode is not ``fault``.

Reported beside the checks: ``card`` (the simulated card over the soak: watchdog trips, each
a control loop silent for ``fpga.watchdog_timeout_us`` so the card cut the PWM, late steps,
its longest step gap), the brain's re-sent commands and the Telemetry that showed a fault.

Everything binds or connects to 127.0.0.1 (and the Unix control socket) only; every child
is stopped on the way out, also on an error or Ctrl-C.

The modules, one concern each: :mod:`~sim.soak.plan` (timing and the seeded fault plan),
:mod:`~sim.soak.processes` (the children), :mod:`~sim.soak.commands` (the random command
streams), :mod:`~sim.soak.brain` (the brain side), :mod:`~sim.soak.control` (the control
connection and what the soak knows of the daemon), :mod:`~sim.soak.attacks` (the hostile
connections), :mod:`~sim.soak.report` (the checks, a pure function of what a run observed)
and :mod:`~sim.soak.run` (one run, start to stop).
"""

from sim.soak.attacks import HOSTILE_KINDS
from sim.soak.plan import FAULT_KINDS, MAX_FAULTS, SETTLE_S, Fault, Plan, plan_faults
from sim.soak.processes import SoakError
from sim.soak.report import Observations, build_report, format_report
from sim.soak.run import run_soak

__all__ = [
    "FAULT_KINDS",
    "HOSTILE_KINDS",
    "MAX_FAULTS",
    "SETTLE_S",
    "Fault",
    "Observations",
    "Plan",
    "SoakError",
    "build_report",
    "format_report",
    "plan_faults",
    "run_soak",
]
