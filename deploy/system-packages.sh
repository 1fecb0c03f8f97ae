#!/usr/bin/env bash
# System packages the tests and the deployment use: systemd-analyze (unit verification) and
# iproute2 (`ip link add vcan0 type vcan` on rigs with SocketCAN). Installed only where missing.
set -u
need=()
command -v systemd-analyze >/dev/null 2>&1 || need+=(systemd)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing system packages: ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
else
    echo "note: missing ${need[*]} (not root or no apt-get); the tests that need them will skip" >&2
fi
exit 0
