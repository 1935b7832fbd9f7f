"""NIUTS controller daemon: ultrasound-guided HIFU tracking, servo and safety.

Data flows one way through small pure stages (see :mod:`niuts_daemon.stages`):
frames -> track -> target and servo error in robot coordinates -> joint setpoints
and power level -> safety verdict -> device writes. Only :mod:`niuts_daemon.cycle`
does I/O.
"""

__version__ = "0.1.0"
