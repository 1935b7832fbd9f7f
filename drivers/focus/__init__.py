"""focus devices: the Protocol is in :mod:`drivers.base`; one module per backend."""
