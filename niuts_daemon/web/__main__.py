"""``python -m niuts_daemon.web --board FILE [--host H] [--port P] [--socket PATH --group G]``."""

import sys

from niuts_daemon.web.server import main

sys.exit(main())
