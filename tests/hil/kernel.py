"""The user-mode Linux kernel of the HIL guest: built once from Debian's kernel source, then cached.

    .venv/bin/python tests/hil/kernel.py [--if-needed]   # build where missing, print its path
                                                          # (--if-needed: not where vcan0 exists)

Source: `/usr/src/linux-source-6.12.tar.xz` (package linux-source-6.12, installed by
deploy/system-packages.sh). Config: `make ARCH=um tinyconfig` plus tests/hil/uml.config, every line
of which is checked in the result. Cache: ~/.cache/exo-hlc/uml/<source version>-<fragment hash>/linux
(`EXO_UML_CACHE` moves it), so a changed fragment builds a new kernel and a cached one boots at once.
About 4-8 min on two cores, with progress on stdout.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HIL_DIR = Path(__file__).resolve().parent
FRAGMENT = HIL_DIR / "uml.config"
SOURCE_TARBALL = Path("/usr/src/linux-source-6.12.tar.xz")
SOURCE_PACKAGE = "linux-source-6.12"
# Compiled files of the last build: the progress line's denominator (an estimate; shown as ~N).
EXPECTED_UNITS = 663
PROGRESS_EVERY_S = 20.0
_UNIT = re.compile(rb"^\s+(CC|AS)\s")


class KernelUnavailableError(Exception):
    """No guest kernel can be had here; the message says why (the HIL suite's skip line)."""


def cache_root() -> Path:
    if moved := os.environ.get("EXO_UML_CACHE"):
        return Path(moved)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "exo-hlc" / "uml"


def source_version() -> str:
    """The installed source package's version (e.g. 6.12.122-1~deb12u1): part of the cache key."""
    found = subprocess.run(["dpkg-query", "-W", "-f=${Version}", SOURCE_PACKAGE], capture_output=True, text=True)
    if found.returncode == 0 and found.stdout.strip():
        return found.stdout.strip()
    return f"mtime{int(SOURCE_TARBALL.stat().st_mtime)}"


def fragment_options(text: str) -> dict[str, str]:
    """CONFIG_X -> 'y' / 'n' / value, from `CONFIG_X=v` and `# CONFIG_X is not set` lines."""
    options: dict[str, str] = {}
    for line in text.splitlines():
        if m := re.fullmatch(r"(CONFIG_\w+)=(.*)", line.strip()):
            options[m[1]] = m[2]
        elif m := re.fullmatch(r"# (CONFIG_\w+) is not set", line.strip()):
            options[m[1]] = "n"
    return options


def unmet_options(config_text: str, wanted: dict[str, str]) -> list[str]:
    """The fragment's options that the final .config does not hold as asked."""
    final = fragment_options(config_text)
    return [f"{k}={v} (got {final.get(k, 'n')})" for k, v in wanted.items() if final.get(k, "n") != v]


def kernel_path() -> Path:
    """Where the kernel of this source and this fragment is (or will be) cached."""
    digest = hashlib.sha256(FRAGMENT.read_bytes()).hexdigest()[:12]
    version = re.sub(r"[^\w.+-]", "_", source_version())
    return cache_root() / f"{version}-{digest}" / "linux"


def ensure_kernel(log=print) -> Path:
    """The cached kernel, built first where missing. Raises KernelUnavailableError with the reason."""
    if not SOURCE_TARBALL.is_file():
        raise KernelUnavailableError(f"no {SOURCE_TARBALL} (package {SOURCE_PACKAGE}: bash deploy/system-packages.sh)")
    target = kernel_path()
    if target.is_file() and os.access(target, os.X_OK):
        return target
    missing = [tool for tool in ("make", "gcc", "flex", "bison", "bc", "tar", "xz") if shutil.which(tool) is None]
    if missing:
        raise KernelUnavailableError(f"cannot build the guest kernel: missing {', '.join(missing)} "
                                     "(bash deploy/system-packages.sh)")
    target.parent.mkdir(parents=True, exist_ok=True)
    with (target.parent / ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a second run waits for this build instead of doing it again
        if target.is_file():
            return target
        for stale in target.parent.glob("build-*"):  # what a killed build left (1.7 GB of source)
            shutil.rmtree(stale, ignore_errors=True)
        with tempfile.TemporaryDirectory(prefix="build-", dir=target.parent) as tmp:
            built = _build(Path(tmp), log)
            (target.parent / "config.fragment").write_bytes(FRAGMENT.read_bytes())
            partial = target.with_suffix(".partial")
            shutil.copy2(built, partial)
            partial.replace(target)  # atomic: a killed build never leaves a half kernel in the cache
    log(f"HIL kernel: cached {target}")
    return target


def _build(tmp: Path, log) -> Path:
    started = time.monotonic()
    log(f"HIL kernel: building user-mode Linux from {SOURCE_TARBALL.name} ({source_version()}) with "
        f"{FRAGMENT.relative_to(HIL_DIR.parents[1])}: once, about 4-8 min on two cores")
    _run(["tar", "-xJf", str(SOURCE_TARBALL), "-C", str(tmp)], tmp)  # 2-3x faster than tarfile
    tree = next(p for p in tmp.iterdir() if p.is_dir() and (p / "Makefile").is_file())
    log(f"HIL kernel: source unpacked ({time.monotonic() - started:.0f} s)")
    make = ["make", "ARCH=um", f"-j{os.cpu_count() or 1}"]
    _run([*make, "tinyconfig"], tree)
    _run(["scripts/kconfig/merge_config.sh", "-m", ".config", str(FRAGMENT)], tree)
    _run([*make, "olddefconfig"], tree)
    unmet = unmet_options((tree / ".config").read_text(), fragment_options(FRAGMENT.read_text()))
    if unmet:
        raise KernelUnavailableError(f"the kernel config does not hold {FRAGMENT.name}'s " + ", ".join(unmet))
    _compile(make, tree, started, log)
    return tree / "linux"


def _run(cmd: list[str], cwd: Path) -> None:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        raise KernelUnavailableError(f"{' '.join(cmd)} failed: {(done.stderr or done.stdout)[-800:]}")


def _compile(make: list[str], tree: Path, started: float, log) -> None:
    """`make linux`, with a progress line every PROGRESS_EVERY_S; its output's tail on failure."""
    proc = subprocess.Popen([*make, "linux"], cwd=tree, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert proc.stdout is not None
    units, tail = 0, []
    done = threading.Event()

    def report() -> None:
        while not done.wait(PROGRESS_EVERY_S):
            log(f"HIL kernel: {units}/~{EXPECTED_UNITS} files compiled, {time.monotonic() - started:.0f} s")

    reporter = threading.Thread(target=report, daemon=True)
    reporter.start()
    try:
        for line in proc.stdout:
            units += bool(_UNIT.match(line))
            tail = [*tail[-40:], line.decode(errors="replace")]
        rc = proc.wait()
    finally:
        done.set()
        if proc.poll() is None:
            proc.kill()
    if rc != 0:
        raise KernelUnavailableError("make linux failed:\n" + "".join(tail))
    log(f"HIL kernel: built, {units} files in {time.monotonic() - started:.0f} s")


def main(argv: list[str] | None = None) -> int:
    from run import have_vcan0  # the runner's own test (run imports this module at its top)

    args = sys.argv[1:] if argv is None else argv
    if "--if-needed" in args and have_vcan0():
        print("HIL kernel: not needed (vcan0 is here: the suite runs natively)")
        return 0
    try:
        print(ensure_kernel(log=lambda line: print(line, flush=True)))
    except KernelUnavailableError as exc:
        print(f"HIL kernel unavailable: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
