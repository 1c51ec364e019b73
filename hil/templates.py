"""The shipped configs (``config/`` in the repository, ``hil/configs`` once installed).

``pyproject.toml`` maps the package ``hil.configs`` onto the repository's ``config/``
folder, so a wheel carries the templates and a plain ``pip install .`` runs ``hil demo``
from any folder. Relative references inside a config (``robot = "robot_arm2dof.toml"``)
resolve against the config's own folder, so they keep working wherever the copy lives.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .errors import ConfigError, LogError

#: What ``hil init`` copies: every shipped config and the files they refer to, the
#: sub-folders' too (``robots/`` holds the URDF arms, ``uncertified/`` what ``hil check``
#: refuses), so that a copy's relative references resolve as the shipped ones do.
TEMPLATE_SUFFIXES = (".toml", ".dbc", ".eds", ".json5", ".json", ".urdf")


def config_dir() -> Path:
    """The folder of the shipped configs: the installed package data, else the source tree's."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "configs", here.parent / "config"):
        if (candidate / "demo.toml").is_file():
            return candidate
    raise ConfigError("the shipped configs are missing from this installation (hil/configs)")


def shipped(name: str) -> Path:
    """The shipped config ``name`` (``demo`` or ``demo.toml``)."""
    return config_dir() / (name if Path(name).suffix else f"{name}.toml")


def resolve(path: Path) -> Path:
    """``path`` as given when it exists; a bare name (no folder) not found here is looked up
    among the shipped configs, so ``hil check demo.toml`` works from any folder."""
    if path.exists() or path.parent != Path("."):
        return path
    candidate = shipped(str(path))
    return candidate if candidate.is_file() else path


def templates() -> list[Path]:
    """The shipped files, relative to :func:`config_dir`."""
    root = config_dir()
    return sorted(
        p.relative_to(root)
        for p in root.rglob("*")
        if p.is_file() and p.suffix in TEMPLATE_SUFFIXES and "__pycache__" not in p.parts
    )


def init(dest: Path, force: bool = False) -> list[Path]:
    """Copy the templates into ``dest`` for editing; existing files are kept unless ``force``.
    A symbolic link where a copy goes (the file, or a folder of it inside ``dest``) is
    refused, ``force`` or not: writing through it would overwrite wherever it points."""
    root, files = config_dir(), templates()
    for f in files:
        link = next(
            (dest / p for p in (*reversed(f.parents[:-1]), f) if (dest / p).is_symlink()), None
        )
        if link is not None:
            raise ConfigError(
                f"{link}: a symbolic link (to {os.readlink(link)}); hil init writes through "
                "none (it would overwrite what it points to): remove it, or init another folder"
            )
    clash = [f for f in files if (dest / f).exists()]
    if clash and not force:
        more = f" and {len(clash) - 1} more" if len(clash) > 1 else ""
        raise ConfigError(f"{dest}: would overwrite {clash[0]}{more} (give --force)")
    try:
        out = []
        for f in files:
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            out.append(Path(shutil.copyfile(root / f, dest / f)))
        return out
    except OSError as exc:
        raise LogError(f"{dest}: cannot write the templates: {exc.strerror or exc}") from None
