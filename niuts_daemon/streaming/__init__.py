"""The OpenIGTLink server for 3D Slicer: ``python -m niuts_daemon.streaming --board FILE``,
started by the service (``[streaming] enabled = true``), in its own process."""
