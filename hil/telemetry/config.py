"""The ``[log]`` and ``[telemetry]`` tables: where a run is recorded and how it is published."""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from ..config import load_section, read_toml, require
from ..errors import ConfigError

# A Zenoh key segment: no separators, wildcards or the reserved ``$`` / ``#`` / ``?``.
KEY_SEGMENT = re.compile(r"[A-Za-z0-9_.-]+")
#: The largest chunk the recorder writes, and so the largest a reader trusts (64 MiB).
MAX_CHUNK = 1 << 26
_ENDPOINT = re.compile(r"[a-z][a-z0-9+-]*/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})")
_TLS_PROTOCOLS = ("tls", "quic")
_WILDCARDS = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}
MIN_SECRET_BYTES = 16


def check_endpoint(endpoint: str, where: str) -> None:
    """Refuse an endpoint that Zenoh would reject later with a long, obscure error."""
    m = _ENDPOINT.fullmatch(endpoint)
    require(
        m is not None and 0 < int(m.group(2)) < 65536,
        f"{where}: {endpoint!r} is not an endpoint like 'tcp/127.0.0.1:7447'",
    )


def _split(endpoint: str) -> tuple[str, str, str]:
    """(protocol, host, port) of an endpoint :func:`check_endpoint` accepted."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    return proto, host, port


def is_loopback(endpoint: str) -> bool:
    """Whether only this machine can reach the endpoint (127/8, ::1, localhost)."""
    host = _split(endpoint)[1]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def is_tls(endpoint: str) -> bool:
    return _split(endpoint)[0] in _TLS_PROTOCOLS


def monitor_endpoints(listen: tuple[str, ...]) -> tuple[str, ...]:
    """Where a monitor on this machine reaches a rig listening on ``listen``."""
    out = []
    for ep in listen:
        proto, host, port = _split(ep)
        out.append(f"{proto}/{_WILDCARDS.get(host, host)}:{port}")
    return tuple(out)


@dataclass(frozen=True)
class LogConfig:
    """MCAP recording. ``path`` overrides the default ``<dir>/<UTC stamp>-<controller>.mcap``.

    ``flush_period_s`` bounds what a crash (SIGKILL, power loss) can lose: the open chunk
    is closed and the file fsynced at least that often. ``split_size_mb`` and
    ``split_duration_s`` (0: off) cut a long run into complete files, as rosbag2 does, so
    no file and no writer index grows without bound. ``ring_rows`` is the loop-to-recorder
    ring: what a real-time run can buffer while the recorder is slow (8192 rows = 20 s at
    400 Hz); a lockstep loop waits for a free row instead, at most ``lockstep_wait_s``
    without the recorder reading one.

    ``can_frames`` records every frame the host sends and receives in ``/can``
    (:mod:`hil.canlog`): "auto" for real buses only (not ``virtual``/``hil_inproc``),
    "on", "off"; ``can_ring`` frames are buffered for the recorder (a full ring drops and
    counts, never waits).
    """

    enabled: bool = True
    dir: str = "logs"
    path: str | None = None
    flush_period_s: float = 0.5
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    chunk_size: int = 262144
    split_size_mb: float = 0.0
    split_duration_s: float = 0.0
    ring_rows: int = 8192
    lockstep_wait_s: float = 10.0
    can_frames: Literal["auto", "on", "off"] = "auto"
    can_ring: int = 65536

    def __post_init__(self) -> None:
        require(0 < self.flush_period_s <= 1, "flush_period_s must be in (0, 1] s")
        require(
            1024 <= self.chunk_size <= MAX_CHUNK, f"chunk_size must be in [1024, {MAX_CHUNK}] bytes"
        )
        require(
            self.split_size_mb == 0 or 0.1 <= self.split_size_mb <= 1e6,
            "split_size_mb must be 0 (off) or in [0.1, 1e6] MB",
        )
        require(
            self.split_duration_s == 0 or 1 <= self.split_duration_s <= 1e7,
            "split_duration_s must be 0 (off) or in [1, 1e7] s",
        )
        require(16 <= self.ring_rows <= 1 << 20, f"ring_rows must be in [16, {1 << 20}]")
        require(0 < self.lockstep_wait_s <= 600, "lockstep_wait_s must be in (0, 600] s")
        require(256 <= self.can_ring <= 1 << 22, f"can_ring must be in [256, {1 << 22}] frames")
        require(bool(self.dir), "dir must not be empty (use '.' for the working folder)")
        require(self.path is None or bool(self.path), "path must not be empty")
        require(
            self.path is None or self.path.lower().endswith(".mcap"),
            f"path {self.path!r} must end in .mcap (the log is an MCAP file; split parts and "
            "hil replay go by the name)",
        )


@dataclass(frozen=True)
class TelemetryConfig:
    """Zenoh publication under ``hil/<rig>/...``; ``decimation`` thins the per-cycle keys only.

    Gossip scouting follows ``multicast_scouting``: with fixed endpoints neither is needed.

    Security keys are file paths (:meth:`resolve` makes them relative to the config file
    and checks the files): ``tls_*`` for ``tls/`` endpoints (``tls_cert``/``tls_key`` are
    this side's, presented when listening and, with ``tls_mtls``, when connecting);
    ``user``/``password_file`` are the credentials this side presents,
    ``usrpwd_dictionary`` the ones it accepts; ``access_control`` is a Zenoh ACL (JSON5);
    ``identity_secret`` keys the run identity the monitor checks
    (:mod:`hil.telemetry.identity`). Only paths are held, so the resolved config recorded
    in every log carries no secret. What reaches off loopback needs mutual TLS or an ACL
    that denies by default and grants named subjects (:meth:`exposures`).
    """

    enabled: bool = True
    rig: str = "sim2dof"
    node: str = "loop"
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    decimation: int = 1
    multicast_scouting: bool = False
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_mtls: bool = False
    user: str | None = None
    password_file: str | None = None
    usrpwd_dictionary: str | None = None
    access_control: str | None = None
    identity_secret: str | None = None
    #: How long the run waits for the telemetry process (spawned: a fresh interpreter that
    #: imports numpy and zenoh) to be ready; a loaded machine may need longer.
    start_timeout_s: float = 20.0

    def __post_init__(self) -> None:
        require(self.decimation >= 1, "decimation must be >= 1")
        require(
            0 < self.start_timeout_s <= 600,
            f"start_timeout_s must be in (0, 600] s, got {self.start_timeout_s:g}",
        )
        for name in ("rig", "node"):
            value = getattr(self, name)
            require(
                KEY_SEGMENT.fullmatch(value) is not None,
                f"{name} must be one Zenoh key segment (letters, digits, '_', '-', '.'), "
                f"got {value!r}",
            )
        for i, ep in enumerate(self.listen):
            check_endpoint(ep, f"listen[{i}]")
        for i, ep in enumerate(self.connect):
            check_endpoint(ep, f"connect[{i}]")
        require(
            self.mode == "peer" or bool(self.connect) or self.multicast_scouting,
            "mode 'client' needs a connect endpoint (or multicast_scouting = true)",
        )
        self._check_security()

    @property
    def tls(self) -> bool:
        """Whether any TLS key is set (then some endpoint is ``tls/``: checked on load)."""
        return self.tls_mtls or any((self.tls_root_ca, self.tls_cert, self.tls_key))

    def _check_security(self) -> None:
        require(
            (self.tls_cert is None) == (self.tls_key is None),
            "tls_cert and tls_key go together (a certificate and its private key)",
        )
        require(
            (self.user is None) == (self.password_file is None),
            "user and password_file go together",
        )
        tls_eps = [ep for ep in (*self.listen, *self.connect) if is_tls(ep)]
        require(
            not self.tls or bool(tls_eps),
            "tls_root_ca/tls_cert/tls_key/tls_mtls are set but no listen or connect endpoint "
            "is tls/: TLS would not be used",
        )
        for i, ep in enumerate(self.listen):
            if is_tls(ep):
                require(
                    self.tls_cert is not None,
                    f"listen[{i}]: {ep!r} needs tls_cert and tls_key (this side's certificate)",
                )
                require(
                    not self.tls_mtls or self.tls_root_ca is not None,
                    "tls_mtls needs tls_root_ca to verify the clients' certificates",
                )
        exposed = self.exposures(connect=False) if self.access_control is None else []
        if exposed:  # an ACL's content is checked on resolve(), when its file is read
            what, fix = exposed[0]
            raise ConfigError(f"{what} is reachable off this machine with no guard: {fix}")
        for i, ep in enumerate(self.connect):
            if is_tls(ep):
                require(
                    self.tls_root_ca is not None,
                    f"connect[{i}]: {ep!r} needs tls_root_ca (the CA that signed the other "
                    "side's certificate)",
                )
                require(
                    not self.tls_mtls or self.tls_cert is not None,
                    "tls_mtls needs tls_cert and tls_key to present when connecting",
                )

    def exposures(self, connect: bool = True) -> list[tuple[str, str]]:
        """What reaches beyond loopback and mutual TLS does not guard, with the fix to name.

        Listen endpoints and multicast scouting (UDP on every interface; with it, the
        session also connects to whatever peer answers) are checked for every session;
        ``connect`` endpoints for the rig's (a reader connecting to a rig sends nothing
        the rig's own guard does not cover).
        """
        mtls = "a tls/ endpoint with tls_mtls = true (client certificates required)"
        acl = 'an access_control with default_permission "deny" that grants named subjects'
        out = []
        for side in ("listen", "connect") if connect else ("listen",):
            for i, ep in enumerate(getattr(self, side)):
                if not is_loopback(ep) and not (is_tls(ep) and self.tls_mtls):
                    out.append((f"{side}[{i}]: {ep!r}", f"use {mtls} or {acl}, or 127.0.0.1"))
        if self.multicast_scouting:
            out.append(
                ("multicast_scouting (UDP 224.0.0.224:7446 and 0.0.0.0)",
                 f"use {acl}, or leave it off (fixed endpoints need no scouting)")
            )  # fmt: skip
        return out

    def resolve(self, base: Path, source: Path | str, rig: bool = True) -> TelemetryConfig:
        """Paths made relative to ``base`` (the config's folder), each file checked, and
        the guard of what reaches off loopback (``rig``: its connect endpoints too).

        Errors are one :class:`ConfigError` line naming ``source`` and the key.
        """
        changes: dict[str, Any] = {
            name: str(base / value)
            for name in _FILE_KEYS
            if (value := getattr(self, name)) is not None and not Path(value).is_absolute()
        }
        cfg = dataclasses.replace(self, **changes)
        for name, check in _FILE_KEYS.items():
            value = getattr(cfg, name)
            if value is not None:
                try:
                    check(Path(value))
                except ConfigError as exc:
                    raise ConfigError(f"{source}: telemetry.{name}: {exc}") from None
        cfg._check_guard(source, rig)
        return cfg

    def _check_guard(self, source: Path | str, rig: bool) -> None:
        """What reaches off loopback is guarded, an ACL relied on really guards, and Zenoh
        opens a session with the ACL."""
        exposed = self.exposures(connect=rig)
        if self.access_control is None:
            if exposed:
                what, fix = exposed[0]
                raise ConfigError(
                    f"{source}: telemetry: {what} is reachable off this machine with no "
                    f"guard: {fix}"
                )
            return
        from .zenoh_io import acl_unguarded, check_session

        weak = acl_unguarded(Path(self.access_control)) if exposed else None
        if weak is not None:
            raise ConfigError(
                f"{source}: telemetry: {exposed[0][0]} is reachable off this machine and "
                f"access_control does not guard it: {weak}"
            )
        try:
            check_session(self)
        except ConfigError as exc:
            raise ConfigError(f"{source}: telemetry.access_control: {exc}") from None


def read_file(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None


def read_private(path: Path) -> bytes:
    """A secret's bytes, refused when others may read the file (as ssh does keys)."""
    data = read_file(path)
    mode = os.stat(path).st_mode & 0o777
    if mode & 0o077:
        raise ConfigError(f"{path} is readable by others (mode {mode:04o}): chmod 600 {path}")
    return data


def read_password(path: Path) -> str:
    """The password in ``path``: its first line."""
    try:
        text = read_private(path).decode()
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not UTF-8 text") from None
    password = text.splitlines()[0] if text.strip() else ""
    require(bool(password), f"{path} holds no password (its first line is empty)")
    return password


def read_secret(path: Path) -> bytes:
    """The identity secret: the file's bytes without surrounding white space."""
    secret = read_private(path).strip()
    require(
        len(secret) >= MIN_SECRET_BYTES,
        f"{path} holds {len(secret)} bytes, a secret needs at least {MIN_SECRET_BYTES} bytes "
        "(e.g. `head -c 32 /dev/urandom | base64 > FILE`)",
    )
    return secret


def _pem(marker: str) -> Callable[[Path], None]:
    def check(path: Path) -> None:
        require(f"{marker}-----".encode() in read_file(path), f"no PEM {marker} in {path}")

    return check


def _dictionary(path: Path) -> None:
    lines = read_private(path).decode(errors="replace").splitlines()
    for i, line in enumerate(lines, 1):
        user, sep, _ = line.partition(":")
        ok = not line.strip() or (bool(sep) and bool(user))
        require(ok, f"{path}: line {i} is not user:password")


def _acl(path: Path) -> None:
    from .zenoh_io import access_control

    access_control(path)


_FILE_KEYS: dict[str, Callable[[Path], object]] = {
    "tls_root_ca": _pem("CERTIFICATE"),
    "tls_cert": _pem("CERTIFICATE"),
    "tls_key": _pem("PRIVATE KEY"),
    "password_file": read_password,
    "usrpwd_dictionary": _dictionary,
    "access_control": _acl,
    "identity_secret": read_secret,
}


def load_telemetry(path: Path) -> TelemetryConfig:
    """The ``[telemetry]`` table of ``path`` (a run config, or a file of that table only),
    as a reader's: its connect endpoints reach a rig, which guards itself."""
    data = read_toml(path)
    table = data.get("telemetry")
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: missing table [telemetry]")
    return load_section(TelemetryConfig, table, path, "telemetry").resolve(
        path.parent, path, rig=False
    )
