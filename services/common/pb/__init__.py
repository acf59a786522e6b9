"""Generated protobuf/gRPC stubs for the ``robocritic.v1`` wire protocol (sources: ``proto/robocritic/v1``).

Import them as ``from services.common.pb.robocritic.v1 import steering_pb2, steering_pb2_grpc``.
Never edit the generated files: change the ``.proto`` and run ``python -m services.common.pb.generate``.
This package deliberately imports nothing, so the generator runs even when the stubs are stale or absent.
"""
