"""Build a ``Critic`` by backend name, so services pick their critic from config, not from imports.

Backends are registered lazily (``"module:attr"`` strings; ``attr`` may be dotted, e.g.
``Class.classmethod``) so that asking for one backend never imports another's heavy dependencies.
Other packages (and tests) add theirs with ``register_backend``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from services.critic.interface import Critic

Loader = Callable[..., Critic]

# name -> "module:attr"; the callable is called as fn(path, **kw) and returns a Critic.
_BACKENDS: dict[str, str | Loader] = {
    # The paper's critic: a (fine-tuned) Qwen2.5-VL checkpoint directory (or a LoRA adapter directory).
    "vlm": "services.critic.vlm.critic:VLMCritic.from_pretrained",
    # The small CPU critic trained on the policy's own rollouts (safetensors + config.json).
    "compact": "services.critic.compact:CompactCritic.load",
}


def register_backend(name: str, loader: str | Loader, *, replace: bool = False) -> None:
    """Add a backend: ``loader`` is ``fn(path, **kw) -> Critic`` or a ``"module:attr"`` string to it."""
    if name in _BACKENDS and not replace:
        raise ValueError(f"critic backend {name!r} already registered")
    _BACKENDS[name] = loader


def available_backends() -> list[str]:
    return sorted(_BACKENDS)


def get_backend(name: str) -> str | Loader | None:
    """The registered loader (string or callable) for ``name``, or None."""
    return _BACKENDS.get(name)


def resolve_loader(loader: str | Loader) -> Loader:
    if callable(loader):
        return loader
    module, _, attr = loader.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def make_critic(backend: str, path: str | None = None, **kw: Any) -> Critic:
    """``make_critic("vlm", "ckpt/dir", device="cpu")`` / ``make_critic("compact", "ckpt/dir")``.

    For "vlm", ``kw`` goes to ``VLMCritic.from_pretrained`` (``device``, ``dtype``,
    ``attn_implementation``, ``max_pairs_per_forward``, ...); "compact" takes none.
    """
    try:
        loader = _BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown critic backend {backend!r}; available: {available_backends()}") from None
    if backend in ("vlm", "compact") and not path:
        raise ValueError(f"the {backend} critic backend needs a checkpoint directory (path)")
    return resolve_loader(loader)(path, **kw)
