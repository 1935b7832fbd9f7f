"""Device drivers: one Protocol per kind of device (:mod:`drivers.base`), backends side by side.

Backends are chosen by name in the configuration and imported lazily through
:func:`drivers.registry.create`, so a machine without a vendor library still runs the rest.
"""
