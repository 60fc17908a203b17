"""``python -m racbotd.ctl``: racbotctl without its installed script."""

from racbotd.ctl import main

raise SystemExit(main())
