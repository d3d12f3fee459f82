"""Deprecated: ``reliefops.demo`` moved to :mod:`reliefops.app.demo`.

This alias re-exports the public names of :mod:`reliefops.app.demo` and warns
(``DeprecationWarning``) on import; it is kept for one release and then removed.  Import
from ``reliefops.app.demo`` instead.
"""

from __future__ import annotations

import warnings

from reliefops.app import demo as _moved
from reliefops.app.demo import (  # noqa: F401  (re-exported)
    UP,
    demo_environment,
    demo_frame,
    demo_lights,
    demo_object,
    demo_texture,
    environment_background,
    intrinsics,
    orbit_cameras,
    run_demo,
    sky,
)

__all__ = list(_moved.__all__)

warnings.warn("reliefops.demo is deprecated and will be removed in the next release: it moved "
              "to reliefops.app.demo (import from there)", DeprecationWarning, stacklevel=2)


def __getattr__(name: str):
    # The moved module's other public names (not in its __all__), e.g. demo_lights.
    if name.startswith("_"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(_moved, name)
