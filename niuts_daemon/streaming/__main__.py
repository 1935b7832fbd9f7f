"""``python -m niuts_daemon.streaming --board FILE [--host H] [--port P]``."""

import sys

from niuts_daemon.streaming.server import main

sys.exit(main())
