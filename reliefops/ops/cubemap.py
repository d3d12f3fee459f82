"""Cube maps: direction <-> face lookup, seamless bilinear sampling, layouts, reflection.

The op reference of the cube-map maths. It is implemented in :mod:`reliefops._cubemap`
(see its ``Convention:`` block), below :mod:`reliefops.types`, so that
:class:`reliefops.CubeMap`'s methods use it without an import running back up the layers;
this module is its public name.
"""

from reliefops._cubemap import *  # noqa: F403  (this module's public names)
from reliefops._cubemap import __all__  # noqa: F401
