"""Deprecated: ``reliefops.cli`` moved to :mod:`reliefops.app.cli`.

This alias re-exports the public names of :mod:`reliefops.app.cli` and warns
(``DeprecationWarning``) on import; it is kept for one release and then removed.  Import
from ``reliefops.app.cli`` instead.
"""

from __future__ import annotations

import warnings

from reliefops.app import cli as _moved
from reliefops.app.cli import (  # noqa: F401  (re-exported)
    build_parser,
    main,
)

__all__ = list(_moved.__all__)

warnings.warn("reliefops.cli is deprecated and will be removed in the next release: it moved "
              "to reliefops.app.cli (import from there)", DeprecationWarning, stacklevel=2)


def __getattr__(name: str):
    # The moved module's other public names (not in its __all__), e.g. EXIT_USAGE.
    if name.startswith("_"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(_moved, name)


if __name__ == "__main__":  # pragma: no cover - ``python -m reliefops.cli``, as before
    import sys

    sys.exit(main())
