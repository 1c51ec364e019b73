"""``hil calibrate``: each joint's zero and direction, measured with the torque off.

The drives are started as for a dry run and never enabled (``JointIO.startup(enable=
False)``): what each profile sends to read its encoders is all that goes out (SYNCs for
the SYNC profiles, stop frames for Robstride, zero commands that rest mode ignores for
MIT, RTRs for ODrive); no profile sends a torque a drive obeys. The readings are the
drives' own (motor side, before the transmission), so a wrong ``[transmission]`` cannot
bias them. Per joint:

1. the operator moves the joint to its zero pose: the motor reads ``m0``;
2. then a few degrees in the joint's positive direction: the motor reads ``m1``;
   ``direction = sign(m1 − m0)`` (a move under :data:`MIN_MOVE_DEG` of joint angle is
   refused), and ``offset_deg = −direction · m0 / ratio`` so that ``q_j(m0) = 0``.

``--zero-from-current`` takes the present pose as every joint's zero and keeps the
configured directions (no prompts: tests, or an arm held in a zero fixture). The ratio,
torque constant and wrap stay as configured: they are the hardware's, not measured here.

The operator's move is what tells a joint from its mirror image: a wrong direction
negates both the position read and the torque sent, so the loop the host sees is the
right one, stable, converging to the mirror of its target (only gravity and the
coupling between joints differ, and at a symmetric pose not at all). So the table
written records ``directions_verified = true`` only after that move (with
``--zero-from-current``: as the config said), and until then a run keeps each joint
inside its soft limits for both signs (:func:`hil.safety.sign_proof_limits`).
"""

from __future__ import annotations

import math
import re
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import CalibrationError, ConfigError
from .runconfig import RunConfig
from .telemetry.naming import numbered
from .transmission import Transmission, TransmissionConfig

#: The least joint motion (degrees) a direction is read from.
MIN_MOVE_DEG = 1.0


@dataclass(frozen=True)
class Calibration:
    transmission: TransmissionConfig
    zero_motor: tuple[float, ...]  # each motor's reading at its joint's zero (rad)


class _Drives:
    """The rig's drive groups, started with the torque off, read cycle by cycle."""

    def __init__(self, cfg: RunConfig, buses: Sequence[Any]) -> None:
        self.cfg = cfg
        self.members = [
            (prof.open_io(ctx, bus), ctx.joints) for (prof, ctx), bus in zip(cfg.contexts(), buses)
        ]
        self.cycle = 0

    def start(self) -> None:
        for io, _ in self.members:
            io.startup(self.cfg.run.startup_timeout_s, enable=False)

    def read(self) -> list[float]:
        """Every motor's position, fresh from this cycle (motor side, rig joint order)."""
        self.cycle += 1
        out = [math.nan] * self.cfg.robot.n
        timeout = max(0.2, 20 * self.cfg.run.period_s)
        for io, joints in self.members:
            io.begin_cycle(self.cycle)
            if not io.collect(self.cycle, timeout):
                raise CalibrationError(
                    f"no position within {timeout:g} s from {io.missing_joints()}"
                )
            for i, j in enumerate(joints):
                out[j] = io.q[i]
        return out

    def stop(self) -> None:
        for io, _ in self.members:
            io.disable(self.cfg.run.startup_timeout_s)


def measure(
    cfg: RunConfig,
    buses: Sequence[Any],
    prompt: Callable[[str], object] | None,
) -> Calibration:
    """Zero and direction of every joint; ``prompt`` None: the present pose is the zero."""
    n = cfg.robot.n
    tc = cfg.transmission
    tr = Transmission(tc, n)
    drives = _Drives(cfg, buses)
    drives.start()
    try:
        drives.read()  # the start-up's answers settle; this one is a cycle's own
        verified = prompt is not None or tc.directions_verified
        if prompt is None:
            zero = drives.read()
            direction = [int(d) for d in tr.direction]
        else:
            zero, direction = [0.0] * n, [1] * n
            for j in range(n):
                prompt(f"move joint {j + 1} to its zero pose, press Enter")
                zero[j] = drives.read()[j]
                prompt(f"move joint {j + 1} a few degrees in its positive direction, press Enter")
                moved = drives.read()[j] - zero[j]
                w = tr.wrap[j]
                if w:  # the shorter way round a wrapping reading
                    moved = (moved + w) % (2 * w) - w
                joint_deg = math.degrees(abs(moved) / tr.ratio[j])
                if joint_deg < MIN_MOVE_DEG:
                    raise CalibrationError(
                        f"joint {j + 1} moved {joint_deg:.2f} deg, under {MIN_MOVE_DEG:g} deg: "
                        "its direction cannot be read (move it further, or check its motor id)"
                    )
                direction[j] = 1 if moved > 0 else -1
    finally:
        drives.stop()
    offsets = tuple(
        round(math.degrees(-d * m / r), 6) + 0.0  # + 0.0: no "-0.0" in the file
        for d, m, r in zip(direction, zero, tr.ratio)
    )
    return Calibration(
        TransmissionConfig(
            ratio=tuple(tr.ratio),
            direction=tuple(direction),
            offset_deg=offsets,
            torque_constant=tc.torque_constant,
            motor_wrap_rad=tc.motor_wrap_rad,
            directions_verified=verified,
        ),
        tuple(zero),
    )


# --------------------------------------------------------------------------- the TOML


def transmission_table(tc: TransmissionConfig) -> str:
    def vec(v: Sequence[float]) -> str:
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"

    lines = [
        "[transmission]",
        "# written by hil calibrate: direction and offset_deg measured, the rest as configured",
        f"ratio = {vec(tc.ratio)}",
        "direction = [" + ", ".join(str(int(d)) for d in tc.direction) + "]",
        f"offset_deg = {vec(tc.offset_deg)}",
        f"directions_verified = {'true' if tc.directions_verified else 'false'}",
    ]
    if tc.torque_constant:
        lines.append(f"torque_constant = {vec(tc.torque_constant)}")
    if tc.motor_wrap_rad:
        lines.append(f"motor_wrap_rad = {vec(tc.motor_wrap_rad)}")
    return "\n".join(lines) + "\n"


_HEADER = re.compile(r"^\s*\[\s*transmission\s*\]\s*(#.*)?$")
_ANY_HEADER = re.compile(r"^\s*\[")


def with_transmission(text: str, tc: TransmissionConfig) -> str:
    """``text`` (a run config) with its ``[transmission]`` table replaced (or added at the
    end); everything else, comments included, as it was."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if _HEADER.match(line)), None)
    table = transmission_table(tc)
    if start is None:
        body = "".join(lines)
        return body + ("" if body.endswith("\n") or not body else "\n") + "\n" + table
    end = next((i for i in range(start + 1, len(lines)) if _ANY_HEADER.match(lines[i])), len(lines))
    tail = lines[end:]
    return "".join(lines[:start]) + table + ("\n" if tail else "") + "".join(tail)


def write(
    cfg_path: Path, out: Path | None, tc: TransmissionConfig, force: bool = False
) -> tuple[Path, Path | None]:
    """Write the new table: in place, or to ``out`` (which must not exist unless
    ``force``). A file written over is first copied to a backup of its own, never one
    already there: ``FILE.bak``, then ``FILE-2.bak``, ``FILE-3.bak``... (two in-place runs
    keep the original in ``FILE.bak``). Returns (written, backup or None)."""
    from .templates import config_dir

    try:
        text = cfg_path.read_text()
    except OSError as exc:
        raise ConfigError(f"{cfg_path}: cannot read: {exc.strerror}") from None
    new = with_transmission(text, tc)
    if out is None and cfg_path.resolve().parent == config_dir().resolve():
        raise ConfigError(
            f"{cfg_path} is a shipped config: give --out FILE (or copy it with hil init)"
        )
    target = cfg_path if out is None else out
    refuse_existing_out(out, force)
    try:
        backup = _backup(target) if target.exists() else None
        target.write_text(new)
    except OSError as exc:
        raise ConfigError(f"{target}: cannot write: {exc.strerror}") from None
    return target, backup


def refuse_existing_out(out: Path | None, force: bool) -> None:
    """``--out`` names a file that exists: ConfigError unless ``force``."""
    if out is not None and out.exists() and not force:
        raise ConfigError(
            f"--out {out}: exists; --force writes over it (the old one kept as a backup, "
            f"{out.name}.bak or the next free {out.stem}-N{out.suffix}.bak)"
        )


def _backup(path: Path) -> Path:
    """A copy of ``path`` under the first free backup name, created exclusively."""
    data = path.read_bytes()
    for candidate in numbered(path.with_name(path.name + ".bak")):
        try:
            with candidate.open("xb") as fh:
                fh.write(data)
        except FileExistsError:
            continue
        shutil.copymode(path, candidate)
        return candidate
    raise ConfigError(f"{path}: every backup name up to {candidate.name} is taken")
