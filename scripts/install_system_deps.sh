#!/usr/bin/env bash
# System packages the tests and the demo need: redis-server (session store tests), GL libraries for
# MuJoCo's headless rendering (EGL, with OSMesa as the fallback), chromium for the viewer's browser test.
# Installs only what is missing, so a warm machine pays nothing.
set -euo pipefail
need=()
for pkg in redis-server libegl1 libgl1 libosmesa6 libglfw3 chromium; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "installing system packages: ${need[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
