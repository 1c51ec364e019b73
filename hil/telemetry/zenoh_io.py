"""Opening a Zenoh session from a :class:`TelemetryConfig`, with one-line errors."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from ..errors import ConfigError, HilError, LogError
from .config import TelemetryConfig, read_file, read_password

# Zenoh's errors end with the Rust source location of the builder; it helps nobody here.
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def _parse_acl(path: Path) -> tuple[str, dict[str, Any]]:
    """The ACL file's text and Zenoh's reading of it (defaults filled in)."""
    import zenoh

    try:
        text = read_file(path).decode()
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not UTF-8 text") from None
    zc = zenoh.Config()
    try:
        zc.insert_json5("access_control", text)
    except zenoh.ZError as exc:
        raise ConfigError(f"Zenoh refuses it ({path}): {clean_error(exc)}") from None
    return text, json.loads(zc.get_json("access_control"))


def access_control(path: Path) -> str:
    """The ACL file's text once Zenoh's parser accepts it and it is enabled."""
    text, acl = _parse_acl(path)
    if not acl.get("enabled"):
        raise ConfigError(
            f"{path} has enabled = false (or no enabled key): Zenoh would not apply it; "
            "set enabled: true"
        )
    return text


#: Subject properties Zenoh authenticates (a client certificate, a usrpwd login); an
#: interface, a link protocol or a self-declared zid says nothing of who the peer is.
_NAMED = ("cert_common_names", "usernames")


def acl_unguarded(path: Path) -> str | None:
    """Why the ACL does not keep unknown peers out, or None: it must deny by default and
    grant only subjects named by an authenticated property."""
    acl = _parse_acl(path)[1]
    if acl.get("default_permission") != "deny":
        return f'{path} has default_permission "{acl.get("default_permission")}"; set "deny"'
    subjects = {s.get("id"): s for s in acl.get("subjects") or ()}
    allows = {r.get("id") for r in acl.get("rules") or () if r.get("permission") == "allow"}
    for policy in acl.get("policies") or ():
        if not allows.intersection(policy.get("rules") or ()):
            continue
        for sid in policy.get("subjects") or ():
            subject = subjects.get(sid)
            if subject is None:
                return f"{path}: a policy grants subject {sid!r}, which subjects does not define"
            if not any(subject.get(k) for k in _NAMED):
                return (
                    f"{path}: subject {sid!r} is granted but names no cert_common_names or "
                    "usernames (anyone reaching the endpoint would match it)"
                )
    return None


def check_session(cfg: TelemetryConfig) -> None:
    """Open (and close) a session with ``cfg``'s config, its endpoints and scouting off:
    Zenoh checks parts of an ACL only then (e.g. its rules, subjects and policies lists),
    and `hil check` must refuse what the run's session would (about 3 ms)."""
    import zenoh

    zc = session_config(cfg)
    for key, value in _SEALED:
        zc.insert_json5(key, value)
    try:
        zenoh.open(zc).close()
    except zenoh.ZError as exc:
        raise ConfigError(f"Zenoh refuses it: {clean_error(exc)}") from None


_SEALED = (
    ("listen/endpoints", "[]"),
    ("connect/endpoints", "[]"),
    ("scouting/multicast/enabled", "false"),
    ("scouting/gossip/enabled", "false"),
)


def session_config(cfg: TelemetryConfig) -> Any:
    """The Zenoh config: fixed endpoints only, scouting off unless asked for.

    Secrets (the password) are read from their files here, into this config only.
    """
    import zenoh

    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("scouting/gossip/enabled", json.dumps(cfg.multicast_scouting))
    if cfg.tls:
        tls: dict[str, Any] = {"enable_mtls": cfg.tls_mtls}
        if cfg.tls_root_ca is not None:
            tls["root_ca_certificate"] = cfg.tls_root_ca
        if cfg.tls_cert is not None:
            for side in ("listen", "connect"):
                tls[f"{side}_certificate"] = cfg.tls_cert
                tls[f"{side}_private_key"] = cfg.tls_key
        zc.insert_json5("transport/link/tls", json.dumps(tls))
    if cfg.user is not None and cfg.password_file is not None:
        zc.insert_json5("transport/auth/usrpwd/user", json.dumps(cfg.user))
        password = read_password(Path(cfg.password_file))
        zc.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if cfg.usrpwd_dictionary is not None:
        zc.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(cfg.usrpwd_dictionary))
    if cfg.access_control is not None:
        zc.insert_json5("access_control", access_control(Path(cfg.access_control)))
    return zc


def open_session(cfg: TelemetryConfig) -> Any:
    """A Zenoh session, or :class:`LogError` naming the endpoints and the cause."""
    import zenoh

    where = ", ".join((*cfg.listen, *cfg.connect)) or "no endpoint"
    try:
        return zenoh.open(session_config(cfg))
    except zenoh.ZError as exc:
        raise LogError(f"Zenoh session on {where} failed: {clean_error(exc)}") from None
    except HilError as exc:  # a security file changed since the config was loaded
        raise LogError(f"Zenoh session on {where} failed: {exc}") from None


def clean_error(exc: BaseException) -> str:
    return _RUST_LOCATION.sub("", str(exc)).strip()
