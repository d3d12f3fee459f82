"""Deprecated: ``reliefops.scene`` moved to :mod:`reliefops.app.scene`.

This alias re-exports the public names of :mod:`reliefops.app.scene` and warns
(``DeprecationWarning``) on import; it is kept for one release and then removed.  Import
from ``reliefops.app.scene`` instead.
"""

from __future__ import annotations

import warnings

from reliefops.app import scene as _moved
from reliefops.app.scene import (  # noqa: F401  (re-exported)
    Scene,
    SceneError,
    SceneSpec,
    load_scene,
    parse_scene,
    render_scene,
)

__all__ = list(_moved.__all__)

warnings.warn("reliefops.scene is deprecated and will be removed in the next release: it moved "
              "to reliefops.app.scene (import from there)", DeprecationWarning, stacklevel=2)


def __getattr__(name: str):
    # The moved module's other public names (not in its __all__), e.g. ReliefSpec or FORMATS.
    if name.startswith("_"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(_moved, name)
