"""``hil demo --inject NAME=VALUE``: ``[faults]`` keys from the command line, triggers by name
and time."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import fields
from typing import TYPE_CHECKING, Any

from ..config import MAX_DURATION_S, load_section, tomllib
from ..errors import ConfigError
from .table import FaultConfig

if TYPE_CHECKING:
    from ..runconfig import RunConfig


# ---------------------------------------------------------------------- --inject


def _trigger_names() -> dict[str, str]:
    """Short names for the triggers: ``node_dies`` for ``node_dies_at_cycle``."""
    return {
        f.name.removesuffix("_at_cycle"): f.name
        for f in fields(FaultConfig)
        if f.name.endswith("_at_cycle")
    }


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_injections(cfg: RunConfig, specs: Sequence[str]) -> RunConfig:
    """``cfg`` with ``--inject NAME[=VALUE]`` applied to its ``[faults]`` table.

    NAME is a ``[faults]`` key (``drop_rate=0.01``, ``side=host``, ``frames=state,torque``)
    or a trigger's short name (``node_dies`` for ``node_dies_at_cycle``) whose VALUE is a
    cycle or a time with an ``s`` suffix, 1 s into the run when omitted.
    """
    keys = {f.name for f in fields(FaultConfig)}
    triggers = _trigger_names()
    table: dict[str, Any] = {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg.faults).items()
    }
    period = cfg.run.period_s
    for spec in specs:
        name, eq, raw = spec.partition("=")
        name = name.strip().replace("-", "_")
        raw = raw.strip()
        if name in triggers or (name.endswith("_at_cycle") and name in keys):
            key = triggers.get(name, name)
            if not eq:
                value: Any = round(1.0 / period)
            elif raw.endswith("s") and _is_number(raw[:-1]):
                value = _cycle_at(spec, float(raw[:-1]), period)
            else:
                value = _parse_value(raw)
            table[key] = value
            continue
        if name not in keys:
            known = ", ".join(sorted(set(triggers) | keys))
            raise ConfigError(f"--inject: unknown fault {name!r} (known: {known})")
        if not eq:
            raise ConfigError(f"--inject {name}: needs a value ({name}=VALUE)")
        value = _parse_value(raw)
        if name == "frames" and isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        table[name] = value
    faults = load_section(FaultConfig, table, "--inject", "faults")
    return dataclasses.replace(cfg, faults=faults)


def _cycle_at(spec: str, t: float, period: float) -> int:
    """The cycle of a trigger time: refused unless after start-up and within a run's length."""
    if not 0 < t <= MAX_DURATION_S:
        raise ConfigError(
            f"--inject {spec}: a trigger time must be in (0, {MAX_DURATION_S:.10g}] s "
            "(cycle 0 is start-up)"
        )
    return max(1, round(t / period))


def _is_number(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False
