"""A named registry of lazily imported backend loaders, shared by the policy, world model and critic
factories: services pick a backend by name from config, and asking for one never imports another's heavy
dependencies (loaders are ``"module:attr"`` strings, ``attr`` possibly dotted like ``Class.load``)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

Loader = Callable[..., Any]


class Registry:
    def __init__(self, kind: str, backends: dict[str, str | Loader]) -> None:
        self.kind = kind
        self.backends: dict[str, str | Loader] = dict(backends)

    def register(self, name: str, loader: str | Loader, *, replace: bool = False) -> None:
        if name in self.backends and not replace:
            raise ValueError(f"{self.kind} backend {name!r} already registered")
        self.backends[name] = loader

    def get(self, name: str) -> str | Loader | None:
        """The registered loader (string or callable), or None: lets an app builder forward a backend
        registered in its own process to the replicas that build the model."""
        return self.backends.get(name)

    def names(self) -> list[str]:
        return sorted(self.backends)

    def load(self, name: str) -> Loader:
        """The loader for ``name``, imported now; an unknown name is a ValueError listing the known ones."""
        try:
            loader = self.backends[name]
        except KeyError:
            raise ValueError(f"unknown {self.kind} backend {name!r}; available: {self.names()}") from None
        return resolve(loader)


def resolve(loader: str | Loader) -> Loader:
    if callable(loader):
        return loader
    module, _, attr = loader.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj
