#!/bin/sh
# Ray head for compose: start the head node, deploy the Serve app from its config (the same declarative
# path KubeRay's serveConfigV2 takes), then stay up while the GCS is healthy. SIGTERM stops Ray.
set -eu
CONFIG="${ROBOCRITIC_SERVE_CONFIG:-/app/deploy/serve/serve_config.yaml}"
# shellcheck disable=SC2086  # RAY_START_ARGS is a word list on purpose
ray start --head --port=6379 --dashboard-host=0.0.0.0 --ray-client-server-port=10001 \
    --disable-usage-stats ${RAY_START_ARGS:-}
trap 'ray stop --grace-period 15; exit 0' TERM INT
serve deploy "$CONFIG"
while ray health-check >/dev/null 2>&1; do
    sleep 5 &
    wait $!
done
echo "ray-head: the GCS health check failed" >&2
exit 1
