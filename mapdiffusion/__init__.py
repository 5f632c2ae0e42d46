"""mapdiffusion: truncated diffusion that refines online HD-map elements.

Axis glossary, used everywhere in the package:

* map elements are ``(B, N, P, D)``: batch, elements (polylines), points per element, and
  coordinate or feature dimensions;
* masks are ``(B, N)`` for elements and ``(B, N, P)`` for points, with ``True`` meaning valid;
* condition tokens (e.g. agent histories) are ``(B, M, C)`` with a ``(B, M)`` mask;
* ``t`` is always the diffusion step, an integer in ``[0, T]`` where ``0`` is the clean sample.
"""

from mapdiffusion._version import __version__

__all__ = ["__version__"]
