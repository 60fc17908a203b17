"""racbotd: the motion-control service of a differential-drive soccer robot.

The package holds the daemon (asyncio shell), its pure control core and estimator, and the
HOSTMOT-4 FPGA driver. The wire format it speaks lives in the sibling package ``protocol``.
"""

__version__ = "0.1.0"
"""The one place the version is written (pyproject.toml reads it from here). A constant, not
``importlib.metadata.version``: that import and lookup cost both processes ~50 ms of start-up."""
