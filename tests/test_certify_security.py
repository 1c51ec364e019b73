"""`hil certify`'s Dask cluster is not a code runner for other local processes.

A Dask scheduler runs the pickled code a client sends (and a worker the code the scheduler
sends): the local cluster speaks TLS with throw-away credentials, serves no dashboard
unless asked, and `--scheduler` is TLS unless the user says otherwise.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import urllib.error
import urllib.request

import pytest
from test_certify import free_port, one_line_error, write

distributed = pytest.importorskip("distributed")
psutil = pytest.importorskip("psutil")

# Another local process: a client without the cluster's credentials, over plain TCP and
# over TLS with credentials of its own. It prints what happened to each attempt.
INTRUDER = textwrap.dedent(
    """
    import os, sys
    from distributed import Client
    from distributed.security import Security
    port = sys.argv[1]
    for name, addr, sec in (
        ("tcp", f"tcp://127.0.0.1:{port}", None),
        ("tls", f"tls://127.0.0.1:{port}", Security.temporary()),
    ):
        try:
            with Client(addr, timeout=3, security=sec) as c:
                print(name, "RAN", c.submit(os.getpid).result(timeout=10), flush=True)
        except Exception as exc:
            print(name, "refused", type(exc).__name__, flush=True)
    """
)
DASHBOARD_PATHS = ("/status", "/info/main/workers.html", "/metrics", "/health", "/json/index.html")


def _listening(pids: set[int]) -> set[int]:
    return {
        c.laddr.port
        for c in psutil.net_connections("inet")
        if c.status == psutil.CONN_LISTEN and c.pid in pids
    }


def _serves_a_page(port: int) -> list[str]:
    served = []
    for path in DASHBOARD_PATHS:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5):
                served.append(path)
        except urllib.error.HTTPError:  # 404: nothing there
            pass
        except OSError:  # a TLS listener drops a plain HTTP request
            pass
    return served


@pytest.mark.slow
def test_the_local_cluster_runs_nothing_for_another_process_and_has_no_dashboard() -> None:
    from hil.certify.campaign import _client

    with _client(None, 1) as client:
        scheme, _, rest = client.scheduler.address.partition("://")
        assert scheme == "tls" and rest.startswith("127.0.0.1:")
        worker_pid = client.submit(os.getpid).result()  # its own client: served
        assert worker_pid != os.getpid()
        port = rest.rpartition(":")[2]
        intruder = subprocess.run(
            [sys.executable, "-c", INTRUDER, port],
            capture_output=True,
            text=True,
            timeout=120,
        )
        lines = intruder.stdout.splitlines()
        assert [ln.split()[:2] for ln in lines] == [["tcp", "refused"], ["tls", "refused"]], (
            intruder.stdout + intruder.stderr
        )
        tree = {os.getpid(), *(p.pid for p in psutil.Process().children(recursive=True))}
        ports = _listening(tree)
        assert ports and 8787 not in ports
        pages = {p: _serves_a_page(p) for p in ports}
        assert not any(pages.values()), pages


def test_a_plain_tcp_scheduler_is_refused_without_the_insecure_option(tmp_path, capsys):
    p = write(tmp_path, "")
    with socket.socket() as server:  # a "scheduler" that records whether anyone came
        server.bind(("127.0.0.1", 0))
        server.listen()
        server.setblocking(False)
        addr = f"tcp://127.0.0.1:{server.getsockname()[1]}"
        one_line_error(
            capsys,
            ["certify", str(p), "--runs", "5", "--duration", "0.1", "--scheduler", addr],
            2,
            addr,
            "--insecure-scheduler",
            "tls://",
        )
        with pytest.raises(BlockingIOError):
            server.accept()  # nobody connected


def test_insecure_and_dashboard_options_only_where_they_apply(tmp_path, capsys):
    p = write(tmp_path, "")
    base = ["certify", str(p), "--runs", "5", "--duration", "0.1"]
    one_line_error(capsys, [*base, "--insecure-scheduler"], 2, "--scheduler tcp://")
    one_line_error(capsys, [*base, "--workers", "0", "--dashboard"], 2, "--dashboard")
    tls = f"tls://127.0.0.1:{free_port()}"
    one_line_error(
        capsys, [*base, "--scheduler", tls, "--dashboard"], 2, "--dashboard", "--scheduler"
    )


def test_a_tls_scheduler_without_credentials_is_one_line(tmp_path, capsys, monkeypatch):
    for var in list(os.environ):
        if var.startswith("DASK_DISTRIBUTED__COMM__TLS"):
            monkeypatch.delenv(var)
    p = write(tmp_path, "")
    addr = f"tls://127.0.0.1:{free_port()}"
    one_line_error(
        capsys,
        ["certify", str(p), "--runs", "5", "--duration", "0.1", "--scheduler", addr],
        2,
        addr,
        "no TLS credentials",
    )
