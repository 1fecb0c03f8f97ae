"""Run the SocketCAN hardware-in-the-loop suite (tests/hil) where it can run, and say where it ran.

    .venv/bin/python tests/hil/run.py [--timeout S] [--where auto|native|uml]
                                      [--time-travel inf-cpu|basic] [pytest args...]

native: a `vcan0` exists here or can be made (`ip link add dev vcan0 type vcan`, root + the vcan
module); one made here is deleted afterwards. uml: otherwise, inside a user-mode Linux guest on
virtual time (tests/hil/kernel.py builds its kernel once: 6.12 with time travel and vcan built in),
booted on the host's own root file system, one CPU, its console on this process's stdout.
Neither: one `HIL suite SKIPPED: <reason>` line, exit 0.
The exit status is pytest's; a guest that runs past --timeout is killed with every host process
it started (124).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HIL_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(HIL_DIR))
from kernel import KernelUnavailableError, ensure_kernel  # noqa: E402

DEFAULT_TIMEOUT_S = 600.0
GUEST_MEM = "1536M"
# inf-cpu: guest time advances only while the guest is idle (every program sees an infinitely fast
# CPU: no starvation, reproducible); basic: real CPU speed, idle time skipped. Neither shows real
# latencies (docs/hil.md).
TIME_TRAVEL = {"inf-cpu": "time-travel=inf-cpu", "basic": "time-travel"}


def have_vcan0() -> bool:
    return subprocess.run(["ip", "link", "show", "vcan0"], capture_output=True).returncode == 0


def make_vcan0() -> bool:
    """Create vcan0 here (root and the vcan module needed); whether it now exists."""
    if shutil.which("modprobe") and os.geteuid() == 0:
        subprocess.run(["modprobe", "vcan"], capture_output=True)
    made = subprocess.run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True)
    if made.returncode != 0:
        return False
    subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
    return True


def run_native(pytest_args: list[str], made: bool) -> int:
    print(f"HIL: native run on vcan0{' (created for this run)' if made else ''}", flush=True)
    try:
        return subprocess.run([sys.executable, "-m", "pytest", *pytest_args], cwd=ROOT).returncode
    finally:
        if made:
            subprocess.run(["ip", "link", "del", "dev", "vcan0"], capture_output=True)


# -- user-mode Linux ---------------------------------------------------------------------------------
def _boot_args(kernel: Path, uml_dir: Path, umid: str, mem: str) -> list[str]:
    """The kernel and its command line up to init: the host's own files as root (hostfs), the console
    on the runner's stdin/stdout, no other channel."""
    return [str(kernel), f"mem={mem}", "rootfstype=hostfs", "rootflags=/", "rw", "quiet", f"umid={umid}",
            f"uml_dir={uml_dir}", "con=null", "ssl=null", "con0=fd:0,fd:1"]


def xstate_refused(kernel: Path, uml_dir: Path, preexec_fn: Callable[[], None] | None = None) -> bool:
    """Whether this host refuses the kernel's FPU-state buffer. UML writes a guest process's FPU
    state with PTRACE_SETREGSET(NT_X86_XSTATE), which the host accepts only if the buffer holds its
    whole XSAVE area: 6.12's (2696 bytes) holds AVX-512's, not AMX's, and a CPU's XSAVE size is not
    in /proc/cpuinfo.
    So it is tried: a 0.1 s boot whose init is /bin/true, refused if the first switch to user
    space fails (the guest's init would die at once)."""
    probe = [*_boot_args(kernel, uml_dir, f"exo-hil-probe-{os.getpid()}", "64M"), "init=/bin/true"]
    try:
        out = subprocess.run(probe, stdin=subprocess.DEVNULL, capture_output=True, timeout=60,
                             start_new_session=True, preexec_fn=preexec_fn)
    except subprocess.TimeoutExpired:
        return False  # it booted and did not panic at once: the real boot will tell
    return b"set fp regs failed" in out.stdout + out.stderr


PTRACE_GETREGSET, PTRACE_SETREGSET, NT_X86_XSTATE = 0x4204, 0x4205, 0x202


def refuse_xstate_regset(requests: tuple[int, ...] = (PTRACE_GETREGSET, PTRACE_SETREGSET),
                         error: int = errno.EIO) -> None:
    """In the child before exec, where the host refuses the buffer (xstate_refused): a seccomp
    filter makes ptrace(`requests`, NT_X86_XSTATE) fail, so UML falls back to
    PTRACE_{GET,SET}FPREGS (x87/SSE), which every host accepts. Guest processes' own system calls are
    intercepted by ptrace before seccomp sees them: unaffected. (Refusing only SETREGSET with EFAULT
    is how an AMX host answers: tests/test_hil_kernel.py.)"""
    import ctypes

    def insn(code: int, k: int, jt: int = 0, jf: int = 0) -> bytes:
        return struct.pack("HBBI", code, jt, jf, k)

    ld, jeq, ret = 0x20, 0x15, 0x06  # BPF_LD|BPF_W|BPF_ABS, BPF_JMP|BPF_JEQ|BPF_K, BPF_RET|BPF_K
    n = len(requests)
    allow, refuse = 0x7FFF0000, 0x00050000 | error  # SECCOMP_RET_ALLOW, SECCOMP_RET_ERRNO
    prog = b"".join((
        insn(ld, 4), insn(jeq, 0xC000003E, 0, 5 + n),  # arch x86_64, else allow
        insn(ld, 0), insn(jeq, 101, 0, 3 + n),  # ptrace, else allow
        insn(ld, 16),  # its request
        *(insn(jeq, r, n - 1 - k, 2 if k == n - 1 else 0) for k, r in enumerate(requests)),
        insn(ld, 32), insn(jeq, NT_X86_XSTATE, 1, 0),  # its regset
        insn(ret, allow), insn(ret, refuse),
    ))

    class SockFprog(ctypes.Structure):
        _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_char_p)]

    libc = ctypes.CDLL(None, use_errno=True)
    fprog = SockFprog(len(prog) // 8, prog)
    if libc.prctl(38, 1, 0, 0, 0) != 0 or libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) != 0:  # NO_NEW_PRIVS, SECCOMP
        raise OSError(ctypes.get_errno(), "seccomp filter for the UML kernel")


# With the FPU state saved through FPREGS, the AVX registers of a guest process do not survive its
# page faults and preemptions (seen: Python's start-up fails at random). glibc, numpy and OpenBLAS are
# kept on SSE in the guest; set on the kernel command line, so PID 1 runs with them too.
SSE_ONLY_ENV = {
    "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX,-AVX2,-AVX512F,-AVX512VL,-AVX512BW,-AVX512DQ,-AVX512CD,-EVEX,"
                      "-AVX_Fast_Unaligned_Load,-FMA,-FMA4,-BMI2",
    "NPY_DISABLE_CPU_FEATURES": "X86_V3,X86_V4,AVX512_ICL,AVX512_SPR",
    "OPENBLAS_CORETYPE": "Nehalem",
}


def _kill_tree(proc: subprocess.Popen) -> None:
    """The UML kernel runs every guest process as a host process in its session: end them all."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(5)


def run_uml(kernel: Path, pytest_args: list[str], timeout_s: float, time_travel: str) -> int:
    # Not under /tmp, which the guest replaces with its own tmpfs.
    result_dir = Path(tempfile.mkdtemp(prefix="exo-hil-", dir="/var/tmp"))
    uml_dir = result_dir / "uml"  # its mconsole socket: not in ~/.uml
    uml_dir.mkdir()
    shm = Path("/dev/shm")
    mem_dir = shm if shm.is_dir() and os.access(shm, os.W_OK) else uml_dir  # guest memory on tmpfs: faster
    guest_py = Path(sys.executable).absolute()  # the venv's interpreter, seen through hostfs
    large = xstate_refused(kernel, uml_dir)
    cmdline = [*_boot_args(kernel, uml_dir, f"exo-hil-{os.getpid()}", GUEST_MEM), TIME_TRAVEL[time_travel],
               *(f"{k}={v}" for k, v in (SSE_ONLY_ENV.items() if large else ())),
               f"init={guest_py}", "--", str(HIL_DIR / "guest_init.py"), str(result_dir)]
    # UML appends its own words to init's arguments: the run's settings travel in a file.
    (result_dir / "run.json").write_text(json.dumps({"pytest_args": pytest_args, "time_travel": time_travel,
                                                          "color": sys.stdout.isatty()}))
    print(f"HIL: no vcan0 here; running the suite in user-mode Linux ({kernel}, one CPU, "
          f"{TIME_TRAVEL[time_travel]}{', FPU state via FPREGS' if large else ''})", flush=True)
    env = dict(os.environ, TMPDIR=str(mem_dir))
    proc = subprocess.Popen(cmdline, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True, env=env,
                            preexec_fn=refuse_xstate_regset if large else None)
    deadline = time.monotonic() + timeout_s
    old_term = signal.signal(signal.SIGTERM, lambda *_: (_kill_tree(proc), sys.exit(143)))
    try:
        assert proc.stdout is not None
        os.set_blocking(proc.stdout.fileno(), False)
        while (chunk := _read(proc, deadline)) is not None:
            sys.stdout.buffer.write(chunk.replace(b"\r", b""))  # the guest's console writes CR LF
            sys.stdout.flush()
        if time.monotonic() >= deadline:
            print(f"HIL: the guest ran past {timeout_s:g} s: killed", flush=True)
            return 124
        rc_file = result_dir / "rc"
        if not rc_file.exists():
            print(f"HIL: the guest ended (exit {proc.poll()}) without a result", flush=True)
            return 3
        return int(rc_file.read_text())
    finally:
        _kill_tree(proc)
        signal.signal(signal.SIGTERM, old_term)
        shutil.rmtree(result_dir, ignore_errors=True)


def _read(proc: subprocess.Popen, deadline: float) -> bytes | None:
    """The console's next output; None once the guest has ended (or the deadline passed)."""
    import select

    assert proc.stdout is not None
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            data = proc.stdout.read()
            if data:
                return data
            if data == b"" and proc.poll() is not None:
                return None
        elif proc.poll() is not None:
            return None
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="whole run, seconds")
    parser.add_argument("--where", choices=["auto", "native", "uml"], default="auto")
    parser.add_argument("--time-travel", choices=sorted(TIME_TRAVEL), default="inf-cpu",
                        help="the guest's clock (default inf-cpu)")
    args, pytest_args = parser.parse_known_args(argv)
    pytest_args = pytest_args or ["-q", "-rfEs"]
    if not any(Path(a.split("::")[0]).exists() for a in pytest_args if not a.startswith("-")):
        pytest_args.append(str(HIL_DIR.relative_to(ROOT)))  # options only: the whole HIL suite, never tests/
    if args.where != "uml":
        if have_vcan0():
            return run_native(pytest_args, made=False)
        if make_vcan0():
            return run_native(pytest_args, made=True)
    if args.where == "native":
        print("HIL suite SKIPPED: no vcan0 here (not creatable) and a native run was requested", flush=True)
        return 5
    try:
        kernel = ensure_kernel(log=lambda line: print(line, flush=True))
    except KernelUnavailableError as exc:
        print(f"HIL suite SKIPPED: no vcan0 here (not creatable) and no guest kernel: {exc}", flush=True)
        return 0
    return run_uml(kernel, pytest_args, args.timeout, args.time_travel)


if __name__ == "__main__":
    raise SystemExit(main())
