"""What every QP back-end of the NMPC shares: the QP's layout, its structure, the interface, the result.

The NMPC builds the symbolic preparation (shift the last solution, linearize every stage) once
per structure in a process and hands it to a back-end as a :class:`QpStructure`, with one
vehicle's numbers and the arrays the preparation reads as a :class:`QpData`; the back-end
(:class:`QpBackend`) turns them into a preparation function writing its own QP data (built
once per structure as well) and a solver reading them. A control step then only calls
:meth:`QpBackend.prepare` and :meth:`QpBackend.solve`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

from terrainflight._util.jit import compiled
from terrainflight.layout import Group, Layout
from terrainflight.vehicles.dynamics import MPC_INPUT, MPC_STATE

SOFT_STATES = (("vx", "m/s"), ("vy", "m/s"), ("vz", "m/s"), ("roll", "rad"), ("pitch", "rad"))
"""The state entries with soft bounds (Eq. 23b) and their units; each has a lower and an upper row."""

SOFT_ROWS = tuple((s, f"s_lo_{s}", f"s_hi_{s}") for s, _ in SOFT_STATES)
"""(state entry, slack of its lower row, slack of its upper row) of every soft bound."""

QP_STAGE_INPUT = Layout(
    "mpc_qp_stage_input",
    (
        *MPC_INPUT.groups,
        *(
            Group(f"s_lo_{s}", (f"s_lo_{s}",), unit, f"slack of the lower {s} bound")
            for s, unit in SOFT_STATES
        ),
        *(
            Group(f"s_hi_{s}", (f"s_hi_{s}",), unit, f"slack of the upper {s} bound")
            for s, unit in SOFT_STATES
        ),
    ),
)
"""Decision variables of one stage of the ``casadi.conic`` QP besides the state: the inputs of
Eq. 20 and one slack per soft row (ten), the slacks HPIPM's soft bounds have in the direct form."""

SLACKS = tuple(lab for _, lo, hi in SOFT_ROWS for lab in (lo, hi))
"""Labels of all slacks in :data:`QP_STAGE_INPUT`."""


class QpBackendUnavailable(RuntimeError):
    """A QP back-end cannot run here (e.g. HPIPM's library cannot be called directly)."""


@dataclass(slots=True)
class QpSolution:
    """The outcome of one QP solve (read-only by convention).

    Slotted and not frozen: one is made every control step, and a frozen dataclass's
    ``__init__`` (``object.__setattr__`` per field) is several times slower.

    Attributes
    ----------
    primal : numpy.ndarray or None
        The solution ``w = [x0 u0 x1 u1 ... xN]`` (absolute variables, :data:`QP_STAGE_INPUT`
        stages), or None if the solve failed or gave a non-finite solution.
    status : int or str
        The solver's own return status (HPIPM's integer, casadi's ``return_status``).
    iterations : int
        Iterations of the solver.
    message : str
        Why there is no primal ("" if there is one).
    """

    primal: np.ndarray | None
    status: int | str
    iterations: int
    message: str = ""


@dataclass(frozen=True, eq=False)
class QpStructure:
    """The NMPC's QP as the back-ends build it: sizes, weights, the symbolic preparation.

    Nothing here depends on the vehicle's numbers: they are the symbolic input ``vehicle``,
    so one structure (and what a back-end compiles from it, cached per structure object)
    serves every vehicle and every mismatch of the same horizon and weights.

    Attributes
    ----------
    horizon : int
        Shooting intervals N.
    q_diag, r_diag : numpy.ndarray, shapes (9,) and (3,)
        Diagonal stage weights of the state and the inputs (Eq. 22).
    slack_l1, slack_l2 : float
        L1 and L2 weights of every slack of the soft bounds.
    soft_max : casadi.MX, shape (5,)
        Symmetric soft state bounds (Eq. 23b) in :data:`SOFT_ROWS` order [m/s, rad], part of ``vehicle``.
    w_prev, step_data, vehicle : casadi.MX
        Symbolic inputs of the preparation: the previous solution, the per-step data and
        the vehicle's numbers (read from the arrays of a :class:`QpData`).
    w_ref, w_bar : casadi.MX, shape (nw,)
        The reference and the linearization point (the shifted previous solution) as ``w``.
    z_bar : casadi.MX, shape (nx + nu, N + 1)
        ``w_bar`` stage by stage (one column per node, the last padded with zero inputs).
    a_all, b_all, c_all : casadi.MX, shapes (9, 9 N), (9, 3 N), (9, N)
        The linearized dynamics ``x_{k+1} = A_k x_k + B_k u_k - c_k``, stages side by side.
    p_n : casadi.MX, shape (9, 9)
        The terminal weight, rotated into the terminal heading.
    x_ref, u_ref : casadi.MX, shapes (9, N + 1) and (3, N)
        The reference states and inputs on the nodes.
    x_idx, u_idx : numpy.ndarray
        Where the states (N + 1 times 9) and the :data:`MPC_INPUT` entries (N times 3) sit in ``w``.
    jit : bool
        Whether a back-end compiles its preparation, as one C function
        (:func:`compiled_preparation`); the symbolic expressions above hold no compiled
        function, so the whole preparation, every stage's linearization included, can be.
    """

    horizon: int
    q_diag: np.ndarray
    r_diag: np.ndarray
    slack_l1: float
    slack_l2: float
    soft_max: ca.MX
    w_prev: ca.MX
    step_data: ca.MX
    vehicle: ca.MX
    w_ref: ca.MX
    w_bar: ca.MX
    z_bar: ca.MX
    a_all: ca.MX
    b_all: ca.MX
    c_all: ca.MX
    p_n: ca.MX
    x_ref: ca.MX
    u_ref: ca.MX
    x_idx: np.ndarray
    u_idx: np.ndarray
    jit: bool = False

    @property
    def nx(self) -> int:
        """States per node (:data:`MPC_STATE`)."""
        return MPC_STATE.size

    @property
    def nu(self) -> int:
        """Decision variables per stage besides the state (:data:`QP_STAGE_INPUT`)."""
        return QP_STAGE_INPUT.size

    @property
    def nw(self) -> int:
        """Length of ``w``."""
        return self.horizon * (self.nx + self.nu) + self.nx

    def xo(self, k: int) -> int:
        """Offset of the state of node ``k`` in ``w``."""
        return k * (self.nx + self.nu)

    def uo(self, k: int) -> int:
        """Offset of the stage input of node ``k`` in ``w``."""
        return k * (self.nx + self.nu) + self.nx


PREPARATION_FLAGS = ("-O2",)
"""C compiler flags of a compiled preparation."""


def compiled_preparation(prep: ca.Function, structure: QpStructure) -> ca.Function:
    """A back-end's preparation, compiled to C as one function if ``structure.jit``, else as given.

    One compiled function (the shift, every stage's RK4 linearization, the back-end's own
    arrangement of the QP data) runs without CasADi's virtual machine between its parts,
    which a preparation calling a separately compiled stage function pays on every step.

    Raises
    ------
    RuntimeError
        The compiler failed (the NMPC only sets ``jit`` once its stage function compiled, so
        a compiler is there).
    """
    return compiled(prep, PREPARATION_FLAGS) if structure.jit else prep


@dataclass(frozen=True)
class QpData:
    """One NMPC's numbers for a back-end: the arrays its preparation reads, and the bounds.

    Attributes
    ----------
    w_in, data, vehicle : numpy.ndarray
        Where the preparation reads ``w_prev``, ``step_data`` and ``vehicle`` of the
        :class:`QpStructure` from (owned by the NMPC; ``w_in`` and ``data`` filled per step).
    u_lo, u_hi : numpy.ndarray, shape (3,)
        Hard input bounds (Eq. 23a) in :data:`MPC_INPUT` order [m/s^2, rad].
    soft_max : numpy.ndarray, shape (5,)
        Symmetric soft state bounds (Eq. 23b) in :data:`SOFT_ROWS` order [m/s, rad] (the
        numbers of ``QpStructure.soft_max``).
    """

    w_in: np.ndarray
    data: np.ndarray
    vehicle: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    soft_max: np.ndarray


@runtime_checkable
class QpBackend(Protocol):
    """A QP back-end of the NMPC: build once from a :class:`QpStructure`, then prepare and solve per step."""

    name: str
    """Registered name (``hpipm``, ``hpipm-casadi``, ``qpoases``)."""
    w_bar: np.ndarray
    """The linearization point the last :meth:`prepare` wrote, shape (nw,) (valid after :meth:`build`)."""

    def build(self, structure: QpStructure, data: QpData) -> None:
        """Make the preparation function and the solver for ``data`` (raises if the back-end cannot run)."""
        ...

    def prepare(self) -> None:
        """Evaluate the preparation: the QP data from the current arrays of the :class:`QpData`."""
        ...

    def solve(self, x0: np.ndarray) -> QpSolution:
        """Embed the state estimate ``x0`` (9,) and solve the prepared QP."""
        ...

    def clear_warm_start(self) -> None:
        """Forget any dual warm start (after a failure, a re-initialization or a reset)."""
        ...

    def prepared_qp(self) -> dict[str, np.ndarray] | None:
        """The prepared QP stage-wise for inspection (see :meth:`NMPC.prepared_qp`), or None."""
        ...
