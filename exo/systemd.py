"""`exo systemd install`: a self-contained deployment under a prefix (`/` on the exoskeleton's computer).

What install makes, every path under `--prefix` (see `Layout`; docs/deploy.md):
- `opt/exo-hlc/venv`: a venv with the project's wheel (and, by default, its dependencies) — not the
  checkout; `opt/exo-hlc/models`: the models the services load;
- `etc/exo-hlc/exo.toml`: the site config, from the defaults with the deployment keys marked (kept if
  it exists); `usr/local/bin/exo`: the installed `exo` on that config, for the operator's shell;
- `var/lib/exo-hlc`: the state directory (recordings, pilot profile), user exo, group-writable for
  group exo, declared by `usr/lib/tmpfiles.d/exo-hlc.conf`; the user by `usr/lib/sysusers.d/exo-hlc.conf`;
- `etc/systemd/system/exo-*.service`, `exo.target`: one unit per process, `Type=notify` (each process
  sends READY=1 after loading its models and pings WATCHDOG=1 from its main loop, `shared/sdnotify.py`);
- `opt/exo-hlc/manifest.json`: everything above that install created, so that uninstall removes exactly
  that (an edited config, a non-empty state directory stay, and are named).

Every rendered path is the real one under the prefix, so a `--prefix DIR` install runs from DIR (the
tests boot it under systemd) and a `/` install is the deployment. `--user` renders user units of the
running environment instead (development).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from shared import processes, scheduling
from shared.config import PROJECT_ROOT, Config, dump_toml_value, load_config
from shared.errors import ExoError
from shared.processes import ProcessEntry

TEMPLATES = PROJECT_ROOT / "deploy" / "systemd"
SERVICE_USER = "exo"
# The same pin as the Makefile's TORCH: a bare `torch` requirement could pull a multi-GB CUDA build.
TORCH = "torch==2.13.0"
MANIFEST_VERSION = 1


class InstallError(ExoError, RuntimeError):
    pass


def unit_file(name: str) -> str:
    return f"exo-{name}.service"


def unit_names() -> list[str]:
    return [unit_file(s.name) for s in processes.units()] + ["exo.target"]


@dataclass(frozen=True)
class Layout:
    """Every path of a system install under `prefix`."""

    prefix: Path

    @property
    def root(self) -> Path:
        return self.prefix / "opt" / "exo-hlc"

    @property
    def venv(self) -> Path:
        return self.root / "venv"

    @property
    def exo(self) -> Path:
        return self.venv / "bin" / "exo"

    @property
    def models(self) -> Path:
        return self.root / "models"

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.json"

    @property
    def config(self) -> Path:
        return self.prefix / "etc" / "exo-hlc" / "exo.toml"

    @property
    def env_file(self) -> Path:
        return self.config.with_suffix(".env")

    @property
    def state(self) -> Path:
        return self.prefix / "var" / "lib" / "exo-hlc"

    @property
    def recordings(self) -> Path:
        return self.state / "recordings"

    @property
    def pilot_state(self) -> Path:
        return self.state / "pilot.toml"

    @property
    def units(self) -> Path:
        return self.prefix / "etc" / "systemd" / "system"

    @property
    def sysusers(self) -> Path:
        return self.prefix / "usr" / "lib" / "sysusers.d" / "exo-hlc.conf"

    @property
    def tmpfiles(self) -> Path:
        return self.prefix / "usr" / "lib" / "tmpfiles.d" / "exo-hlc.conf"

    @property
    def wrapper(self) -> Path:
        return self.prefix / "usr" / "local" / "bin" / "exo"

    @property
    def is_root_fs(self) -> bool:
        return self.prefix.resolve() == Path("/")


# ---------------------------------------------------------------------------------------------- units


@dataclass(frozen=True)
class UnitPaths:
    """What the units point at: the install's (system) or the running environment's (user)."""

    exo: Path
    config: Path
    workdir: Path
    rw_paths: tuple[Path, ...]
    user: bool = False


def system_paths(layout: Layout) -> UnitPaths:
    return UnitPaths(exo=layout.exo, config=layout.config, workdir=layout.state, rw_paths=(layout.state,))


def user_paths(cfg: Config, config_path: Path) -> UnitPaths:
    return UnitPaths(exo=Path(sys.executable).with_name("exo"), config=config_path, workdir=PROJECT_ROOT,
                     rw_paths=(cfg.resolve(cfg.record.dir), Path(cfg.pilot.state_file).expanduser().parent),
                     user=True)


def _ordering(spec: ProcessEntry) -> str:
    if not spec.after:
        return "After=network.target"
    deps = " ".join(unit_file(a) for a in spec.after)
    # Requires the router (nothing works without it); only ordered after the others, so that one
    # service's restart does not stop the rest.
    lines = [f"After=network.target {deps}", f"Requires={unit_file('router')}"]
    if "bridge" in spec.after:
        lines.append(f"Wants={unit_file('bridge')}")
    return "\n".join(lines)


def _scheduling_lines(sched: scheduling.Scheduling, rt_priority: int) -> str:
    """The same policy as under `exo up` (shared/scheduling.py); system units only (a user manager may
    not raise priority). The process turns real-time itself once ready: the unit only permits it
    (LimitRTPRIO, no capability needed)."""
    lines = f"Nice={sched.nice}\n" if sched.nice else ""
    if sched.realtime and rt_priority > 0:
        lines += (f"LimitRTPRIO={rt_priority}\n"
                  f"LimitRTTIME={scheduling.RTTIME_SOFT_US}:{scheduling.RTTIME_HARD_US}\n")
    return lines


def _template(name: str) -> str:
    path = TEMPLATES / name
    if not path.exists():
        raise InstallError(f"{path} missing: run `exo systemd install` from the project's checkout")
    return path.read_text()


def render_units(cfg: Config, paths: UnitPaths) -> dict[str, str]:
    """{file name: text} for every unit and the target."""
    template = _template("exo-service.template")
    user_lines = "" if paths.user else f"User={SERVICE_USER}\nGroup={SERVICE_USER}\nSupplementaryGroups=dialout\n"
    units = {}
    for spec in processes.units():
        units[unit_file(spec.name)] = template.format(
            description=spec.description,
            name=spec.name,
            ordering=_ordering(spec),
            exo=paths.exo,
            exec_args=" ".join(spec.argv),
            config=paths.config,
            env_file=paths.config.with_suffix(".env"),
            workdir=paths.workdir,
            user_lines=user_lines,
            watchdog_s=spec.watchdog_s,
            scheduling_lines="" if paths.user else _scheduling_lines(spec.scheduling, cfg.scheduling.realtime_priority),
            rw_paths=" ".join(f"-{p}" for p in paths.rw_paths),
        )
    target = _template("exo.target").format(units=" ".join(unit_file(s.name) for s in processes.units()))
    if paths.user:
        target = target.replace("WantedBy=multi-user.target", "WantedBy=default.target")
    units["exo.target"] = target
    return units


def render_system_files(layout: Layout) -> dict[Path, str]:
    """sysusers, tmpfiles and the `exo` wrapper of a system install."""
    return {
        layout.sysusers: _template("exo-hlc.sysusers").format(state_dir=layout.state),
        layout.tmpfiles: _template("exo-hlc.tmpfiles").format(state_dir=layout.state),
        layout.wrapper: _template("exo-wrapper.sh").format(config=layout.config, exo=layout.exo),
    }


# --------------------------------------------------------------------------------------------- config


def site_config_text(cfg: Config, layout: Layout) -> str:
    """The deployment's site file: the keys a deployment sets, commented; all else stays the defaults."""
    v = dump_toml_value
    defaults = layout.venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / \
        "site-packages" / "shared" / "default_config.toml"
    return f"""\
# exo-hlc site config of this deployment, written by `exo systemd install` (and kept by a re-install).
# Every unit and the installed `exo` ({layout.wrapper}) read it; it overrides the embedded defaults,
# where every key is documented: {defaults}
# Keys marked SET are the ones to set for the exoskeleton; `exo systemd check` says what is wrong.

[can]
# SET: "socketcan" with channel "can0" on the exoskeleton (docs/deploy.md brings the link up).
# "virtual" is an in-process bus: a bridge on it talks to nobody.
interface = {v(cfg.can.interface)}
channel = {v(cfg.can.channel)}
# SET: the bus bitrate. SocketCAN takes it from the link (`ip link` / systemd-networkd), not from
# here; `exo systemd check` compares the two.
bitrate = {v(cfg.can.bitrate)}
# [can.options]: passed to python-can's Bus as they are (e.g. fd = true, data_bitrate = 2000000).

[models]
# The models the services load; update them by copying new ones here (docs/deploy.md).
dir = {v(str(layout.models))}

[record]
# Every run's MCAP recording (the recorder rotates at record.rotate_size_mb / rotate_minutes).
dir = {v(str(layout.recordings))}

[pilot]
# The pilot profile shared by the services and the operators' `exo pilot profile` (group exo writes it).
state_file = {v(str(layout.pilot_state))}

[bridge]
# The e-stop line (a Unix socket the bridge takes `estop` on, shared/estop_line.py): in the state
# directory, which the units (PrivateTmp: their /tmp is their own) and the operators' group share.
estop_socket = {v(str(layout.state / "estop.sock"))}

[zenoh]
# Loopback only unless another host must reach the bus.
router_listen = {v(cfg.zenoh.router_listen)}
connect = {v(cfg.zenoh.connect)}
# One loop per machine: the locks in the state directory, which the units and the operators share.
lock_dir = {v(str(layout.state / "locks"))}

[live]
# The Foxglove live server (docs/live.md). Loopback only unless an operator's laptop must reach it:
# the console can send an e-stop, and with allow_commands every command.
host = {v(cfg.live.host)}
port = {v(cfg.live.port)}
allow_commands = {v(cfg.live.allow_commands)}

[scheduling]
# SCHED_FIFO priority of the control path; the units grant LimitRTPRIO of it: re-run install after a change.
realtime_priority = {v(cfg.scheduling.realtime_priority)}

[log]
level = {v(cfg.log.level)}
dir = {v(str(layout.state / "logs"))}  # `exo up`'s run logs, should it be run by hand here
"""


# ------------------------------------------------------------------------------------------- manifest


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass
class Manifest:
    """What an install created: files (with their hash), trees it owns whole, directories."""

    prefix: str
    files: dict[str, str] = field(default_factory=dict)
    trees: list[str] = field(default_factory=list)
    dirs: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, path: Path) -> Manifest:
        data = json.loads(path.read_text())
        if data.get("version") != MANIFEST_VERSION:
            raise InstallError(f"{path}: manifest version {data.get('version')} is not {MANIFEST_VERSION}")
        return cls(prefix=data["prefix"], files=data["files"], trees=data["trees"], dirs=data["dirs"])

    def save(self, path: Path) -> None:
        data = {"version": MANIFEST_VERSION, "prefix": self.prefix, "files": self.files,
                "trees": self.trees, "dirs": self.dirs}
        path.write_text(json.dumps(data, indent=1) + "\n")

    def mkdir(self, path: Path, mode: int = 0o755) -> None:
        """Create `path` and its missing parents, recording each one created."""
        missing = [p for p in (path, *path.parents) if not p.exists()]
        for p in reversed(missing):
            p.mkdir(mode=mode)
            os.chmod(p, mode)  # mkdir's mode is masked by the umask
            if str(p) not in self.dirs:
                self.dirs.append(str(p))

    def write(self, path: Path, text: str, mode: int = 0o644) -> None:
        self.mkdir(path.parent)
        path.write_text(text)
        os.chmod(path, mode)
        self.files[str(path)] = _sha256(path)

    def tree(self, path: Path) -> None:
        """`path` will be created by the caller and is this install's alone."""
        self.mkdir(path.parent)
        if str(path) not in self.trees:
            self.trees.append(str(path))


# -------------------------------------------------------------------------------------------- install


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise InstallError(f"{what} failed ({' '.join(cmd)}):\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")


def _build_wheel(out_dir: Path) -> Path:
    """The project's wheel, built from a copy of the source (the checkout gets no build/ folder)."""
    ignore = shutil.ignore_patterns(".*", "__pycache__", "build", "dist", "out", "recordings", "runs",
                                    "models", "tests", "docs", "*.egg-info", "*.mcap")
    src = out_dir / "src"
    shutil.copytree(PROJECT_ROOT, src, ignore=ignore)
    _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
          "-w", str(out_dir), str(src)], "building the exo-hlc wheel")
    return next(out_dir.glob("exo_hlc-*.whl"))


def _reuse_environment(venv: Path) -> None:
    """Dependencies from the running environment (a .pth file): tests and development only."""
    site = next((venv / "lib").glob("python*/site-packages"))
    dirs = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    (site / "exo-hlc-reused-environment.pth").write_text("".join(f"{d}\n" for d in dirs))


def install_venv(layout: Layout, manifest: Manifest, reuse_env: bool, log=print) -> None:
    """The venv with the project's wheel; dependencies from the package index (torch pinned first)
    or, with `reuse_env`, from the running environment."""
    fresh = not layout.venv.exists()
    manifest.tree(layout.venv)
    if fresh:
        log(f"creating {layout.venv}")
        # A reused environment's venv needs no pip of its own: this one installs into it.
        _run([sys.executable, "-m", "venv", *(["--without-pip"] if reuse_env else []), str(layout.venv)],
             "creating the venv")
    pip = [sys.executable, "-m", "pip", "--python", str(layout.venv / "bin" / "python"), "install", "--quiet"]
    if reuse_env:
        _reuse_environment(layout.venv)
    else:
        log(f"installing {TORCH} and the dependencies into {layout.venv} (minutes)")
        _run([*pip, TORCH], f"installing {TORCH}")
    with tempfile.TemporaryDirectory(prefix="exo-wheel-") as tmp:
        wheel = _build_wheel(Path(tmp))
        _run([*pip, "--force-reinstall", *(["--no-deps"] if reuse_env else []), str(wheel)],
             "installing the exo-hlc wheel")
    if not layout.exo.exists():
        raise InstallError(f"{layout.exo} missing after the install")


def install_models(cfg: Config, layout: Layout, manifest: Manifest) -> None:
    source = cfg.resolve(cfg.models.dir)
    names = [getattr(cfg.models, p.name) for p in processes.trained_services()]
    missing = [n for n in names if not (source / n).exists()]
    if missing:
        raise InstallError(f"models {missing} missing in {source} (models.dir)")
    if layout.models.resolve() == source.resolve():
        return
    manifest.tree(layout.models)
    shutil.copytree(source, layout.models, dirs_exist_ok=True,
                    ignore=shutil.ignore_patterns("__pycache__", ".*"))


def install_config(cfg: Config, layout: Layout, manifest: Manifest, log=print) -> None:
    if layout.config.exists():
        log(f"kept {layout.config} (exists; a re-install never overwrites it)")
    else:
        manifest.write(layout.config, site_config_text(cfg, layout))
        log(f"wrote {layout.config}")
    load_config(layout.config, environ={})  # ConfigError names the key if it does not load


def make_state_dirs(layout: Layout, manifest: Manifest) -> None:
    """What tmpfiles declares, made now (ownership only where systemd-tmpfiles runs: a root install)."""
    for d in (layout.state, layout.recordings):
        manifest.mkdir(d.parent)
        if not d.exists():
            manifest.mkdir(d, mode=0o2775)


def install(cfg: Config, prefix: Path, reuse_env: bool = False, reload: bool = True, log=print) -> Layout:
    """A system install under `prefix` (module docstring); returns its layout."""
    layout = Layout(prefix.absolute())
    _need_root(layout, "install")
    manifest = Manifest.load(layout.manifest) if layout.manifest.exists() else Manifest(prefix=str(layout.prefix))
    manifest.mkdir(layout.root)
    try:
        install_venv(layout, manifest, reuse_env, log)
        install_models(cfg, layout, manifest)
        install_config(cfg, layout, manifest, log)
        site_cfg = load_config(layout.config, environ={})
        for name, text in render_units(site_cfg, system_paths(layout)).items():
            manifest.write(layout.units / name, text)
        for path, text in render_system_files(layout).items():
            manifest.write(path, text, mode=0o755 if path == layout.wrapper else 0o644)
        make_state_dirs(layout, manifest)
    finally:
        manifest.save(layout.manifest)
    if layout.is_root_fs and os.geteuid() == 0:
        _apply_system_files(layout, reload)
    return layout


def _need_root(layout: Layout, action: str) -> None:
    if layout.is_root_fs and os.geteuid() != 0:
        raise InstallError(f"{action} under / needs root (sudo), or give --prefix DIR for a tree of your own")


def _apply_system_files(layout: Layout, reload: bool) -> None:
    """On the real system: create the user, own the state directory, tell systemd."""
    _run(["systemd-sysusers", str(layout.sysusers)], "systemd-sysusers")
    _run(["systemd-tmpfiles", "--create", str(layout.tmpfiles)], "systemd-tmpfiles")
    if reload:
        _systemctl(False, "daemon-reload")


# ------------------------------------------------------------------------------------------ uninstall


def uninstall(prefix: Path, reload: bool = True, log=print) -> list[Path]:
    """Remove what the manifest lists: files (the config only if unedited), owned trees, then the
    directories install created, each only where empty. Returns what was removed."""
    layout = Layout(prefix.absolute())
    _need_root(layout, "uninstall")
    if not layout.manifest.exists():
        raise InstallError(f"no manifest at {layout.manifest}: nothing installed there by `exo systemd install`")
    manifest = Manifest.load(layout.manifest)
    if layout.is_root_fs and os.geteuid() == 0:
        _systemctl(False, "disable", "--now", *unit_names())
    removed: list[Path] = []
    for name, digest in manifest.files.items():
        path = Path(name)
        if not path.exists():
            continue
        if path == layout.config and _sha256(path) != digest:
            log(f"kept {path} (edited since install)")
            continue
        path.unlink()
        removed.append(path)
    for name in manifest.trees:
        if Path(name).exists():
            shutil.rmtree(name)
            removed.append(Path(name))
    layout.manifest.unlink()
    removed.append(layout.manifest)
    for name in sorted(manifest.dirs, key=lambda d: d.count("/"), reverse=True):
        path = Path(name)
        if path.is_dir():
            if any(path.iterdir()):
                log(f"kept {path} (not empty)")
                continue
            path.rmdir()
            removed.append(path)
    if reload and layout.is_root_fs and os.geteuid() == 0:
        _systemctl(False, "daemon-reload")
    return removed


# ---------------------------------------------------------------------------------- user units (dev)


def user_unit_dir(prefix: Path) -> Path:
    return Path.home() / ".config" / "systemd" / "user" if prefix == Path("/") else prefix


def install_user(cfg: Config, config_path: Path, prefix: Path, reload: bool = True) -> list[Path]:
    """User units of the running environment (development: a checkout's `.venv`)."""
    target_dir = user_unit_dir(prefix)
    target_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if not config_path.exists():  # the units' EXO_CONFIG must exist: an empty site file is the defaults
        config_path.parent.mkdir(parents=True, exist_ok=True)
        config_path.write_text("# exo-hlc user config: every key is in shared/default_config.toml\n")
        written.append(config_path)
    for name, text in render_units(cfg, user_paths(cfg, config_path)).items():
        path = target_dir / name
        path.write_text(text)
        written.append(path)
    if reload and prefix == Path("/"):
        _systemctl(True, "daemon-reload")
    return written


def uninstall_user(prefix: Path, reload: bool = True) -> list[Path]:
    target_dir = user_unit_dir(prefix)
    removed = []
    for name in unit_names():
        path = target_dir / name
        if path.exists():
            path.unlink()
            removed.append(path)
    if reload and prefix == Path("/"):
        _systemctl(True, "daemon-reload")
    return removed


def _systemctl(user: bool, *args: str) -> None:
    if shutil.which("systemctl"):
        subprocess.run(["systemctl", *(["--user"] if user else []), *args], check=False, capture_output=True)
