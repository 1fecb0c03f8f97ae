"""The HIL guest's kernel builder (tests/hil/kernel.py): its config check, its cache key, its refusals.
The build itself runs in `make test` (tests/hil/run.py), once per machine."""

from __future__ import annotations

import errno
import functools
import importlib.util
import stat
from pathlib import Path

import pytest

HIL_DIR = Path(__file__).parent / "hil"


def _load(name: str, file: str):
    """A module of tests/hil (a folder of scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, HIL_DIR / file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def kernel(monkeypatch, tmp_path):
    module = _load("hil_kernel", "kernel.py")
    monkeypatch.setenv("EXO_UML_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(module, "source_version", lambda: "6.12.122-1~deb12u1")
    return module


def test_the_fragment_asks_for_virtual_time_and_the_can_stack_built_in(kernel):
    options = kernel.fragment_options(kernel.FRAGMENT.read_text())
    for name in ("UML_TIME_TRAVEL_SUPPORT", "CAN", "CAN_RAW", "CAN_VCAN", "HOSTFS", "FILE_LOCKING",
                 "HIGH_RES_TIMERS", "NET_SCH_TBF"):
        assert options[f"CONFIG_{name}"] == "y", name
    assert options["CONFIG_MODULES"] == "n" and options["CONFIG_SMP"] == "n"


def test_an_option_the_final_config_drops_is_named(kernel):
    wanted = {"CONFIG_CAN_VCAN": "y", "CONFIG_SMP": "n", "CONFIG_HZ": "1000"}
    final = "CONFIG_CAN_VCAN=y\n# CONFIG_SMP is not set\nCONFIG_HZ=100\n"
    assert kernel.unmet_options(final, wanted) == ["CONFIG_HZ=1000 (got 100)"]
    assert kernel.unmet_options("CONFIG_SMP=y\n", {"CONFIG_SMP": "n", "CONFIG_CAN": "y"}) == [
        "CONFIG_SMP=n (got y)", "CONFIG_CAN=y (got n)"]


def test_a_changed_fragment_or_source_is_a_new_kernel(kernel, monkeypatch, tmp_path):
    first = kernel.kernel_path()
    assert first.parent.parent == tmp_path / "cache" and first.name == "linux"
    assert first.parent.name.startswith("6.12.122-1_deb12u1-")  # no '~' in the path
    edited = tmp_path / "uml.config"
    edited.write_text(kernel.FRAGMENT.read_text() + "CONFIG_CAN_BCM=y\n# again\n")
    monkeypatch.setattr(kernel, "FRAGMENT", edited)
    assert kernel.kernel_path() != first
    monkeypatch.setattr(kernel, "source_version", lambda: "6.12.123-1")
    assert kernel.kernel_path().parent.name.startswith("6.12.123-1-")


def test_a_cached_kernel_is_used_as_it_is_and_a_missing_source_is_a_reason(kernel, monkeypatch, tmp_path):
    tarball = tmp_path / "linux-source-6.12.tar.xz"
    monkeypatch.setattr(kernel, "SOURCE_TARBALL", tarball)
    with pytest.raises(kernel.KernelUnavailableError, match=r"linux-source-6\.12"):
        kernel.ensure_kernel(log=lambda line: None)
    tarball.write_bytes(b"")
    cached = kernel.kernel_path()
    cached.parent.mkdir(parents=True)
    cached.write_bytes(b"#!/bin/true\n")
    cached.chmod(cached.stat().st_mode | stat.S_IXUSR)
    said: list[str] = []
    assert kernel.ensure_kernel(log=said.append) == cached
    assert said == []  # nothing built, nothing to say


@pytest.fixture
def runner():
    return _load("hil_run", "run.py")


@pytest.mark.slow
@pytest.mark.uml_kernel
@pytest.mark.timeout(1800)  # a build beside the suite can take longer than the suite's 300 s
def test_a_host_that_refuses_the_fpu_buffer_is_found_and_worked_around(runner, tmp_path):
    # The real kernel (built or waited for: `make test` builds it beside this suite). An AMX host
    # answers UML's PTRACE_SETREGSET with EFAULT; a seccomp filter makes this host answer the same.
    try:
        linux = runner.ensure_kernel(log=lambda line: None)
    except runner.KernelUnavailableError as e:
        pytest.skip(f"no user-mode Linux kernel here: {e}")
    amx_like = functools.partial(runner.refuse_xstate_regset, (runner.PTRACE_SETREGSET,), errno.EFAULT)
    assert runner.xstate_refused(linux, tmp_path, preexec_fn=amx_like)
    # The workaround (both requests refused: UML falls back to FPREGS) boots past that point.
    assert not runner.xstate_refused(linux, tmp_path, preexec_fn=runner.refuse_xstate_regset)
