"""[telemetry] security keys: what is refused on load (one line), and the run identity's tags.

Sessions opened here have no endpoint and no scouting (what `hil check` opens to let Zenoh
judge an ACL); tests/telemetry/test_tel_security.py runs the real thing.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hil.cli import main
from hil.config import load_section
from hil.errors import ConfigError, LogError
from hil.runconfig import load_run_config
from hil.telemetry import identity
from hil.telemetry.config import TelemetryConfig, load_telemetry
from hil.telemetry.zenoh_io import open_session

ROOT = Path(__file__).resolve().parents[2]
ACL_EXAMPLE = ROOT / "config" / "telemetry_acl.json5"


def _refused(table: dict, *expected: str) -> str:
    with pytest.raises(ConfigError) as exc:
        load_section(TelemetryConfig, table, "rig.toml", "telemetry")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("rig.toml: telemetry"), msg
    for e in expected:
        assert e in msg, msg
    return msg


@pytest.mark.parametrize(
    "ep", ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.168.1.5:7447", "udp/rig.local:7447"]
)
def test_a_listen_endpoint_off_loopback_is_refused_when_nothing_protects_it(ep: str) -> None:
    _refused({"listen": [ep]}, "listen[0]", ep, "off this machine", "tls_mtls", "access_control")


@pytest.mark.parametrize(
    "ep", ["tcp/127.0.0.1:7447", "tcp/127.0.0.2:7447", "tcp/localhost:7447", "tcp/[::1]:7447"]
)
def test_a_loopback_listen_endpoint_needs_nothing(ep: str) -> None:
    assert load_section(TelemetryConfig, {"listen": [ep]}, "rig.toml", "telemetry").listen == (ep,)


_TLS = {"tls_cert": "rig.pem", "tls_key": "rig.key", "tls_root_ca": "ca.pem"}


@pytest.mark.parametrize(
    "extra",
    [
        {"usrpwd_dictionary": "users.txt"},  # authenticates peers, but over plain TCP
        {**_TLS, "listen": ["tls/0.0.0.0:7447"]},  # TLS authenticates the rig, not readers
        {**_TLS, "listen": ["tls/0.0.0.0:7447", "tcp/0.0.0.0:7448"], "tls_mtls": True},
    ],
    ids=["usrpwd", "tls-without-mtls", "mtls-beside-tcp"],
)
def test_passwords_or_tls_without_client_certificates_are_no_guard(extra: dict) -> None:
    _refused({"listen": ["tcp/0.0.0.0:7447"], **extra}, "off this machine", "tls_mtls")


@pytest.mark.parametrize(
    "extra",
    [{"access_control": "acl.json5"}, {**_TLS, "listen": ["tls/0.0.0.0:7447"], "tls_mtls": True}],
    ids=["acl", "mtls"],
)
def test_off_loopback_is_allowed_with_mutual_tls_or_an_acl(extra: dict) -> None:
    table = {"listen": ["tcp/0.0.0.0:7447"], **extra}  # the ACL's content: on load, below
    assert load_section(TelemetryConfig, table, "rig.toml", "telemetry").listen == (
        tuple(table["listen"])
    )


@pytest.mark.parametrize(
    "extra", [{}, {**_TLS, "listen": ["tls/127.0.0.1:7447"], "tls_mtls": True}], ids=["", "mtls"]
)
def test_multicast_scouting_is_off_loopback_and_only_an_acl_guards_it(extra: dict) -> None:
    # it binds UDP on every interface and connects to whoever answers: no TLS endpoint of
    # this side covers that
    _refused({"multicast_scouting": True, **extra}, "multicast_scouting", "access_control")


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        ({"listen": ["tls/127.0.0.1:7447"]}, ("listen[0]", "tls_cert and tls_key")),
        ({"listen": [], "connect": ["tls/127.0.0.1:7447"]}, ("connect[0]", "tls_root_ca")),
        (
            {"listen": ["tls/127.0.0.1:7447"], "tls_cert": "a", "tls_key": "b", "tls_mtls": True},
            ("tls_mtls", "tls_root_ca"),
        ),
        (
            {"listen": [], "connect": ["tls/127.0.0.1:7447"], "tls_root_ca": "c", "tls_mtls": True},
            ("tls_mtls", "tls_cert and tls_key"),
        ),
        ({"tls_cert": "a"}, ("tls_cert and tls_key",)),
        ({"tls_root_ca": "c"}, ("no listen or connect endpoint is tls/",)),
        ({"tls_mtls": True}, ("no listen or connect endpoint is tls/",)),
        ({"user": "monitor"}, ("user and password_file",)),
        ({"password_file": "pw"}, ("user and password_file",)),
    ],
)
def test_tls_and_auth_keys_must_come_together(table: dict, expected: tuple[str, ...]) -> None:
    _refused(table, *expected)


def _secret(path: Path, text: str = "0123456789abcdef0123456789abcdef", mode: int = 0o600) -> Path:
    path.write_text(text)
    path.chmod(mode)
    return path


def _rig_config(folder: Path, telemetry: str) -> Path:
    """demo.toml in ``folder`` with its [telemetry] table replaced."""
    text = (ROOT / "config/demo.toml").read_text()
    head, _, rest = text.partition("[telemetry]")
    _, _, tail = rest.partition("[log]")
    for ref in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        head = head.replace(f'"{ref}"', json.dumps((ROOT / "config" / ref).as_posix()))
    path = folder / "rig.toml"
    path.write_text(f"{head}[telemetry]\n{telemetry}\n[log]{tail}")
    return path


def test_files_are_relative_to_the_config_and_checked_on_load(tmp_path: Path) -> None:
    (tmp_path / "keys").mkdir()
    for name in ("ca.pem", "rig.pem"):
        (tmp_path / "keys" / name).write_text("-----BEGIN CERTIFICATE-----\nx\n")
    (tmp_path / "keys" / "rig.key").write_text("-----BEGIN PRIVATE KEY-----\nx\n")
    _secret(tmp_path / "keys" / "identity.secret")
    _secret(tmp_path / "keys" / "users.txt", "monitor:pw\n")
    (tmp_path / "keys" / "acl.json5").write_text(ACL_EXAMPLE.read_text())
    tel = (
        'listen = ["tls/0.0.0.0:7447"]\ntls_root_ca = "keys/ca.pem"\ntls_cert = "keys/rig.pem"\n'
        'tls_key = "keys/rig.key"\ntls_mtls = true\nusrpwd_dictionary = "keys/users.txt"\n'
        'access_control = "keys/acl.json5"\nidentity_secret = "keys/identity.secret"\n'
    )
    cfg = load_run_config(_rig_config(tmp_path, tel)).telemetry
    assert cfg.tls_cert == str(tmp_path / "keys" / "rig.pem")
    assert cfg.identity_secret == str(tmp_path / "keys" / "identity.secret")
    assert cfg.access_control == str(tmp_path / "keys" / "acl.json5")


@pytest.mark.parametrize(
    ("telemetry", "expected"),
    [
        ('identity_secret = "missing.secret"', "telemetry.identity_secret: cannot read"),
        ('identity_secret = "short.secret"', "at least 16 bytes"),
        ('identity_secret = "open.secret"', "chmod 600"),
        ('listen = []\nconnect = ["tls/127.0.0.1:7447"]\ntls_root_ca = "key.pem"',
         "telemetry.tls_root_ca: no PEM CERTIFICATE"),
        ('access_control = "bad_acl.json5"', "telemetry.access_control: Zenoh refuses it"),
        ('access_control = "off_acl.json5"', "enabled = false"),
        ('usrpwd_dictionary = "bad_users.txt"', "line 1 is not user:password"),
    ],
)  # fmt: skip
def test_bad_security_files_are_one_line_naming_the_key(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], telemetry: str, expected: str
) -> None:
    _secret(tmp_path / "short.secret", "tooshort")
    _secret(tmp_path / "open.secret", mode=0o644)
    (tmp_path / "key.pem").write_text("-----BEGIN PRIVATE KEY-----\nx\n")
    (tmp_path / "bad_acl.json5").write_text('{ rules: [{ id: "r", messages: ["shout"] }] }')
    (tmp_path / "off_acl.json5").write_text("{ enabled: false }")
    _secret(tmp_path / "bad_users.txt", "monitor pw\n")
    path = _rig_config(tmp_path, telemetry)
    code = main(["check", str(path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert str(path) in err and expected in err, err


def test_hil_check_refuses_an_open_listen_endpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _rig_config(tmp_path, 'listen = ["tcp/0.0.0.0:7447"]')
    code = main(["check", str(path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "telemetry: listen[0]: 'tcp/0.0.0.0:7447'" in err and "off this machine" in err


def test_the_shipped_acl_example_is_accepted_by_zenoh(tmp_path: Path) -> None:
    path = _rig_config(tmp_path, f'access_control = "{ACL_EXAMPLE.as_posix()}"')
    assert load_run_config(path).telemetry.access_control == str(ACL_EXAMPLE)


_OPEN_LISTEN = 'listen = ["tcp/0.0.0.0:7447"]'
_ALLOW = '{ rules: [{ id: "all", permission: "allow", flows: ["ingress", "egress"], '
_ALLOW += 'messages: ["put", "declare_subscriber", "query", "reply", "declare_queryable"], '
_ALLOW += 'key_exprs: ["**"] }]'
_WEAK_ACLS = {
    # the issue's: enabled, allow by default (Zenoh wants the three lists, even empty)
    "allow-all": ('{ enabled: true, default_permission: "allow", rules: [], subjects: [], '
                  'policies: [] }', 'default_permission "allow"'),
    "granted-by-interface": (f'{{ enabled: true, default_permission: "deny", {_ALLOW[2:]}, '
                             'subjects: [{ id: "lan", interfaces: ["eth0"] }], '
                             'policies: [{ rules: ["all"], subjects: ["lan"] }] }',
                             "subject 'lan' is granted but names no"),
    "granted-to-nobody-defined": (f'{{ enabled: true, default_permission: "deny", '
                                  f'{_ALLOW[2:]}, subjects: [], '
                                  'policies: [{ rules: ["all"], subjects: ["readers"] }] }',
                                  "subject 'readers', which subjects does not define"),
}  # fmt: skip


@pytest.mark.parametrize("acl", _WEAK_ACLS, ids=list(_WEAK_ACLS))
@pytest.mark.parametrize(
    "exposure",
    [_OPEN_LISTEN, "multicast_scouting = true", 'connect = ["tcp/10.0.0.5:7447"]'],
    ids=["listen", "scouting", "connect"],
)
def test_hil_check_refuses_an_acl_that_lets_unknown_peers_in(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], acl: str, exposure: str
) -> None:
    text, expected = _WEAK_ACLS[acl]
    (tmp_path / "acl.json5").write_text(text)
    path = _rig_config(tmp_path, f'{exposure}\naccess_control = "acl.json5"')
    code = main(["check", str(path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "off this machine and access_control does not guard it" in err, err
    assert expected in err, err


def test_the_shipped_acl_guards_an_open_endpoint_and_scouting(tmp_path: Path) -> None:
    tel = f'{_OPEN_LISTEN}\nmulticast_scouting = true\naccess_control = "{ACL_EXAMPLE.as_posix()}"'
    assert load_run_config(_rig_config(tmp_path, tel)).telemetry.multicast_scouting


def test_a_reader_may_connect_off_loopback_the_rig_guards_itself(tmp_path: Path) -> None:
    path = tmp_path / "monitor.toml"
    path.write_text('[telemetry]\nlisten = []\nconnect = ["tcp/10.0.0.5:7447"]\n')
    assert load_telemetry(path).connect == ("tcp/10.0.0.5:7447",)
    rig = _rig_config(tmp_path, 'connect = ["tcp/10.0.0.5:7447"]')  # the rig's own: refused
    with pytest.raises(ConfigError, match=r"connect\[0\]: 'tcp/10.0.0.5:7447' is reachable"):
        load_run_config(rig)


@pytest.mark.zenoh
def test_hil_check_refuses_an_acl_the_runs_session_refuses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Zenoh's parser takes it; only a session refuses it (its rules, subjects and policies
    # lists are missing). Before, hil check passed it and the run's telemetry failed.
    acl = tmp_path / "acl.json5"
    acl.write_text('{ enabled: true, default_permission: "deny" }')
    with pytest.raises(LogError, match="rules/subjects/policies"):
        open_session(TelemetryConfig(listen=(), access_control=str(acl))).close()
    path = _rig_config(tmp_path, 'access_control = "acl.json5"')
    code = main(["check", str(path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "telemetry.access_control: Zenoh refuses it" in err and "rules/subjects/policies" in err


# ---------------------------------------------------------------------- the run identity

SECRET = b"0123456789abcdef-not-a-real-secret"


def test_a_status_tag_binds_the_secret_the_key_the_challenge_and_the_payload() -> None:
    ident = identity.Identity(SECRET)
    key, challenge, payload = "hil/r/status", os.urandom(16), b'{"state": "FAULT"}'
    tag = ident.status_tag(key, challenge, payload)
    assert ident.status_ok(key, challenge, payload, tag)
    assert not ident.status_ok(key, challenge, payload, None)
    assert not ident.status_ok(key, challenge, payload, tag[:-1])
    assert not ident.status_ok(key, challenge, b'{"state": "RUNNING"}', tag)
    assert not ident.status_ok(key, os.urandom(16), payload, tag)  # a replay
    assert not ident.status_ok("hil/other/status", challenge, payload, tag)
    # The nonce's boundary is part of what is tagged: bytes moved across it do not match.
    assert not ident.status_ok(key, challenge + payload[:1], payload[1:], tag)
    other = identity.Identity(b"another secret of the same length")
    assert not other.status_ok(key, challenge, payload, tag)


def test_a_sample_tag_carries_the_run_and_a_sequence_number() -> None:
    ident = identity.Identity(SECRET)
    run = identity.new_run_id()
    signer = identity.SampleSigner(ident, run)
    first = signer.attachment("hil/r/state", b"a")
    second = signer.attachment("hil/r/state", b"b")
    assert ident.open_sample("hil/r/state", b"a", first) == (run, 0)
    assert ident.open_sample("hil/r/state", b"b", second) == (run, 1)
    assert ident.open_sample("hil/r/state", b"b", first) is None  # payload swapped
    assert ident.open_sample("hil/r/timing", b"a", first) is None  # key swapped
    renumbered = first[:8] + (5).to_bytes(8, "big") + first[16:]
    assert ident.open_sample("hil/r/state", b"a", renumbered) is None
    assert identity.Identity(b"x" * 32).open_sample("hil/r/state", b"a", first) is None
    assert ident.open_sample("hil/r/state", b"a", None) is None
    assert ident.open_sample("hil/r/state", b"a", b"junk") is None
    assert identity.new_run_id() != run
