import pytest

pytest.importorskip("torch")

from services.common.settings import load_settings  # noqa: E402
from services.stack import embedded_steerer  # noqa: E402


def test_a_camera_the_embedded_critic_was_not_trained_on_fails_at_startup():
    settings = load_settings(environ={}, overrides={"worldmodel": {"camera": "corner"}})
    with pytest.raises(ValueError, match="camera"):
        embedded_steerer(settings)
