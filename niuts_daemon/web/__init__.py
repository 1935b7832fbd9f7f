"""The read-only live page: ``python -m niuts_daemon.web --board FILE``, started by the service
(``[web] enabled = true``), in its own process."""
