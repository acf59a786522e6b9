from services.common.replicas import replica_options, torch_device
from services.common.settings import CriticSettings, WorldModelSettings


def test_replica_options_from_a_settings_section():
    c = CriticSettings(num_replicas=3, num_cpus=0.25, num_gpus=1, max_batch_size=16)
    opts = replica_options(c, 2 * c.max_batch_size)
    assert opts == {"num_replicas": 3, "max_ongoing_requests": 32,
                    "ray_actor_options": {"num_cpus": 0.25, "num_gpus": 1}}
    w = replica_options(WorldModelSettings(), 4, env_vars={"MUJOCO_GL": "egl"})
    assert w["ray_actor_options"]["runtime_env"] == {"env_vars": {"MUJOCO_GL": "egl"}}
    assert torch_device(c) == "cuda" and torch_device(CriticSettings()) == "cpu"
