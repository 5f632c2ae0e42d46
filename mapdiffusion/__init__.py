"""mapdiffusion: truncated diffusion that refines online HD-map elements for trajectory predictors.

Axis glossary, used everywhere in the package:

* map elements are ``(B, N, P, D)``: batch, elements (polylines), points per element, and
  coordinate or feature channels;
* masks are ``(B, N)`` for elements and ``(B, N, P)`` for points, with ``True`` meaning valid;
* condition tokens (e.g. agent histories) are ``(B, M, C)`` with a ``(B, M)`` mask;
* ``t`` is always the diffusion step, an integer in ``[0, T]`` where ``0`` is the clean sample.

Ordered axes (P) may be convolved and position-encoded; unordered ones (N, M, graph edges) only
see permutation-equivariant operations.
"""

from mapdiffusion._version import __version__
from mapdiffusion.codecs import FeatureCodec, cartesian, polar, vectornet
from mapdiffusion.config import MapDiffusionConfig, ScheduleConfig
from mapdiffusion.denoisers import DenoiserConfig, TrustConfig
from mapdiffusion.diffusion import MapDiffusion, RefineOutput, SampleOutput

__all__ = [
    "DenoiserConfig",
    "FeatureCodec",
    "MapDiffusion",
    "MapDiffusionConfig",
    "RefineOutput",
    "SampleOutput",
    "ScheduleConfig",
    "TrustConfig",
    "__version__",
    "cartesian",
    "polar",
    "vectornet",
]
