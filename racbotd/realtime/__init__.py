"""The hard real-time side of racbotd: the control loop in a process of its own.

The paper's second part asks that hard tasks meet their deadlines while soft tasks get fast
average response times. In Python that means two processes (one GIL each): this package is
the hard one. Per tick it latches and reads the counters, does the odometry, samples the
plan in force, runs the kinematic law, the adaptive dynamics and the motor block, writes
PWM, reloads the card's watchdog and exchanges fixed, bounded records with the soft side
(the asyncio daemon: links, codec, planner, EKF, Telemetry, recorder). Nothing else: no
sockets to peers, no pydantic, no logging, no file I/O, no EKF.

- :mod:`racbotd.realtime.core`: :class:`~racbotd.realtime.core.HardCore`, the sans-IO tick
  (time and card as arguments) that the daemon, the lock-step simulator, the scenarios, the
  bench and replay all run;
- :mod:`racbotd.realtime.records`: the records on the channel between the two sides;
- :mod:`racbotd.realtime.odometry`: odometry in the ``odom`` frame composed with the soft
  side's ``map <- odom`` correction (REP-105);
- :mod:`racbotd.realtime.params`: the validated configuration as plain read-only values;
- :mod:`racbotd.realtime.process`: the process itself (epoll on the timer and the channel,
  SCHED_FIFO, mlockall, CPU affinity), ``python -m racbotd.realtime``.

Import-light on purpose: nothing here may import pydantic, numpy, filterpy, protocol,
asyncio or logging (a test checks the process's modules).
"""
