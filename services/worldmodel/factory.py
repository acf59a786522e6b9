"""Build a ``WorldModel`` from ``settings.worldmodel``, so services pick their world model from config.

Backends are registered lazily (``"module:attr"`` strings, or callables), as in
``services/policy/factory.py``: asking for one backend never imports another's heavy dependencies. A
loader is called as ``fn(settings: WorldModelSettings, **kw)`` and returns a ``WorldModel``.

Built in: ``"sim"`` (the simulator renders each candidate's terminal frame), ``"framepred"`` (the CPU
frame predictor learned from pixels, ``services/worldmodel/framepred/``) and ``"hunyuan"`` (the
action-conditioned HunyuanVideo-1.5 model, ``services/worldmodel/hunyuan/backend.py``). Others register
theirs (the load test its ``"latency"`` model, ``services/loadtest/latency.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from typing import Any

from services.common.capabilities import WorldModel
from services.common.registry import Registry
from services.common.settings import Settings, WorldModelSettings

Loader = Callable[..., WorldModel]
PLUGINS = "robocritic.worldmodels"  # entry-point group of plug-in world models: name = "module:loader"


def _load_sim(settings: WorldModelSettings, **kw: Any) -> WorldModel:
    """The simulator as the world model: ``workers`` processes (0 = one dedicated thread in process)."""
    from services.worldmodel.sim import SimWorldModel

    return SimWorldModel(camera=settings.camera, size=settings.image_size, workers=settings.workers, **kw)


_REGISTRY = Registry(
    "world model",
    {
        "sim": _load_sim,
        "hunyuan": "services.worldmodel.hunyuan.backend:load",
        "framepred": "services.worldmodel.framepred.backend:load",
    },
    group=PLUGINS,
)


# Plain functions, not bound methods of _REGISTRY: Serve pickles deployment classes by value, and a bound
# method would carry a copy of the registry into the replica instead of naming this module's.
def register_backend(name: str, loader: str | Loader, *, replace: bool = False) -> None:
    _REGISTRY.register(name, loader, replace=replace)


def get_backend(name: str) -> str | Loader | None:
    return _REGISTRY.get(name)


def available_backends() -> list[str]:
    return _REGISTRY.names()


def make_worldmodel(settings: WorldModelSettings, **kw: Any) -> WorldModel:
    """``make_worldmodel(settings.worldmodel)``; ``kw`` goes to the backend's loader."""
    return _REGISTRY.load(settings.backend)(settings, **kw)


def steering_defaults(backend: str, path: str = "", given: Collection[str] = ()) -> dict[str, Any]:
    """The steering options a world model's folder says it steers best with (``framepred``'s
    ``steer_samples``), less those in ``given`` (set explicitly: config, environment, ``--set``), for the
    commands that pick the world model of a run; {} when it says none."""
    if backend != "framepred":
        return {}
    from services.worldmodel.framepred.backend import DEFAULT_PATH
    from services.worldmodel.framepred.config import FramePredConfig, is_framepred_folder

    folder = path or DEFAULT_PATH
    if not is_framepred_folder(folder):
        return {}
    n = FramePredConfig.load(folder).steer_samples
    return {"num_samples": n} if n > 0 and "num_samples" not in given else {}


def with_steering_defaults(settings: Settings) -> tuple[Settings, dict[str, Any]]:
    """``settings`` with its world model's own steering defaults (:func:`steering_defaults`) applied, and
    what was applied: every command that serves or runs a learned world model steers it the same way."""
    wm, st = settings.worldmodel, settings.steering
    own = steering_defaults(wm.backend, wm.path, st.model_fields_set)
    if not own:
        return settings, {}
    return settings.model_copy(update={"steering": st.model_copy(update=own)}), own
