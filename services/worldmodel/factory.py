"""Build a ``WorldModel`` from ``settings.worldmodel``, so services pick their world model from config.

Backends are registered lazily (``"module:attr"`` strings, or callables), as in
``services/policy/factory.py``: asking for one backend never imports another's heavy dependencies. A
loader is called as ``fn(settings: WorldModelSettings, **kw)`` and returns a ``WorldModel``.

The action-conditioned HunyuanVideo-1.5 backend registers itself here as ``"hunyuan"`` when it lands
(``register_backend("hunyuan", "services.worldmodel.hunyuan...:load")``); until then only ``"sim"`` exists.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from services.common.settings import WorldModelSettings
from services.worldmodel.interface import WorldModel

Loader = Callable[..., WorldModel]


def _load_sim(settings: WorldModelSettings, **kw: Any) -> WorldModel:
    """The simulator as the world model: ``workers`` processes (0 = one dedicated thread in process)."""
    from services.worldmodel.sim import SimWorldModel

    return SimWorldModel(camera=settings.camera, size=settings.image_size, workers=settings.workers, **kw)


_BACKENDS: dict[str, str | Loader] = {
    "sim": _load_sim,
}


def register_backend(name: str, loader: str | Loader, *, replace: bool = False) -> None:
    """Add a backend: ``loader`` is ``fn(settings, **kw) -> WorldModel`` or a ``"module:attr"`` string."""
    if name in _BACKENDS and not replace:
        raise ValueError(f"world model backend {name!r} already registered")
    _BACKENDS[name] = loader


def available_backends() -> list[str]:
    return sorted(_BACKENDS)


def get_backend(name: str) -> str | Loader | None:
    """The registered loader (string or callable) for ``name``, or None: lets an app builder forward a
    backend registered in its own process to the replicas that build the model."""
    return _BACKENDS.get(name)


def resolve_loader(loader: str | Loader) -> Loader:
    if callable(loader):
        return loader
    module, _, attr = loader.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def make_worldmodel(settings: WorldModelSettings, **kw: Any) -> WorldModel:
    """``make_worldmodel(settings.worldmodel)``; ``kw`` goes to the backend's loader."""
    try:
        loader = _BACKENDS[settings.backend]
    except KeyError:
        raise ValueError(
            f"unknown world model backend {settings.backend!r}; available: {available_backends()}"
        ) from None
    return resolve_loader(loader)(settings, **kw)
