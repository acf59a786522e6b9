"""Build a ``Policy`` by backend name, so services pick their policy from config, not from imports.

Backends are registered lazily (import path strings) so that asking for one backend never imports
another's heavy dependencies. Other packages add theirs with ``register_backend``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from services.policy.interface import Policy

# name -> "module:callable"; the callable is called as fn(path, **kw) and returns a Policy.
_BACKENDS: dict[str, str | Callable[..., Policy]] = {
    "diffusion": "services.policy.diffusion.checkpoint:load_checkpoint",
}


def register_backend(name: str, loader: str | Callable[..., Policy], *, replace: bool = False) -> None:
    """Add a backend: ``loader`` is ``fn(path, **kw) -> Policy`` or a ``"module:attr"`` string to it."""
    if name in _BACKENDS and not replace:
        raise ValueError(f"policy backend {name!r} already registered")
    _BACKENDS[name] = loader


def get_backend(name: str) -> str | Callable[..., Policy] | None:
    """The registered loader (string or callable) for ``name``, or None."""
    return _BACKENDS.get(name)


def available_backends() -> list[str]:
    return sorted(_BACKENDS)


def _resolve(loader: str | Callable[..., Policy]) -> Callable[..., Policy]:
    if callable(loader):
        return loader
    module, _, attr = loader.partition(":")
    return getattr(importlib.import_module(module), attr)


def make_policy(backend: str, path: str | None = None, **kw: Any) -> Policy:
    """``make_policy("diffusion", "ckpt/dir", device="cpu", num_inference_steps=16)``.

    For "diffusion", ``path`` is a checkpoint directory (``model.safetensors`` + ``config.json``) and
    ``kw`` takes ``device`` plus sampler overrides (``num_inference_steps``, ``inference``,
    ``timestep_spacing``).
    """
    try:
        loader = _BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown policy backend {backend!r}; available: {available_backends()}") from None
    if backend == "diffusion" and path is None:
        raise ValueError("the diffusion backend needs a checkpoint directory (path)")
    return _resolve(loader)(path, **kw)
