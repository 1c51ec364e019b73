"""``urdf``: any serial arm of revolute joints from a URDF, with Pinocchio (``pip install pin``).

``[robot.params] urdf`` names the file (relative to the robot file); ``[robot] joints``
are the actuated joints, URDF names in order; the URDF's other movable joints are locked
at 0. What the robot file leaves out is taken from the URDF (:func:`complete`):
``torque_bounds`` from the effort limits, ``joint_ranges_deg`` from the position limits,
``theta`` from the inertials, Property 1 computed (:func:`property1`).

**Gravity parameters.** Pinocchio's joint-torque regressor ``Y(q, 0, 0)`` (n × 10 per
body) gives ``g(q) = Y π``; only each body's mass and first moment ``m c`` (4 columns)
enter gravity. Their columns, stacked over random configurations, are reduced by QR with
column pivoting: the first ``p`` pivoted columns whose ``|R_kk|`` exceed
``RANK_TOL · |R_00|`` are the base parameters, the others their combinations
``Y_d = Y_b β`` (``β = R_1⁻¹ R_2``), so ``G(q) = Y_b(q)`` and ``θ = π_b + β π_d`` give
``G(q) θ = g(q)`` exactly. ``ϒ(q)`` is Pinocchio's potential-energy regressor on the same
columns minus its value at ``q*``: ``∂(ϒθ)/∂q = gᵀ``, and ``ϒ_d − ϒ_b β`` is constant,
so zero, once ``ϒ(q*) = 0``.
"""

from __future__ import annotations

import math
import os
import re
import sys
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import IO, Any

import numpy as np

from .bounds import Range, RegressorSup, sample_points, sampled_regressor_sup
from .config import Property1, RobotConfig, require
from .errors import ConfigError
from .model import RobotModel
from .plugins import RobotModelPlugin
from .regulation import Dynamics, property1_of

#: Relative rank tolerance of the base-parameter QR (|R_kk| / |R_00|).
RANK_TOL = 1e-8
#: Configurations sampled for the base parameters, and for Property 1.
BASE_SAMPLES = 40
P1_SAMPLES = 2000
#: Stated margin on the sampled Property 1 bounds: μ_m lowered, μ_M and k_c raised by it.
P1_MARGIN = 0.05
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
#: Relative slack on the triangle inequality of principal moments (rounded file values).
TRIANGLE_TOL = 1e-6
#: A decimal number as urdfdom reads one (no nan, inf, hex or digit separators).
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


@dataclass(frozen=True)
class UrdfParams:
    """``[robot.params]``: the URDF file (relative to the robot file), and optionally the
    known uncertainty of its inertials, from which the θ bound of (3a) is computed
    (:meth:`Chain.theta_box`) instead of being stated in ``[robot]``: each link's mass
    within ``±mass_uncertainty`` (relative), each coordinate of its centre of mass within
    ``±com_uncertainty_m``."""

    urdf: str
    mass_uncertainty: float | None = None
    com_uncertainty_m: float | None = None

    def __post_init__(self) -> None:
        require(bool(self.urdf), "urdf must name a file")
        require(
            self.mass_uncertainty is None or 0 <= self.mass_uncertainty < 1,
            "mass_uncertainty must be in [0, 1)",
        )
        require(
            self.com_uncertainty_m is None or self.com_uncertainty_m >= 0,
            "com_uncertainty_m must be >= 0",
        )

    @property
    def per_link(self) -> bool:
        return self.mass_uncertainty is not None or self.com_uncertainty_m is not None


def _pin() -> Any:
    try:
        import pinocchio
    except ImportError:
        raise ConfigError(
            "robot model 'urdf' needs Pinocchio: pip install -e '.[urdf]' (package pin)"
        ) from None
    return pinocchio


#: The largest URDF read: 19 times the largest real robot's found (example-robot-data:
#: TIAGo dual 211 kB, PR2 133 kB, TALOS 109 kB; the shipped UR5e 4.5 kB). Beyond it the
#: time grows without bound: 4 MB of 16 000 small links takes `hil check` 6.3 s (1.8 s
#: for the shipped arm), 50 MB of 197 000 was still being read after 10 minutes.
URDF_MAX_BYTES = 4_000_000


def _refuse(path: Path, what: str, fix: str) -> ConfigError:
    return ConfigError(f"robot.params.urdf: {path}: {what}: {fix}")


def _floats(
    path: Path,
    owner: str,
    el: ET.Element | None,
    attr: str,
    n: int,
    fix: str,
    required: bool = True,
) -> list[float]:
    """``attr`` of ``el`` as ``n`` finite numbers ([]: absent and not required). urdfdom
    drops an inertial it cannot read (printing an error, loading the rest of the arm), so a
    bad number must be refused here."""
    text = None if el is None else el.get(attr)
    if el is None or text is None:
        if required:
            raise _refuse(path, f"{owner} <{attr if el is None else el.tag}> has no {attr}", fix)
        return []
    parts = text.split()
    vals = [float(v) for v in parts if _NUMBER.fullmatch(v)]
    if len(parts) != n or len(vals) != n or not all(map(math.isfinite, vals)):
        what = "a finite number" if n == 1 else f"{n} finite numbers"
        raise _refuse(path, f'{owner} <{el.tag} {attr}="{text}"> is not {what}', fix)
    return vals


def _number(
    path: Path, owner: str, el: ET.Element, attr: str, fix: str, at_least: float | None = 0.0
) -> float:
    """A required finite number ``>= at_least`` (``> 0`` when ``at_least`` is None)."""
    v = _floats(path, owner, el, attr, 1, fix)[0]
    if (v <= 0) if at_least is None else (v < at_least):
        bound = "> 0" if at_least is None else f">= {at_least:g}"
        raise _refuse(path, f'{owner} <{el.tag} {attr}="{el.get(attr)}"> is not {bound}', fix)
    return v


def _inertial(path: Path, owner: str, inertial: ET.Element) -> float:
    """One link's <inertial>, its mass returned (kg). ROS URDF spec, link/inertial: one
    <mass value>, one <inertia ixx..izz> about the centre of mass, an optional <origin>;
    a rigid body's inertia is positive definite, its principal moments obey a + b >= c."""
    for attr in ("xyz", "rpy"):  # spec, origin: three numbers each, default zeros
        _floats(path, owner, inertial.find("origin"), attr, 3, f"give {attr} as 3 numbers", False)
    if len(inertial.findall("mass")) != 1:
        raise _refuse(path, f"{owner} <inertial> needs one <mass>", 'write <mass value="KG"/>')
    mass = _number(
        path, owner, inertial.findall("mass")[0], "value", "give its mass in kg, > 0", None
    )
    if len(inertial.findall("inertia")) != 1:
        fix = "write <inertia ixx=.. ixy=.. ixz=.. iyy=.. iyz=.. izz=../> (kg m^2)"
        raise _refuse(path, f"{owner} <inertial> needs one <inertia>", fix)
    el = inertial.findall("inertia")[0]
    fix = "give the inertia about the centre of mass in kg m^2"
    xx, yy, zz = (_number(path, owner, el, k, fix, None) for k in ("ixx", "iyy", "izz"))
    xy, xz, yz = (_floats(path, owner, el, k, 1, fix)[0] for k in ("ixy", "ixz", "iyz"))
    ev = np.linalg.eigvalsh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
    moments = f"principal moments {', '.join(f'{v:.4g}' for v in ev)} kg m^2"
    if ev[0] <= 0:
        what = f"{owner} <inertia> is not positive definite ({moments})"
        raise _refuse(path, what, "ixy, ixz, iyz are too large for ixx, iyy, izz")
    if ev[0] + ev[1] < ev[2] * (1 - TRIANGLE_TOL):
        what = f"{owner} <inertia> {moments} break the triangle inequality a + b >= c"
        raise _refuse(path, what, "no rigid body has them: check ixx..izz")
    return mass


def _joint(path: Path, owner: str, joint: ET.Element, actuated: bool) -> None:
    """ROS URDF spec, joint: <origin> (3 + 3 numbers), <axis xyz> (unused by fixed and
    floating joints; a direction: not zero); for an actuated joint <limit> (lower, upper
    default 0; effort, velocity required, >= 0) and <dynamics> (damping, friction >= 0)."""
    for attr in ("xyz", "rpy"):
        _floats(path, owner, joint.find("origin"), attr, 3, f"give {attr} as 3 numbers", False)
    axis = joint.find("axis")
    if axis is not None and joint.get("type") not in ("fixed", "floating"):
        fix = "give its direction as 3 numbers, not all zero"
        if not any(_floats(path, owner, axis, "xyz", 3, fix)):
            raise _refuse(path, f'{owner} <axis xyz="{axis.get("xyz")}"> is zero', fix)
    if not actuated:
        return
    limit = joint.find("limit")
    if limit is None:
        if joint.get("type") in ("revolute", "prismatic"):
            fix = 'add <limit lower=".." upper=".." effort=".." velocity=".."/>'
            raise _refuse(path, f"{owner} has no <limit>", fix)
        return
    lo, hi = (
        (_floats(path, owner, limit, k, 1, f"give {k} in rad", False) or [0.0])[0]
        for k in ("lower", "upper")
    )
    if not lo < hi:  # the arm's joint range: an actuated joint must move
        what = f'{owner} <limit lower="{lo:g}" upper="{hi:g}"> is an empty range'
        raise _refuse(path, what, "give lower < upper (rad)")
    _number(path, owner, limit, "effort", "give its torque limit in N m, >= 0")
    _number(path, owner, limit, "velocity", "give its speed limit in rad/s, >= 0")
    dyn = joint.find("dynamics")
    for k in ("damping", "friction"):
        if dyn is not None and dyn.get(k) is not None:
            _number(path, owner, dyn, k, f"give {k} as a number >= 0")


def validate_urdf(path: Path, joints: Sequence[str]) -> dict[str, float]:
    """Refuse, before Pinocchio reads the file, what urdfdom would drop (printing errors
    but loading the rest: an arm lighter than the file says) or load as a wrong arm.

    Returns each link's mass from the XML, for :func:`_check_masses`. Rules from the ROS
    URDF XML specification (wiki.ros.org/urdf/XML/link, /joint): see :func:`_inertial`
    and :func:`_joint`.
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise _refuse(path, f"cannot read it ({exc.strerror})", "make it readable") from None
    if size > URDF_MAX_BYTES:
        raise _refuse(
            path,
            f"{size / 1e6:.1f} MB, beyond the {URDF_MAX_BYTES / 1e6:g} MB a robot's URDF "
            "needs (the largest known are a few hundred kB)",
            "give the robot's own URDF (meshes stay in their files)",
        )
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise _refuse(path, f"malformed URDF, not well-formed XML ({exc})", "fix it") from None
    except OSError as exc:
        raise _refuse(path, f"cannot read it ({exc.strerror})", "make it readable") from None
    if root.tag != "robot":  # spec: the root element of a URDF is <robot>
        raise _refuse(path, f"malformed URDF, root <{root.tag}>", "a URDF is one <robot>")
    masses: dict[str, float] = {}
    for link in root.findall("link"):
        owner, inertials = f"link {link.get('name')!r}", link.findall("inertial")
        if len(inertials) > 1:  # spec: a link has an optional inertial, one
            raise _refuse(path, f"{owner} has {len(inertials)} <inertial>", "keep one")
        if inertials:
            masses[str(link.get("name"))] = _inertial(path, owner, inertials[0])
    for joint in root.findall("joint"):
        _joint(path, f"joint {joint.get('name')!r}", joint, joint.get("name") in joints)
    return masses


@contextmanager
def _stderr_into(sink: IO[bytes]) -> Iterator[None]:
    """File descriptor 2 into ``sink`` (urdfdom writes its errors there, from C++), always
    restored: hil's own line is the only one a bad input prints."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2: nothing to keep clean
        yield
        return
    try:
        os.dup2(sink.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _build_model(pin: Any, path: Path) -> Any:
    """Pinocchio's model of the file; a refusal carries urdfdom's first error, not its
    multi-line report."""
    with tempfile.TemporaryFile() as sink:
        try:
            with _stderr_into(sink):
                return pin.buildModelFromUrdf(str(path))
        except Exception as exc:  # Pinocchio raises ValueError/RuntimeError with XML detail
            sink.seek(0)
            said = [ln.strip() for ln in sink.read().decode(errors="replace").splitlines()]
            said = [ln for ln in said if ln and not ln.startswith("at line")]
            errors = [ln.removeprefix("Error:").strip() for ln in said if ln.startswith("Error:")]
            detail = (errors or said or str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise _refuse(path, f"malformed URDF ({detail})", "fix the file") from None


def _check_masses(pin: Any, full: Any, path: Path, masses: dict[str, float]) -> None:
    """Defence in depth: every inertial of the XML is in Pinocchio's model, with its mass
    (links fixed to one another are one body: their masses summed)."""
    bodies: dict[int, list[str]] = {}
    for link in masses:
        fid = full.getFrameId(link, pin.BODY)
        if fid >= len(full.frames):
            raise _refuse(path, f"link {link!r} is not in Pinocchio's model", "connect it")
        bodies.setdefault(full.frames[fid].parentJoint, []).append(link)
    for j, links in bodies.items():
        want, got = sum(masses[k] for k in links), float(full.inertias[j].mass)
        if not math.isclose(got, want, rel_tol=1e-9):
            what = (
                f"link {' + '.join(map(repr, links))}: mass {want:g} kg in the XML,"
                f" {got:g} kg in Pinocchio's model (urdfdom dropped or changed an <inertial>)"
            )
            raise _refuse(path, what, "check the link's <inertial>")


class Chain:
    """A URDF reduced to its actuated joints, with its gravity base parameters."""

    def __init__(self, path: Path, joints: Sequence[str]) -> None:
        pin = _pin()
        for i, name in enumerate(joints):  # a repeated name made Pinocchio's arrays 1-D
            if not name.strip():
                raise ConfigError(f"robot.joints[{i}] is empty: name a joint of {path.name}")
            if name in joints[:i]:
                raise ConfigError(
                    f"robot.joints[{i}]: {name!r} is listed twice: list each actuated joint"
                    " once, in the URDF's order"
                )
        if not path.is_file():
            raise ConfigError(f"robot.params.urdf: {path}: file not found")
        masses = validate_urdf(path, joints)
        full = _build_model(pin, path)
        _check_masses(pin, full, path, masses)
        names = list(full.names)
        for name in joints:
            if name not in names:
                movable = ", ".join(n for n in names[1:]) or "none"
                raise ConfigError(
                    f"robot.joints: {name!r} is not a joint of {path.name} (movable joints:"
                    f" {movable})"
                )
            jm = full.joints[full.getJointId(name)]
            if jm.shortname() not in _REVOLUTE:
                kind = (
                    "continuous"
                    if jm.nq == 2
                    else ("prismatic" if "P" in jm.shortname() else jm.shortname())
                )
                raise ConfigError(
                    f"robot.joints: {name!r} in {path.name} is a {kind} joint; the urdf model"
                    " supports revolute joints with limits only"
                )
        lock = [full.getJointId(n) for n in names[1:] if n not in joints]
        model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        order = [model.idx_qs[model.getJointId(n)] for n in joints]
        if order != sorted(order):
            in_urdf = [n for _, n in sorted(zip(order, joints))]
            raise ConfigError(f"robot.joints: list them in the URDF's order ({', '.join(in_urdf)})")
        self.pin = pin
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self.lower = np.array(model.lowerPositionLimit, dtype=float)
        self.upper = np.array(model.upperPositionLimit, dtype=float)
        self.effort = np.array(model.effortLimit, dtype=float)
        self.damping = np.array(model.damping, dtype=float)
        self.friction = np.array(model.friction, dtype=float)
        bodies = model.njoints - 1
        # mass and first moment of each body: columns 10 k .. 10 k + 3 of the regressor
        self.cols = np.array([10 * k + c for k in range(bodies) for c in range(4)])
        pi = np.concatenate([model.inertias[k + 1].toDynamicParameters() for k in range(bodies)])
        rng = np.random.default_rng(0)
        zero = np.zeros(self.n)
        W = np.vstack(
            [
                pin.computeJointTorqueRegressor(model, self.data, q, zero, zero)[:, self.cols]
                for q in rng.uniform(-math.pi, math.pi, (BASE_SAMPLES, self.n))
            ]
        )
        picked = pivoted_qr_columns(W, RANK_TOL)
        if not picked:
            raise ConfigError(f"robot.params.urdf: {path.name}: no joint carries gravity")
        p = len(picked)
        self.base = np.sort(np.array(picked))
        dep = np.setdiff1d(np.arange(len(self.cols)), self.base)
        beta = np.linalg.lstsq(W[:, self.base], W[:, dep], rcond=None)[0]
        # in N m as the paper's θ (eq. 14): G(q) = Y(q)/|g|, θ = |g| × (mass, first moment)
        self.g = float(np.linalg.norm(model.gravity.linear))
        if self.g == 0.0:
            raise ConfigError(f"robot.params.urdf: {path.name}: the model has no gravity")
        pg = pi[self.cols] * self.g
        # θ = A π_g over the gravity columns: the base ones, plus β times the others
        self.A = np.zeros((len(picked), len(self.cols)))
        self.A[np.arange(len(picked)), self.base] = 1.0
        self.A[:, dep] = beta
        self.masses = np.array([model.inertias[k + 1].mass for k in range(bodies)])
        self.coms = np.array([model.inertias[k + 1].lever for k in range(bodies)])
        theta = pg[self.base] + beta @ pg[dep]
        # rounding residue of a parameter that is zero by symmetry (a centred link) is 0
        theta[np.abs(theta) < 1e-12 * np.abs(theta).max()] = 0.0
        self.theta = theta
        self.p = p
        self.base_cols = self.cols[self.base]
        #: Sampled results per joint-range box: computed once per process.
        self.cache: dict[tuple[Any, ...], Any] = {}

    def theta_box(self, mass_rel: float, com_m: float) -> np.ndarray:
        """``max |θ_j|`` over links' masses within ``±mass_rel`` and centres of mass within
        ``±com_m`` per coordinate: interval arithmetic on ``θ = A π`` (each ``m c`` as the
        product of its two intervals, taken independently: a valid, conservative box)."""
        m_lo, m_hi = self.masses * (1 - mass_rel), self.masses * (1 + mass_rel)
        lo, hi = [], []
        for k in range(len(self.masses)):
            lo.append(m_lo[k])
            hi.append(m_hi[k])
            for c in self.coms[k]:
                corners = [a * b for a in (m_lo[k], m_hi[k]) for b in (c - com_m, c + com_m)]
                lo.append(min(corners))
                hi.append(max(corners))
        lo_a, hi_a = np.array(lo) * self.g, np.array(hi) * self.g
        mid, rad = self.A @ ((lo_a + hi_a) / 2), np.abs(self.A) @ ((hi_a - lo_a) / 2)
        box: np.ndarray = np.abs(mid) + rad
        return box

    def potential_row(self, q: np.ndarray) -> np.ndarray:
        row = self.pin.computePotentialEnergyRegressor(self.model, self.data, q)
        return np.asarray(row).reshape(-1)[self.base_cols] / self.g

    def inertia(self, q: np.ndarray) -> np.ndarray:
        M = self.pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return np.array(self.pin.computeGeneralizedGravity(self.model, self.data, q))


def pivoted_qr_columns(W: np.ndarray, tol: float) -> list[int]:
    """Columns QR with column pivoting (Businger–Golub) takes while ``|R_kk| > tol |R_00|``."""
    A = np.array(W, dtype=float)
    picked: list[int] = []
    norms = np.einsum("ij,ij->j", A, A)
    first = 0.0
    for _ in range(min(A.shape)):
        norms[picked] = -1.0
        k = int(np.argmax(norms))
        r = math.sqrt(max(norms[k], 0.0))
        if not picked:
            first = r
        if r <= tol * first or r == 0.0:
            break
        picked.append(k)
        qk = A[:, k] / r
        A -= np.outer(qk, qk @ A)  # remove the new direction from every column
        norms = np.einsum("ij,ij->j", A, A)
    return picked


@lru_cache(maxsize=16)
def _chain(path: str, mtime: float, joints: tuple[str, ...]) -> Chain:
    return Chain(Path(path), joints)


def chain_of(robot: RobotConfig) -> Chain:
    path = Path(robot.params.urdf)
    try:
        mtime = os.stat(path).st_mtime
    except OSError:
        mtime = 0.0
    return _chain(str(path), mtime, tuple(robot.joints))


def chain_dynamics(chain: Chain) -> Dynamics:
    """Pinocchio's CRBA ``H(q)`` and the URDF joints' damping, one per chain (so what is
    computed of them is kept with the chain, as its other sampled figures are)."""
    if ("dynamics",) not in chain.cache:

        def inertia(q: Sequence[float]) -> np.ndarray:
            return chain.inertia(np.asarray(q, dtype=float))

        damping = tuple(float(f) for f in chain.damping)
        chain.cache[("dynamics",)] = Dynamics(inertia, damping, "the URDF (Pinocchio CRBA)")
    dyn: Dynamics = chain.cache[("dynamics",)]
    return dyn


def property1(chain: Chain, ranges: Sequence[tuple[float, float]]) -> tuple[Property1, str]:
    """Property 1 over ``P1_SAMPLES`` configurations of the ranges, with ``P1_MARGIN``.

    ``μ_m, μ_M``: extreme eigenvalues of ``H(q)``. ``k_c``: ``C(q, v) = Σ_k C_k(q) v_k``, so
    ``‖C(q, v)‖ ≤ sqrt(Σ_k ‖C_k(q)‖²) ‖v‖`` (Cauchy–Schwarz); its largest value found.
    ``f_m, f_M``: the URDF joints' viscous damping, exact. Sampled extremes can miss a
    narrow extremum (by 6 % for bench/bench_models.py's 7-DOF chain): the eigenvalues'
    are refined from the best samples (:func:`hil.regulation.property1_of`, the search
    ``hil check`` holds a stated Property 1 to); the margin covers small misses, not a
    guarantee.
    """
    key = ("property1", tuple(ranges))
    if key not in chain.cache:
        chain.cache[key] = _property1(chain, ranges)
    hit: tuple[Property1, str] = chain.cache[key]
    return hit


def _property1(chain: Chain, ranges: Sequence[tuple[float, float]]) -> tuple[Property1, str]:
    pin = chain.pin
    n = chain.n
    pts, _ = sample_points(ranges, P1_SAMPLES)
    lo, hi, kc = math.inf, 0.0, 0.0
    eye = np.eye(n)
    for q in pts:
        qa = np.array(q)
        ev = np.linalg.eigvalsh(chain.inertia(qa))
        lo, hi = min(lo, ev[0]), max(hi, ev[-1])
        s = 0.0
        for k in range(n):
            Ck = pin.computeCoriolisMatrix(chain.model, chain.data, qa, eye[k])
            s += float(np.linalg.norm(Ck, 2)) ** 2
        kc = max(kc, math.sqrt(s))

    # the eigenvalues' extremes refined from the best samples, as hil check finds them
    refined = property1_of(chain_dynamics(chain), n, ranges)
    lo, hi = min(lo, refined["mu_m"]), max(hi, refined["mu_M"])
    f = chain.damping
    if not (f > 0).all():
        bad = [i for i, v in enumerate(f) if not v > 0]
        raise ConfigError(
            f"robot.property1: joint {bad[0] + 1} has no damping in the URDF (<dynamics"
            " damping=...>), so f_m is unknown: add it there or state [robot.property1]"
        )
    m = P1_MARGIN
    p1 = Property1(
        float(lo * (1 - m)), float(hi * (1 + m)), kc * (1 + m), float(f.min()), float(f.max())
    )
    how = (
        f"Property 1 computed from the URDF: mu_m = {p1.mu_m:.4g}, mu_M = {p1.mu_M:.4g} kg m^2"
        f" (eigenvalues of H(q), refined by a pattern search), k_c = {p1.k_c:.4g} kg m^2"
        f" (sqrt(sum_k |C_k(q)|^2)), each the extreme of {len(pts)} sampled q in the joint"
        f" ranges with a {100 * m:g} % margin;"
        f" f_m = {p1.f_m:.4g}, f_M = {p1.f_M:.4g} kg m^2/s (URDF joint damping)"
    )
    return p1, how


def complete(robot: RobotConfig, source: Path | str) -> RobotConfig:
    """Resolve the URDF and fill what the robot file left to it; say how each was obtained."""
    urdf = Path(robot.params.urdf)
    if not urdf.is_absolute():  # absolute once resolved: a log's copy finds it from anywhere
        urdf = (Path(source).parent / urdf).resolve()
    robot = replace(robot, params=replace(robot.params, urdf=str(urdf)))
    chain = chain_of(robot)
    notes: list[str] = [
        f"theta: {chain.p} base gravity parameters of {urdf.name} (QR with pivoting, rank"
        f" tolerance {RANK_TOL:g} relative)"
        + ("" if robot.theta else ", values from its inertials")
    ]
    changes: dict[str, Any] = {}
    if not robot.theta:
        changes["theta"] = tuple(float(v) for v in chain.theta)
    elif len(robot.theta) != chain.p:
        raise ConfigError(
            f"robot.theta: the URDF has {chain.p} base parameters, got {len(robot.theta)}"
        )
    params = robot.params
    if params.per_link:
        mu, dc = params.mass_uncertainty or 0.0, params.com_uncertainty_m or 0.0
        theta = np.array(changes.get("theta", robot.theta))
        box = tuple(float(v) for v in np.maximum(chain.theta_box(mu, dc), np.abs(theta)))
        # A config completed before (a log's recorded one) states this very bound: taken.
        if robot.theta_uncertainty is not None or robot.theta_max not in (None, box):
            raise ConfigError(
                "robot.params: mass_uncertainty/com_uncertainty_m give the theta bound; do not"
                " also state theta_max or theta_uncertainty"
            )
        changes["theta_max"] = box
        notes.append(
            f"theta bound: links' masses within +-{100 * mu:g} %, centres of mass within"
            f" +-{dc:g} m per coordinate (robot.params), by interval arithmetic on theta"
        )
    if not robot.torque_bounds:
        if not (chain.effort > 0).all():
            raise ConfigError("robot.torque_bounds: the URDF gives no effort limit; state them")
        changes["torque_bounds"] = tuple(float(v) for v in chain.effort)
        notes.append("torque bounds T: the URDF's effort limits")
    if robot.joint_ranges_deg is None:
        changes["joint_ranges_deg"] = tuple(
            (math.degrees(lo), math.degrees(hi)) for lo, hi in zip(chain.lower, chain.upper)
        )
        notes.append("joint ranges: the URDF's position limits")
    if not robot.q_star_deg:
        changes["q_star_deg"] = (0.0,) * chain.n
    robot = replace(robot, **changes) if changes else robot
    _check_gravity_covered(chain, robot)
    if robot.property1 is None:
        ranges = [(math.radians(lo), math.radians(hi)) for lo, hi in robot.joint_ranges_deg or ()]
        p1, how = property1(chain, ranges)
        robot = replace(robot, property1=p1)
        notes.append(how)
    return replace(robot, notes=tuple(notes))


def _check_gravity_covered(chain: Chain, robot: RobotConfig) -> None:
    """Refuse ``T_i`` below the gravity torque joint i must hold somewhere in the ranges.

    The largest ``|g_i(q)|`` (nominal θ) on the sampled configurations is a lower bound of
    the true one: a ``T_i`` below it certainly cannot hold the arm there.
    """
    ranges = tuple((math.radians(lo), math.radians(hi)) for lo, hi in robot.joint_ranges_deg or ())
    key = ("gravity_max", ranges)
    if key not in chain.cache:
        pts, _ = sample_points(ranges, P1_SAMPLES)
        g = np.abs([chain.gravity(np.array(q)) for q in pts])
        at = g.argmax(axis=0)
        chain.cache[key] = [(float(g[k, i]), pts[k]) for i, k in enumerate(at)]
    for i, (gmax, q) in enumerate(chain.cache[key]):
        t = robot.torque_bounds[i]
        if t < gmax:
            where = ", ".join(f"{math.degrees(v):.4g}" for v in q)
            raise ConfigError(
                f"robot.torque_bounds[{i}] = {t:g} N m ({robot.joints[i]}) is below the gravity"
                f" torque it must hold: |g_{i + 1}(q)| reaches {gmax:.4g} N m at q = ({where})"
                " deg within the joint ranges (URDF inertials)"
            )


class UrdfArm(RobotModel):
    """``G(q)``, ``ϒ(q)`` of a URDF's actuated joints (the module docstring says how)."""

    def __init__(self, cfg: RobotConfig) -> None:
        super().__init__(cfg)
        self.chain = chain_of(cfg)
        self.n = self.chain.n
        self.p = self.chain.p
        c = self.chain
        self._q = np.zeros(self.n)
        self._zero = np.zeros(self.n)
        self._pot0 = c.potential_row(np.array(self.q_star))
        self._cols = c.base_cols
        self._inv_g = 1.0 / c.g
        # G = Y S: the base columns, divided by |g|, picked by one product into a fixed buffer
        self._S = np.zeros((10 * c.model.nv, self.p))
        self._S[self._cols, np.arange(self.p)] = self._inv_g
        self._G = np.zeros((self.n, self.p))
        self._rows = list(range(self.n))

    def regressor_array(self, q: Sequence[float]) -> np.ndarray:
        c, buf = self.chain, self._q
        buf[:] = q
        Y = c.pin.computeJointTorqueRegressor(c.model, c.data, buf, self._zero, self._zero)
        G: np.ndarray = np.dot(Y, self._S, out=self._G)
        return G

    def regressor_into(self, q: Sequence[float], out: list[list[float]]) -> None:
        G = self.regressor_array(q).tolist()
        for i in self._rows:
            out[i][:] = G[i]

    def potential_into(self, q: Sequence[float], out: list[float]) -> None:
        c, buf = self.chain, self._q
        buf[:] = q
        row = c.pin.computePotentialEnergyRegressor(c.model, c.data, buf)  # 1-D, 10 per body
        out[:] = (row[self._cols] * self._inv_g - self._pot0).tolist()

    def dynamics(self) -> Dynamics:
        return chain_dynamics(self.chain)

    def regressor_sup(self, ranges: Sequence[Range]) -> RegressorSup:
        """Sampled (:func:`hil.bounds.sampled_regressor_sup`), once per process and box."""
        key = ("regressor_sup", tuple(ranges), tuple(self.q_star))
        if key not in self.chain.cache:
            self.chain.cache[key] = sampled_regressor_sup(self, ranges)
        hit: RegressorSup = self.chain.cache[key]
        return hit


PLUGIN = RobotModelPlugin(
    "urdf", UrdfArm, UrdfParams, doc="any revolute arm from a URDF (Pinocchio)", complete=complete
)
