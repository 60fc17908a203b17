"""``python -m racbotd.realtime --fd N``: the control loop's process (racbotd starts it)."""

import sys

from racbotd.realtime.process import main

sys.exit(main())
