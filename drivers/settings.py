"""The base of every backend's configuration model (pydantic, no vendor library).

Each backend's model sits beside the backend, in a module that imports nothing but pydantic,
so that composing the daemon's configuration never loads a vendor library: a backend is
imported only when a configuration names it (:mod:`drivers.registry`).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Model(BaseModel):
    """Base of all configuration models: frozen, strict about unknown keys."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)
