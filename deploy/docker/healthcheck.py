"""Container health checks (compose ``healthcheck``; Kubernetes uses its native gRPC probe instead).

    python healthcheck.py grpc [HOST:PORT] [--service NAME] [--tls-ca FILE]   # grpc.health.v1 Check
    python healthcheck.py http URL                                           # 2xx from e.g. /readyz

Exit 0 when healthy (SERVING / 2xx), 1 otherwise, with one line on stderr saying why. Health needs no
token: the orchestrator exempts grpc.health.v1 from bearer auth.
"""

from __future__ import annotations

import argparse
import sys
import urllib.error
import urllib.request


def check_grpc(target: str, service: str = "", tls_ca: str | None = None, timeout: float = 3.0) -> tuple[bool, str]:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    if tls_ca:
        with open(tls_ca, "rb") as f:
            channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=f.read()))
    else:
        channel = grpc.insecure_channel(target)
    with channel:
        try:
            resp = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service),
                                                              timeout=timeout)
        except grpc.RpcError as exc:
            return False, f"{target}: {exc.code().name} {exc.details()}"
    name = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
    return resp.status == health_pb2.HealthCheckResponse.SERVING, f"{target} {service or '(server)'}: {name}"


def check_http(url: str, timeout: float = 3.0) -> tuple[bool, str]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return 200 <= resp.status < 300, f"{url}: HTTP {resp.status}"
    except urllib.error.HTTPError as exc:
        return False, f"{url}: HTTP {exc.code}"
    except (urllib.error.URLError, OSError) as exc:
        return False, f"{url}: {exc}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="kind", required=True)
    g = sub.add_parser("grpc")
    g.add_argument("target", nargs="?", default="127.0.0.1:50051")
    g.add_argument("--service", default="", help="'' = the whole server; or robocritic.v1.SteeringService")
    g.add_argument("--tls-ca", default=None, help="root certificate when the port serves TLS")
    g.add_argument("--timeout", type=float, default=3.0)
    h = sub.add_parser("http")
    h.add_argument("url")
    h.add_argument("--timeout", type=float, default=3.0)
    a = p.parse_args(argv)
    ok, why = (check_grpc(a.target, a.service, a.tls_ca, a.timeout) if a.kind == "grpc"
               else check_http(a.url, a.timeout))
    print(why, file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
