#!/usr/bin/env bash
# Run a command with a throw-away redis-server on a free loopback port, exported as ROBOCRITIC_TEST_REDIS_URL;
# the server is stopped afterwards whatever the command's exit status.
set -uo pipefail
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')
dir=$(mktemp -d)
redis-server --port "$port" --bind 127.0.0.1 --daemonize yes --save '' --appendonly no \
  --dir "$dir" --pidfile "$dir/redis.pid" --logfile "$dir/redis.log" >/dev/null
for _ in $(seq 50); do redis-cli -p "$port" ping >/dev/null 2>&1 && break; sleep 0.1; done
export ROBOCRITIC_TEST_REDIS_URL="redis://127.0.0.1:$port/0"
"$@"
rc=$?
redis-cli -p "$port" shutdown nosave >/dev/null 2>&1 || true
rm -rf "$dir"
exit $rc
