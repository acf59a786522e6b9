#!/bin/sh
# Container entrypoint: secrets from files into the settings' environment variables, optionally join a
# Ray cluster as a zero-resource node (the orchestrator of a Ray deployment), then run the command.
#   ROBOCRITIC_TOKEN_FILE        -> ROBOCRITIC_ORCHESTRATOR__AUTH_TOKEN  (gRPC bearer token)
#   ROBOCRITIC_HTTP_TOKEN_FILE   -> ROBOCRITIC_HTTP__AUTH_TOKEN          (REST bearer token)
#   ROBOCRITIC_RAY_JOIN=HOST:PORT   `ray start --address` it (no CPUs/GPUs: no replica lands here), then
#                                   RAY_ADDRESS=auto for the process (services.serve_join).
# (The *_FILE names have no "__", so the settings loader never sees them.)
set -eu

export_file() {  # export_file VAR FILE
    if [ -n "$2" ]; then
        if [ ! -r "$2" ]; then
            echo "entrypoint: $1 file '$2' is not readable" >&2
            exit 2
        fi
        value=$(tr -d '\r\n' < "$2")
        if [ -z "$value" ]; then
            echo "entrypoint: $1 file '$2' is empty" >&2
            exit 2
        fi
        export "$1=$value"
    fi
}

export_file ROBOCRITIC_ORCHESTRATOR__AUTH_TOKEN "${ROBOCRITIC_TOKEN_FILE:-}"
export_file ROBOCRITIC_HTTP__AUTH_TOKEN "${ROBOCRITIC_HTTP_TOKEN_FILE:-}"
unset ROBOCRITIC_TOKEN_FILE ROBOCRITIC_HTTP_TOKEN_FILE 2>/dev/null || true

if [ -n "${ROBOCRITIC_RAY_JOIN:-}" ]; then
    ray start --address="${ROBOCRITIC_RAY_JOIN}" --num-cpus=0 --num-gpus=0 --disable-usage-stats
    export RAY_ADDRESS=auto
fi

exec "$@"
