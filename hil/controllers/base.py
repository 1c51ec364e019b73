"""The controller boundary: positions in, torque references out, state exposed.

A controller is sampled: :meth:`Controller.step` is called once per period with
the measured positions only (no velocity, as in the paper) and returns ``u``.
It never does I/O. Its auxiliary states and the parameter estimate are plain
lists, overwritten in place each step, so the loop and the recorder can read
them without copies.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

from ..model import RobotModel


@dataclass(frozen=True)
class Gains:
    """Base of every controller's ``[controller]`` table; ``kind`` names the plug-in."""

    kind: str

    def joints(self) -> int | None:
        """How many joints these gains are sized for (None: any)."""
        return None

    def parameters(self) -> int | None:
        """How many gravity parameters they are sized for (None: any)."""
        return None


class Controller(ABC):
    """Base of the sampled controllers; discretization is explicit (forward) Euler.

    At sample ``k`` the output ``u_k`` is computed from the states ``x_k`` and the
    measured ``q_k``; then ``x_{k+1} = x_k + T_s f(x_k, q_k)``. That is what a
    DSP implementation at 2.5 ms does, and it keeps ``u_k`` free of any algebraic
    loop. Euler is stable only for ``T_s λ < 2`` on each mode: :mod:`hil.discrete`
    derives the conditions and `hil check` refuses gains beyond them (the paper's
    gains use at most 12.5 % of that limit at 2.5 ms).

    A controller declares its loggable state in :meth:`state_layout`; the record
    layout, the ``/estimator`` topic, the status line and replay are built from it.
    """

    name: ClassVar[str]

    def __init__(self, model: RobotModel, period_s: float, q_d: Sequence[float]) -> None:
        self.model = model
        self.n = model.n
        self.p = model.p
        self.period_s = float(period_s)
        self.q_d = [float(v) for v in q_d]
        self.u = [0.0] * self.n
        self.q_err = [0.0] * self.n
        #: Preallocated for each step: the regressor ``G(q)`` and the potential's ``ϒ(q)``
        #: (``model.regressor_into(q, self.G_q)``), so a step allocates nothing.
        self.G_q = [[0.0] * self.p for _ in range(self.n)]
        self.Y_q = [0.0] * self.p
        self.steps = 0
        self._lists: list[list[float]] | None = None

    def state_layout(self) -> tuple[tuple[str, int], ...]:
        """The loggable state as ``(attribute, width)`` pairs, in record order.

        Each attribute is a list of floats that the controller overwrites in place (never
        rebinds), holding the values of the instant ``u`` was computed at: the log's row
        ``k`` pairs ``u_k`` with the ``x_k`` it came from.
        """
        return ()

    def set_target(self, q_d: Sequence[float]) -> None:
        self.q_d[:] = [float(v) for v in q_d]

    @abstractmethod
    def step(self, q: Sequence[float]) -> list[float]:
        """Compute ``u`` for measured ``q`` and advance the auxiliary states one period."""

    def output_bound(self) -> list[float] | None:
        """A bound of ``|u_i|`` that holds for all states, or None when there is none."""
        return None

    def is_finite(self) -> bool:
        # One sum per vector: NaN and ±inf propagate (inf - inf is NaN), and finite values
        # large enough to overflow the sum are a fault worth tripping on anyway.
        lists = self._lists
        if lists is None:
            lists = self._lists = [getattr(self, name) for name, _ in self.state_layout()]
        total = sum(self.u)
        for values in lists:
            total += sum(values)
        return math.isfinite(total)

    def state(self) -> dict[str, list[float]]:
        """A copy of the loggable state (not for the hot path)."""
        return {name: list(getattr(self, name)) for name, _ in self.state_layout()}


def adaptive_state(n: int, p: int, adaptive: bool = True) -> tuple[tuple[str, int], ...]:
    """The paper's controllers' state: ``θ̂``, ``φ_c`` (adaptive ones), ``q_c``, ``ϑ``."""
    phi_c = (("phi_c", p),) if adaptive else ()
    return (("theta_hat", p), *phi_c, ("q_c", n), ("vartheta", n))


class PaperController(Controller):
    """The paper's controllers: a dirty-derivative filter ``q_c`` giving ``ϑ``, and an
    adaptation state ``φ_c`` giving ``θ̂`` (SK97: ``θ̂`` is its constant guess, no ``φ_c``).

    ``q_c`` and ``φ_c`` are exposed as ``x_k``, the state ``u_k`` was computed from: a
    step first takes up the ``x_{k+1}`` the previous step computed (``_q_c_next``,
    ``_phi_c_next``), so what the loop logs after a step is one instant.
    """

    adaptive: ClassVar[bool] = True

    def __init__(self, model: RobotModel, period_s: float, q_d: Sequence[float]) -> None:
        super().__init__(model, period_s, q_d)
        self.q_c = [0.0] * self.n
        self.vartheta = [0.0] * self.n
        self.phi_c = [0.0] * self.p
        self.theta_hat = [0.0] * self.p
        self._q_c_next = [0.0] * self.n
        self._phi_c_next = [0.0] * self.p

    def reset(
        self, q_c0: Sequence[float] | None = None, phi_c0: Sequence[float] | None = None
    ) -> None:
        """Set the auxiliary states; the paper starts them all at zero."""
        q_c = [float(v) for v in q_c0] if q_c0 is not None else [0.0] * self.n
        phi_c = [float(v) for v in phi_c0] if phi_c0 is not None else [0.0] * self.p
        self.q_c[:] = self._q_c_next[:] = q_c
        self.phi_c[:] = self._phi_c_next[:] = phi_c
        self.steps = 0

    def next_state(self) -> dict[str, list[float]]:
        """``x_(k+1)`` as the last step computed it (a copy; what the next step starts from)."""
        return {"q_c": list(self._q_c_next), "phi_c": list(self._phi_c_next)}

    def _take_up_state(self) -> None:
        """``x_k``: the state the previous step computed becomes the current one."""
        self.q_c[:] = self._q_c_next
        self.phi_c[:] = self._phi_c_next

    def state_layout(self) -> tuple[tuple[str, int], ...]:
        return adaptive_state(self.n, self.p, self.adaptive)
