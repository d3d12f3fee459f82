"""Cube maps: direction <-> face lookup, seamless bilinear and filtered (mip-mapped, glossy)
sampling, layouts, reflection.

The op reference of the cube-map maths. It is implemented in :mod:`reliefops._cubemap`
(see its ``Convention:`` block) and :mod:`reliefops._cubemip` (the filtered lookups), below
:mod:`reliefops.types`, so that :class:`reliefops.CubeMap`'s methods use it without an
import running back up the layers; this module is its public name.
"""

from reliefops import _cubemap, _cubemip
from reliefops._cubemap import *  # noqa: F403  (this module's public names)
from reliefops._cubemip import *  # noqa: F403  (the filtered lookups)

__all__ = [*_cubemap.__all__, *_cubemip.__all__]
