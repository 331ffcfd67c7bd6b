"""Optional peers (planners no one here wrote), registered explicitly by the harness.

Importing ``compare`` or a peer module registers nothing: ``python -m compare.run`` (and any script
that wants the peers) calls :func:`register_peers`, which adds each peer whose dependencies import
to ``dnfomp_nlp.registry.METHODS``. A peer module exposes ``register() -> bool`` (idempotent; True
when its method is registered). A peer whose module or dependency is missing is skipped, and
:data:`OPTIONAL_METHODS` tells the user how to install it.
"""

from __future__ import annotations

import importlib

#: peer module (under ``compare``) -> the method names it registers
PEER_MODULES: dict[str, tuple[str, ...]] = {
    "peers_ompl": ("ompl",),
    "peers_reactive": ("reactive",),
}

#: method -> how to get it when it is not registered
OPTIONAL_METHODS: dict[str, str] = {
    "ompl": "the method 'ompl' needs the OMPL bindings: pip install '.[peers]' (PyPI ompl 2.x)",
    "reactive": "the method 'reactive' needs the CommonRoad reactive planner: see compare/peers_reactive.py",
}


def register_peers() -> list[str]:
    """Register every optional peer whose dependencies import; returns the peer methods now registered.

    Idempotent (a second call registers nothing new). A peer module that is absent, or whose
    ``register`` is missing or raises ImportError (its dependency is not installed), is skipped.
    """
    importlib.import_module("dnfomp_nlp.planning")  # the built-in methods first (they register on import)
    from dnfomp_nlp.registry import METHODS

    for module_name in PEER_MODULES:
        try:
            module = importlib.import_module(f"compare.{module_name}")
            register = module.register
        except (ImportError, AttributeError):
            continue
        try:
            register()
        except ImportError:
            continue
    return [m for names in PEER_MODULES.values() for m in names if m in METHODS]
