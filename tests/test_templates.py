"""The shipped configs travel with the package and are found from any folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest
from setuptools import find_packages

from hil.cli import main
from hil.config import read_toml
from hil.templates import config_dir, resolve

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = sorted(p.name for p in (ROOT / "config").glob("*.toml"))


def test_the_package_list_names_every_package_of_the_tree() -> None:
    """pyproject lists its packages (to map hil.configs); a new sub-package must be added."""
    listed = set(read_toml(ROOT / "pyproject.toml")["tool"]["setuptools"]["packages"])
    found = set(find_packages(str(ROOT), include=["hil*", "firmware_sim*"]))
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"
    assert listed - found == {"hil.configs"}


def test_a_bare_name_resolves_to_the_shipped_config_from_another_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert resolve(Path("demo.toml")) == config_dir() / "demo.toml"
    (tmp_path / "demo.toml").write_text("")  # a file here wins over the shipped one
    assert resolve(Path("demo.toml")) == Path("demo.toml")
    assert resolve(Path("sub/demo.toml")) == Path("sub/demo.toml")  # a path is taken as given


def test_init_writes_editable_copies_that_check_and_refuses_to_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    dest = tmp_path / "rig"
    assert main(["init", str(dest)]) == 0
    assert sorted(p.name for p in dest.glob("*.toml")) == SHIPPED
    assert (dest / "cia402_drive.eds").read_bytes() == (
        ROOT / "config/cia402_drive.eds"
    ).read_bytes()
    assert main(["check", str(dest / "sim_cia402.toml")]) == 0  # its relative refs resolve
    # The URDF arms' robot files and URDFs live in robots/: copied, the copies check (they
    # were left out, and "robots/arm2dof_urdf.toml: config file not found").
    shipped = {p.relative_to(ROOT / "config") for p in (ROOT / "config").rglob("*.urdf")}
    assert shipped and shipped <= {p.relative_to(dest) for p in dest.rglob("*.urdf")}
    for name in ("arm2dof_urdf.toml", "arm3dof.toml", "ur5e.toml"):
        assert main(["check", str(dest / name)]) == 0, name
    (dest / "demo.toml").write_text("# mine\n")
    capsys.readouterr()
    assert main(["init", str(dest)]) == 2
    err = capsys.readouterr().err
    assert "would overwrite" in err and "--force" in err and len(err.splitlines()) == 1
    assert (dest / "demo.toml").read_text() == "# mine\n"
    assert main(["init", str(dest), "--force"]) == 0
    assert (dest / "demo.toml").read_text() == (ROOT / "config/demo.toml").read_text()


def _deps_without_hil(tmp_path: Path) -> Path:
    """This venv's site-packages minus the editable hil, as PYTHONPATH for the fresh venv."""
    site = Path(next(p for p in sys.path if p.endswith("site-packages")))
    deps = tmp_path / "deps"
    deps.mkdir()
    for entry in site.iterdir():
        name = entry.name.lower()
        if name.startswith(("hil", "__editable__", "firmware_sim")) or name.endswith(".pth"):
            continue
        (deps / entry.name).symlink_to(entry)
    return deps


def _pythonpath(tmp_path: Path) -> str:
    """The deps, and the prefix that cmeel's .pth (Pinocchio's wheels) would add to a site dir:
    a folder on PYTHONPATH has its .pth files ignored."""
    deps = _deps_without_hil(tmp_path)
    cmeel = sorted((deps / "cmeel.prefix" / "lib").glob("python*/site-packages"))
    return os.pathsep.join([str(deps), *map(str, cmeel)])


@pytest.mark.slow
def test_a_non_editable_install_runs_the_main_job_from_any_folder(tmp_path: Path) -> None:
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    env = {**os.environ, "PYTHONPATH": _pythonpath(tmp_path)}
    # A wheel built from a copy of the source tree (no stale build/ of the tree's own), with
    # setuptools from the configured index; not editable.
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".*", "build", "dist", "logs", "out", "*.egg-info", "__pycache__"))  # fmt: skip
    subprocess.run(
        [py, "-m", "pip", "install", "-q", "--no-deps", str(src)],
        check=True, cwd=tmp_path, capture_output=True, timeout=300,
    )  # fmt: skip
    work = tmp_path / "elsewhere"
    work.mkdir()
    hil = env_dir / "bin" / "hil"

    def run(*args: str) -> str:
        r = subprocess.run(
            [hil, *args], env=env, cwd=work, capture_output=True, text=True, timeout=180
        )
        assert r.returncode == 0, f"hil {' '.join(args)}: {r.stderr}"
        return r.stdout

    where = subprocess.run(
        [py, "-c", "import hil.templates as t; print(t.config_dir())"],
        env=env, cwd=work, capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    assert Path(where).is_relative_to(env_dir), where  # the installed copy, not the source
    run("demo", "--lockstep", "--duration", "1", "--no-telemetry")
    (log,) = (work / "logs").glob("*.mcap")
    assert "spsdc-ga" in run("replay", str(log))
    for name in SHIPPED:
        assert run("check", name).rstrip().endswith(": ok")


@pytest.mark.parametrize("where", ["demo.toml", "robots", "dangling demo.toml"])
def test_init_force_never_writes_through_a_symlink(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    """A link in the folder (to a file of the user's, a folder elsewhere, or nowhere yet):
    one line, exit 2, the target untouched and nothing created."""
    dest, elsewhere = tmp_path / "rig", tmp_path / "elsewhere"
    assert main(["init", str(dest)]) == 0
    elsewhere.mkdir()
    precious = elsewhere / "precious.txt"
    precious.write_text("keep me\n")
    name = where.split()[-1]
    link = dest / name
    shutil.rmtree(link) if link.is_dir() else link.unlink()
    target = {"demo.toml": precious, "robots": elsewhere}.get(where, elsewhere / "new.toml")
    link.symlink_to(target)
    capsys.readouterr()
    assert main(["init", str(dest), "--force"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert f"{link}: a symbolic link" in line
    assert precious.read_text() == "keep me\n"
    assert sorted(p.name for p in elsewhere.iterdir()) == ["precious.txt"]
