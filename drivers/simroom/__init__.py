"""The simulated treatment room: patient, scanner, robot axes and HIFU output in one process.

The room runs as its own process (pure-Python and numpy work stays off the daemon's GIL) and
talks to the daemon over a Unix stream socket with the framing of :mod:`drivers.simroom.wire`.
The daemon's ``sim`` backends (:mod:`drivers.imaging.sim`, :mod:`drivers.motion.sim`,
:mod:`drivers.power.sim`, :mod:`drivers.focus.sim`) share one :class:`~drivers.simroom.link.RoomLink`.
"""
