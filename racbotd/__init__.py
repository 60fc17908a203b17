"""racbotd: the motion-control service of a differential-drive soccer robot.

The package holds the daemon (asyncio shell), its pure control core and estimator, and the
HOSTMOT-4 FPGA driver. The wire format it speaks lives in the sibling package ``protocol``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("racbotd")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
