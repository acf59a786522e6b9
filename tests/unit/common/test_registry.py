import pytest

from services.common.registry import Registry, resolve


def test_register_get_load_and_errors():
    reg = Registry("thing", {"json": "json:dumps", "nested": "services.common.registry:Registry.names"})
    assert reg.names() == ["json", "nested"]
    assert reg.load("json")([1]) == "[1]"
    assert reg.load("nested") is Registry.names  # dotted attribute paths resolve
    with pytest.raises(ValueError, match=r"unknown thing backend 'nope'; available: \['json', 'nested'\]"):
        reg.load("nope")
    with pytest.raises(ValueError, match="already registered"):
        reg.register("json", str)
    reg.register("json", str, replace=True)
    assert reg.get("json") is str and reg.get("missing") is None
    assert resolve(len) is len


def test_registering_does_not_import_the_backend():
    import sys

    reg = Registry("lazy", {"heavy": "a_module_that_does_not_exist:load"})
    assert "a_module_that_does_not_exist" not in sys.modules and reg.names() == ["heavy"]
    with pytest.raises(ModuleNotFoundError):
        reg.load("heavy")
