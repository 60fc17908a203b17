"""Bring-up of a robot: ``racbotd hw-check`` (HARDWARE.md, "Bring-up: `racbotd hw-check`").

- :mod:`racbotd.bringup.verdicts`: the checks' judgement, pure (measured figures in,
  PASS/FAIL/SKIP, the figure and the config field to change out);
- :mod:`racbotd.bringup.observers`: who tells a wheel's true turning sense when its encoder
  cannot (the operator, the simulated card's page, nobody);
- :mod:`racbotd.bringup.hwcheck`: the shell: refusal, register I/O, pulses, the report.
"""
