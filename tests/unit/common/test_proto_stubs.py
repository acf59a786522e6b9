"""The committed protobuf stubs match the protos, import cleanly, and the wire contract stays typed."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from google.protobuf.descriptor import FieldDescriptor

from services.common.pb import generate
from services.common.pb.robocritic.v1 import critic_pb2, observation_pb2, steering_pb2, tensor_pb2

REPO = generate.REPO_ROOT
PB_DIR = generate.PB_DIR


def _run_generator(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "services.common.pb.generate", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_committed_stubs_are_current():
    problems = generate.stale_files()
    assert not problems, (
        "protobuf stubs are stale; run `python -m services.common.pb.generate`:\n"
        + "\n".join(f"  {rel}: {why}" for rel, why in problems)
    )


def test_generator_into_temp_dir_reproduces_committed_stubs(tmp_path):
    res = _run_generator("--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    generated = generate.committed_files(tmp_path)
    committed = generate.committed_files(PB_DIR)
    assert sorted(generated) == sorted(committed)
    for rel, text in generated.items():
        assert generate.normalize(text) == generate.normalize(committed[rel]), f"{rel} is stale"
    # and a generated tree passes its own check
    assert _run_generator("--check", "--strict", "--out", str(tmp_path)).returncode == 0


def test_check_names_stale_missing_and_orphaned_files(tmp_path):
    shutil.copytree(PB_DIR / "robocritic", tmp_path / "robocritic")
    stale = tmp_path / "robocritic/v1/steering_pb2.py"
    stale.write_text(stale.read_text().replace("OUTCOME_FAILURE", "OUTCOME_FAILED"))
    (tmp_path / "robocritic/v1/critic_pb2.pyi").unlink()
    (tmp_path / "robocritic/v1/old_pb2.py").write_text("# left over\n")
    res = _run_generator("--check", "--out", str(tmp_path))
    assert res.returncode == 1
    assert "steering_pb2.py" in res.stderr and "differs" in res.stderr
    assert "critic_pb2.pyi" in res.stderr and "missing" in res.stderr
    assert "old_pb2.py" in res.stderr
    assert "python -m services.common.pb.generate" in res.stderr
    # regenerating repairs it (and removes the orphan)
    assert _run_generator("--out", str(tmp_path)).returncode == 0
    assert not (tmp_path / "robocritic/v1/old_pb2.py").exists()
    assert _run_generator("--check", "--out", str(tmp_path)).returncode == 0


def test_version_stamps_alone_are_not_stale(tmp_path):
    shutil.copytree(PB_DIR / "robocritic", tmp_path / "robocritic")
    f = tmp_path / "robocritic/v1/steering_pb2_grpc.py"
    f.write_text(f.read_text().replace("GRPC_GENERATED_VERSION = '", "GRPC_GENERATED_VERSION = '0.0.0+"))
    assert generate.stale_files(tmp_path) == []
    assert [rel for rel, _ in generate.stale_files(tmp_path, strict=True)] == [
        "robocritic/v1/steering_pb2_grpc.py"
    ]


def test_stubs_import_without_sys_path_hacks(tmp_path):
    code = (
        "import sys\n"
        "from services.common.pb.robocritic.v1 import (critic_pb2, critic_pb2_grpc, observation_pb2,\n"
        "    steering_pb2, steering_pb2_grpc, tensor_pb2)\n"
        "assert not [m for m in sys.modules if m == 'robocritic' or m.startswith('robocritic.')]\n"
        "assert steering_pb2.ActionChunk.__module__ == 'services.common.pb.robocritic.v1.steering_pb2'\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 0, res.stderr


def test_services_have_the_agreed_methods_and_streaming_shapes():
    steering = steering_pb2.DESCRIPTOR.services_by_name["SteeringService"]
    shapes = {m.name: (m.client_streaming, m.server_streaming) for m in steering.methods}
    assert shapes == {
        "OpenSession": (False, False),
        "Session": (True, True),
        "Step": (False, False),
        "EndSession": (False, False),
    }
    assert steering.methods_by_name["Session"].input_type.full_name == "robocritic.v1.Observation"
    assert steering.methods_by_name["Session"].output_type.full_name == "robocritic.v1.ActionChunk"
    critic = critic_pb2.DESCRIPTOR.services_by_name["CriticService"]
    assert {m.name for m in critic.methods} == {"Compare", "Rank"}
    modules = (tensor_pb2, observation_pb2, steering_pb2, critic_pb2)
    assert {m.DESCRIPTOR.package for m in modules} == {"robocritic.v1"}


def test_only_tensor_and_image_payloads_are_bytes():
    """No opaque blobs (pickle-shaped holes) anywhere in the protocol: bytes only for typed payloads."""
    allowed = {("robocritic.v1.Tensor", "data"), ("robocritic.v1.Image", "data")}
    found = set()

    def walk(desc):
        for field in desc.fields:
            if field.type == FieldDescriptor.TYPE_BYTES:
                found.add((desc.full_name, field.name))
        for nested in desc.nested_types:
            walk(nested)

    for mod in (tensor_pb2, observation_pb2, steering_pb2, critic_pb2):
        for msg in mod.DESCRIPTOR.message_types_by_name.values():
            walk(msg)
    assert found == allowed


def test_enums_reserve_zero_for_unset():
    for enum in (tensor_pb2.DType, tensor_pb2.ImageEncoding, steering_pb2.Outcome, critic_pb2.Preference):
        zero = enum.Name(0)
        assert zero.endswith(("_UNSPECIFIED", "_UNKNOWN")), zero


def test_generated_grpc_code_serves_unary_and_bidi_calls():
    """Smoke test of the generated stubs over a real loopback channel, with codec errors as INVALID_ARGUMENT."""
    from concurrent import futures

    import grpc
    import numpy as np

    from services.common import codec
    from services.common.pb.robocritic.v1 import steering_pb2_grpc

    class Echo(steering_pb2_grpc.SteeringServiceServicer):
        def Step(self, request, context):
            try:
                obs = codec.observation_from_proto(request)
            except codec.CodecError as exc:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
            actions = np.tile(np.atleast_2d(obs.state)[-1:, :4], (8, 1)).astype(np.float32)
            return steering_pb2.ActionChunk(
                seq=obs.seq, actions=codec.tensor_to_proto(actions), execute_steps=4
            )

        def Session(self, request_iterator, context):
            for request in request_iterator:
                yield self.Step(request, context)

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    steering_pb2_grpc.add_SteeringServiceServicer_to_server(Echo(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = steering_pb2_grpc.SteeringServiceStub(channel)
            from services.common.types import Observation

            obs = Observation(task="push", state=np.arange(12, dtype=np.float32).reshape(2, 6), seq=3)
            reply = stub.Step(codec.observation_to_proto(obs), timeout=10)
            actions = codec.tensor_from_proto(reply.actions, expect_shape=(8, 4), expect_dtype=np.float32)
            assert reply.seq == 3 and actions[0].tolist() == [6, 7, 8, 9]

            stream = [
                codec.observation_to_proto(Observation(task="push", state=np.ones(4), seq=i))
                for i in range(3)
            ]
            assert [c.seq for c in stub.Session(iter(stream), timeout=10)] == [0, 1, 2]

            bad = codec.observation_to_proto(obs)
            bad.task = ""
            try:
                stub.Step(bad, timeout=10)
                raise AssertionError("expected INVALID_ARGUMENT")
            except grpc.RpcError as err:
                assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
                assert err.details().startswith("observation.task: ")
    finally:
        server.stop(grace=None)
