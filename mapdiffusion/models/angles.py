"""Planar angle helpers (radians), as QCNet's ``utils.geometry`` defines them.

Defined in :mod:`mapdiffusion.models.qcnet_fields` with the rest of QCNet's map graph; this module
keeps the names importable from where they used to live.
"""

from __future__ import annotations

from mapdiffusion.models.qcnet_fields import angle_between_2d_vectors, wrap_angle

__all__ = ["angle_between_2d_vectors", "wrap_angle"]
