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
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from .bounds import Range, RegressorSup, sample_points, sampled_regressor_sup
from .config import Property1, RobotConfig, require
from .errors import ConfigError
from .model import RobotModel
from .plugins import RobotModelPlugin

#: Relative rank tolerance of the base-parameter QR (|R_kk| / |R_00|).
RANK_TOL = 1e-8
#: Configurations sampled for the base parameters, and for Property 1.
BASE_SAMPLES = 40
P1_SAMPLES = 2000
#: Stated margin on the sampled Property 1 bounds: μ_m lowered, μ_M and k_c raised by it.
P1_MARGIN = 0.05
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}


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


class Chain:
    """A URDF reduced to its actuated joints, with its gravity base parameters."""

    def __init__(self, path: Path, joints: Sequence[str]) -> None:
        pin = _pin()
        if not path.is_file():
            raise ConfigError(f"robot.params.urdf: {path}: file not found")
        try:
            full = pin.buildModelFromUrdf(str(path))
        except Exception as exc:  # Pinocchio raises ValueError/RuntimeError with XML detail
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"robot.params.urdf: {path}: malformed URDF ({first})") from None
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


def property1(chain: Chain, ranges: Sequence[tuple[float, float]]) -> tuple[Property1, str]:
    """Property 1 over ``P1_SAMPLES`` configurations of the ranges, with ``P1_MARGIN``.

    ``μ_m, μ_M``: extreme eigenvalues of ``H(q)``. ``k_c``: ``C(q, v) = Σ_k C_k(q) v_k``, so
    ``‖C(q, v)‖ ≤ sqrt(Σ_k ‖C_k(q)‖²) ‖v‖`` (Cauchy–Schwarz); its largest value found.
    ``f_m, f_M``: the URDF joints' viscous damping, exact. Sampled extremes can miss a
    narrow extremum: the margin covers small misses, not a guarantee.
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
        f" (eigenvalues of H(q)), k_c = {p1.k_c:.4g} kg m^2 (sqrt(sum_k |C_k(q)|^2)), each the"
        f" extreme of {len(pts)} sampled q in the joint ranges with a {100 * m:g} % margin;"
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
