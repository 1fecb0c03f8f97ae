#!/usr/bin/env bash
# System packages the tests and the deployment use: systemd-analyze (unit verification), iproute2
# (`ip link` / `tc` on SocketCAN), can-utils (candump, cansend, cangen: the HIL suite's independent
# peer) and, on amd64, Debian's kernel source with the tools to build it (tests/hil/kernel.py builds
# a user-mode Linux kernel with vcan and virtual time from it, once, for the HIL suite where the
# host has no vcan0). Installed only where missing.
set -u
need=()
command -v systemd-analyze >/dev/null 2>&1 || need+=(systemd)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
command -v candump >/dev/null 2>&1 || need+=(can-utils)
if [ "$(uname -m)" = x86_64 ]; then
    [ -f /usr/src/linux-source-6.12.tar.xz ] || need+=(linux-source-6.12)
    for tool in make:make gcc:gcc flex:flex bison:bison bc:bc xz:xz-utils; do
        command -v "${tool%%:*}" >/dev/null 2>&1 || need+=("${tool#*:}")
    done
    [ -f /usr/include/stdio.h ] || need+=(libc6-dev)
fi
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing system packages: ${need[*]}"
    apt-get update -qq
    # One the distribution lacks (linux-source-6.12 outside Debian 12/13) must not block the rest.
    have=()
    for pkg in "${need[@]}"; do
        if apt-cache show "$pkg" >/dev/null 2>&1; then have+=("$pkg"); else echo "note: no package $pkg here" >&2; fi
    done
    [ ${#have[@]} -eq 0 ] || DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${have[@]}" >/dev/null
else
    echo "note: missing ${need[*]} (not root or no apt-get); the tests that need them will skip" >&2
fi
exit 0
