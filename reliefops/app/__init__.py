"""The application layer: the ``reliefops`` command line (:mod:`reliefops.app.cli`), scene
files (:mod:`reliefops.app.scene`), dataset rendering (:mod:`reliefops.app.dataset`) and the
built-in demo scene (:mod:`reliefops.app.demo`).

It sits on top of the library (types, ops, engines, render, objects, io) and imports from it;
nothing in the library imports from here.  Within the layer: ``cli`` uses ``scene``,
``dataset`` and ``demo``, ``dataset`` uses ``scene`` (its parsing and validation) and
``demo``, ``scene`` uses ``demo`` (its ``builtin = "demo"`` assets), ``demo`` uses none.
This package's ``__init__`` imports none of them, so ``import reliefops.app.demo`` does not
load the command line.
"""
