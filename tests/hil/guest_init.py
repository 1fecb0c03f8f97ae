"""PID 1 of the user-mode Linux guest that runs the HIL suite (started by tests/hil/run.py).

The guest's root is the host's own file system (hostfs), so this is the project's own interpreter.
It mounts what the suite needs, creates vcan0 (CAN and vcan are built into the kernel:
tests/hil/uml.config), runs pytest with the console as its output, writes pytest's exit status to
RESULT_DIR/rc and powers the guest off. Argument: RESULT_DIR (with run.json: pytest_args). The run's
time bound is the host's (tests/hil/run.py): on virtual time a guest-side one would not be wall time.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
from pathlib import Path

RB_POWER_OFF = 0x4321FEDC
MOUNTS = (("proc", "/proc", "proc", ""), ("sysfs", "/sys", "sysfs", ""), ("devtmpfs", "/dev", "devtmpfs", ""),
          ("tmpfs", "/dev/shm", "tmpfs", "size=512m"), ("tmpfs", "/tmp", "tmpfs", "size=512m"),
          ("tmpfs", "/run", "tmpfs", ""))
ROOT = Path(__file__).resolve().parents[2]
SSE_ONLY_KEYS = ("GLIBC_TUNABLES", "NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE")
libc = ctypes.CDLL(None, use_errno=True)


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True)


def setup() -> None:
    for source, target, fstype, options in MOUNTS:
        Path(target).mkdir(exist_ok=True)
        if os.path.ismount(target):  # devtmpfs: mounted by the kernel
            continue
        sh("mount", "-t", fstype, *(("-o", options) if options else ()), source, target)
    sh("ip", "link", "set", "lo", "up")
    sh("ip", "link", "add", "dev", "vcan0", "type", "vcan")
    sh("ip", "link", "set", "vcan0", "up")


def main() -> int:
    result_dir = Path(sys.argv[1])
    run = json.loads((result_dir / "run.json").read_text())
    pytest_args = list(run["pytest_args"])
    rc = 3
    try:
        setup()
        env = {"PATH": f"{Path(sys.executable).parent}:/usr/sbin:/usr/bin:/sbin:/bin", "HOME": "/root",
               "TMPDIR": "/tmp", "LANG": "C.UTF-8", "PYTHONUNBUFFERED": "1", "EXO_HIL_GUEST": run["time_travel"],
               "PY_COLORS": "1" if run.get("color") else "0"}
        env.update({k: v for k, v in os.environ.items() if k in SSE_ONLY_KEYS})  # from the kernel command line
        rc = subprocess.run([sys.executable, "-m", "pytest", *pytest_args], cwd=ROOT, env=env).returncode
    except Exception as exc:  # anything: report it on the console, never leave the guest running
        print(f"HIL guest: set-up failed: {exc!r}", flush=True)
    finally:
        (result_dir / "rc").write_text(f"{rc}\n")
        os.sync()
        libc.reboot(RB_POWER_OFF)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
