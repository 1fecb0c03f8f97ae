"""A real systemd (the system's own, PID 1 of a private pid + mount namespace) that runs the units of
an `exo systemd install --prefix DIR` tree, for tests.

Isolation, because this machine is shared: systemd sees only the install's units and a few empty stub
targets (`SYSTEMD_UNIT_PATH` without the default directories, so none of the host's units, tmpfiles
or generators' services run), its own cgroup v2 group and a cgroup namespace rooted there (its slices
never land at this machine's cgroup root; removed at close), fresh tmpfs /run, /tmp, /var/tmp and
/var/log, and the user `exo` from a copy of /etc/passwd bind-mounted in the namespace only (made by
systemd-sysusers from the install's sysusers file). Killing `unshare` kills systemd (`--kill-child`)
and with it every process of the namespace. The network namespace is shared: the services listen on
the test's loopback port. Wherever the checkout lies (a CI clone in /tmp, a pyenv under /root), what
the units need is carried onto the fresh mounts (`kept_paths`); the units' own PrivateTmp= is turned
off only where the checkout lies in /tmp, which it would hide.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

from exo.systemd import Layout
from shared.config import PROJECT_ROOT

STUB_TARGETS = ("sysinit", "basic", "shutdown", "network", "multi-user", "default")
SYSTEMD = Path("/lib/systemd/systemd")
TOOLS = ("unshare", "nsenter", "systemd-sysusers", "systemd-tmpfiles", "systemctl")

# Stage 1, in this machine's cgroup namespace: a cgroup v2 group of the test's own, then a cgroup namespace
# rooted in it, so that the test's systemd makes its slices under it and never at the machine's root.
ENTER_SCRIPT = """#!/bin/bash
set -eu
mkdir "$CGROUP"
echo $$ > "$CGROUP/cgroup.procs"
exec unshare --cgroup --fork --pid --mount --mount-proc --kill-child "$BOOT"
"""

# Stage 2, PID 1 of the new namespaces: private mounts, then systemd. What the test needs under a
# folder that gets a fresh tmpfs (the checkout, the install, the interpreter: a clone in /tmp, a
# pyenv under /root) is bind-mounted aside first and moved back onto the fresh tmpfs, where the folders
# above it are made world-traversable (user exo must reach a clone in a 0700 pytest folder, or /root).
BOOT_SCRIPT = """#!/bin/bash
set -eu
mount --make-rprivate /
umount -R -l /sys/fs/cgroup
mount -t cgroup2 cgroup2 /sys/fs/cgroup  # rooted at the test's group: systemd runs in unified mode there
mount -t tmpfs -o mode=755 tmpfs /run
mkdir -p /run/keep
i=0
for p in $KEEP; do mkdir -p /run/keep/$i && mount --rbind "$p" /run/keep/$i; i=$((i+1)); done
mount --bind "$SYSROOT/etc/passwd" /etc/passwd
mount --bind "$SYSROOT/etc/group" /etc/group
for d in /tmp /var/tmp; do mount -t tmpfs -o mode=1777 tmpfs "$d"; done
mount -t tmpfs -o mode=755 tmpfs /var/log
if [ -n "$MASK_ROOT" ]; then mount -t tmpfs -o mode=755 tmpfs /root; fi
i=0
for p in $KEEP; do (umask 022; mkdir -p "$p") && mount --move /run/keep/$i "$p"; i=$((i+1)); done
systemd-tmpfiles --create "$TMPFILES"
export container=exo-test SYSTEMD_UNIT_PATH
exec "$SYSTEMD" --system --unit=exo.target --log-target=null
"""

# Folders stage 2 gives a fresh tmpfs; /root only where something the test needs lies under it.
MASKED = (Path("/tmp"), Path("/var/tmp"), Path("/var/log"), Path("/run"), Path("/root"))


def kept_paths(needed: list[Path]) -> list[Path]:
    """The needed paths that lie under a masked folder, outermost first, none inside another."""
    under = sorted({p for p in needed if any(p.is_relative_to(m) and p != m for m in MASKED)},
                   key=lambda p: len(p.parts))
    out: list[Path] = []
    for p in under:
        if not any(p.is_relative_to(q) for q in out):
            out.append(p)
    return out


def cgroup2_mount() -> Path | None:
    for line in Path("/proc/mounts").read_text().splitlines():
        _dev, where, kind, *_ = line.split()
        if kind == "cgroup2":
            return Path(where)
    return None


def unavailable_reason() -> str | None:
    if os.geteuid() != 0:
        return "needs root (a pid + mount + cgroup namespace for systemd)"
    missing = [t for t in TOOLS if shutil.which(t) is None] + ([] if SYSTEMD.exists() else [str(SYSTEMD)])
    if cgroup2_mount() is None:
        missing.append("a cgroup2 mount")
    return f"missing {missing}" if missing else None


def _python_home() -> Path:
    """The base interpreter's install folder (e.g. a pyenv version's), which the units' venv links to."""
    base = Path(os.path.realpath(getattr(sys, "_base_executable", sys.executable)))
    return base.parents[1]  # .../bin/python3 -> ...


class BootedSystemd:
    def __init__(self, layout: Layout, workdir: Path) -> None:
        self.layout = layout
        self.workdir = workdir
        self.proc: subprocess.Popen | None = None
        self.pid1: int | None = None
        self.cgroup = (cgroup2_mount() or Path("/sys/fs/cgroup")) / f"exo-test-{uuid.uuid4().hex[:12]}"

    def _prepare(self) -> dict[str, str]:
        stubs = self.workdir / "stubs"
        stubs.mkdir(parents=True, exist_ok=True)
        for name in STUB_TARGETS:
            (stubs / f"{name}.target").write_text(f"[Unit]\nDescription=test stub {name}\n")
        # Each service's output to a file (no journald here), opened by systemd before the sandbox.
        dropin = stubs / "exo-.service.d"
        dropin.mkdir(exist_ok=True)
        logs = self.workdir / "logs"
        logs.mkdir(exist_ok=True)
        keep = self._kept()
        # A unit's PrivateTmp= hides the real /tmp: a checkout there (a CI clone) would be out of its reach.
        private_tmp = "" if not any(p.is_relative_to(t) for p in keep for t in ("/tmp", "/var/tmp")) else \
            "PrivateTmp=no\n"
        (dropin / "test-logs.conf").write_text(
            f"[Service]\nStandardOutput=append:{logs}/%N.log\nStandardError=inherit\n{private_tmp}")
        sysroot = self.workdir / "sysroot"
        (sysroot / "etc").mkdir(parents=True, exist_ok=True)
        for name in ("passwd", "group"):
            shutil.copyfile(f"/etc/{name}", sysroot / "etc" / name)
        subprocess.run(["systemd-sysusers", f"--root={sysroot}", str(self.layout.sysusers)], check=True,
                       capture_output=True)
        for name, text in (("enter.sh", ENTER_SCRIPT), ("boot.sh", BOOT_SCRIPT)):
            (self.workdir / name).write_text(text)
            (self.workdir / name).chmod(0o755)
        if any(" " in str(p) for p in keep):
            raise RuntimeError(f"paths with spaces cannot be kept in the namespace: {keep}")
        env = {**os.environ, "CGROUP": str(self.cgroup), "BOOT": str(self.workdir / "boot.sh"),
               "SYSROOT": str(sysroot), "TMPFILES": str(self.layout.tmpfiles),
               "SYSTEMD": str(SYSTEMD), "SYSTEMD_UNIT_PATH": f"{self.layout.units}:{stubs}",
               "KEEP": " ".join(map(str, keep)),
               "MASK_ROOT": "1" if any(p.is_relative_to("/root") for p in keep) else ""}
        return env

    def _kept(self) -> list[Path]:
        return kept_paths([PROJECT_ROOT.resolve(), self.workdir.resolve(), self.layout.units.resolve(),
                           _python_home()])

    def start(self, timeout: float = 20.0) -> BootedSystemd:
        env = self._prepare()
        self.proc = subprocess.Popen([str(self.workdir / "enter.sh")], env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pid1 = self._find_pid1()
            if self.pid1 and self.systemctl("is-system-running").stdout.strip() not in ("", "offline"):
                return self
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        out = self.proc.stdout.read().decode() if self.proc.poll() is not None and self.proc.stdout else ""
        self.close()
        raise RuntimeError(f"systemd did not come up in the namespace: {out}")

    def _find_pid1(self) -> int | None:
        """The namespace's PID 1 (systemd): the only child of unshare (which enter.sh became)."""
        assert self.proc is not None
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
        try:
            pids = children.read_text().split()
        except OSError:
            return None
        if not pids:
            return None
        try:
            comm = Path(f"/proc/{pids[0]}/comm").read_text().strip()
        except OSError:
            return None
        return int(pids[0]) if comm == "systemd" else None

    def run_in(self, *cmd: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        assert self.pid1 is not None
        return subprocess.run(["nsenter", "-t", str(self.pid1), "-m", "-p", *cmd], capture_output=True,
                              text=True, timeout=timeout)

    def systemctl(self, *args: str) -> subprocess.CompletedProcess[str]:
        return self.run_in("systemctl", "--no-pager", *args)

    def show(self, unit: str, *props: str) -> dict[str, str]:
        out = self.systemctl("show", unit, "-p", ",".join(props)).stdout
        return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)

    def log(self, unit: str) -> str:
        path = self.workdir / "logs" / f"{unit.removesuffix('.service')}.log"
        return path.read_text()[-3000:] if path.exists() else "(no log)"

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # --kill-child: systemd, then every process of the namespace, dies with it
            self.proc.wait(10)
        self.proc = None
        self._remove_cgroup()

    def _remove_cgroup(self, timeout: float = 10.0) -> None:
        """The test's cgroups, deepest first, once the killed processes have left them."""
        deadline = time.monotonic() + timeout
        while self.cgroup.exists() and time.monotonic() < deadline:
            groups = sorted((p for p in self.cgroup.rglob("*") if p.is_dir()), key=lambda p: len(p.parts),
                            reverse=True)
            for group in [*groups, self.cgroup]:
                try:
                    group.rmdir()
                except OSError:
                    time.sleep(0.05)
                    break

    def __enter__(self) -> BootedSystemd:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
