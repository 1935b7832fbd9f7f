"""Calibration: the image-to-robot chain (breast paper eq. 5-7) measured, not typed in.

Pure computation: N-wire probe calibration (:mod:`.fcal`), hand-eye calibration, pixel spacing,
and the chain as a versioned artefact the daemon checks before arming.
"""
