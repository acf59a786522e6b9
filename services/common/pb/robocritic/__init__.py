"""Generated protobuf/gRPC stubs. Regenerate with `python -m services.common.pb.generate`."""
