#!/usr/bin/env bash
# Installs the Debian packages the tests use for real, when they are missing.
# Chromium drives the browser tests (Playwright is told to use /usr/bin/chromium; it never
# downloads a browser of its own).
set -euo pipefail

# PostgreSQL backs the tests of the Postgres storage (a throwaway cluster per test run).
need=()
[ -x /usr/bin/chromium ] || need+=(chromium)
compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || need+=(postgresql)
# Node.js runs the independent MCAP reader (@mcap/core) the recording tests use.
command -v node >/dev/null || need+=(nodejs)
command -v npm >/dev/null || need+=(npm)
# Mono compiles and runs the Unity bridge's C# (tests/test_unity_bridge.py): mcs, and the runtime
# with the base class library (System.dll holds System.Net.WebSockets.ClientWebSocket).
command -v mcs >/dev/null || need+=(mono-mcs)
command -v mono >/dev/null || need+=(mono-runtime)

if [ ${#need[@]} -eq 0 ]; then
  exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
  echo "missing Debian packages: ${need[*]}; install them as root: apt-get install ${need[*]}" >&2
  exit 1
fi
echo "installing Debian packages: ${need[*]}"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
