"""One QP layer for the whole project: one :class:`Problem`, one :class:`Solution`, one piqp backend.

    min ½ xᵀ P x + cᵀ x   s.t.   A x = b,   h_l ≤ G x ≤ h_u,   x_l ≤ x

The planner's spline QPs (paper eqs. 34–47, :mod:`services.planning.spline_qp`) and the
EKF's constraint projection (eqs. 21–23, :mod:`services.estimation.projection`) are both
built as a :class:`Problem` and solved through a :class:`SolverPool`, in the manner of
qpsolvers (one problem type, one solution type, one file per backend; piqp is the only one).

piqp's pitfalls, handled here once:

* the sixth positional argument of ``setup`` is the *lower* bound ``h_l``: bounds are always
  passed by keyword;
* dense matrices must be float64 and Fortran-ordered, or piqp copies them (or refuses them).

A pool keeps one dense solver per problem shape.  Two ways to reuse it:

* ``"setup"`` (the planner): ``setup`` on a reused solver gives piqp's answer bit for bit as on a
  new one, at half the set-up cost.  piqp's dense ``update`` un-scales and re-scales the stored
  problem, which is not exact: its solutions differ from a fresh setup's by up to ~1e-6 on the
  planner's soft problems;
* ``"update"`` (the projection, whose P and c never change): ``update`` with the new A, b, G and
  bounds, which skips the allocation.
"""
from __future__ import annotations

import importlib
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import piqp

# piqp ships one extension per instruction set; ``import piqp`` picks the widest the CPU has.
# Their solves agree only to the solver's tolerances (not bit for bit), so tests and
# diagnostics choose one explicitly: ``SWINGSAFE_PIQP_BUILD`` or :func:`use_piqp_build`.
PIQP_BUILDS = {"plain": "piqp_python", "avx2": "piqp_python_avx2", "avx512": "piqp_python_avx512"}
_piqp = piqp


@dataclass
class Problem:
    """The arrays of one QP; P, A and G are float64 and Fortran-ordered (piqp's layout).

    ``h_l`` / ``x_l`` may be None (−∞).  ``n_soft``: the last ``n_soft`` variables are slacks
    (see :func:`services.planning.spline_qp.stack`), so :attr:`Solution.slack_max` can be read.
    """

    P: np.ndarray
    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h_l: np.ndarray | None
    h_u: np.ndarray
    x_l: np.ndarray | None = None
    n_soft: int = 0

    @property
    def shape(self) -> tuple[int, int, int, bool]:
        """(variables, equalities, inequalities, has a box bound): the pool's key."""
        return self.P.shape[0], self.A.shape[0], self.G.shape[0], self.x_l is not None

    def defect(self) -> str | None:
        """Why piqp must not see this problem, or None.

        The matrices are finite by construction (constants times finite powers of a span, or
        Jacobians already checked by their callers); what can carry a NaN in from outside is
        b, c and the bounds.  ``h_l <= h_u`` everywhere rules out NaN bounds and crossed ones
        in one pass.
        """
        hl = self.h_l
        ok_bounds = (hl <= self.h_u).all() if hl is not None else not np.isnan(self.h_u).any()
        # a NaN or inf in c or b makes its sum non-finite (a finite sum proves them all finite)
        if ok_bounds and math.isfinite(self.c.sum() + self.b.sum()):
            return None
        if ok_bounds and np.isfinite(self.c).all() and np.isfinite(self.b).all():
            return None             # the sums overflowed
        if not (np.isfinite(self.c).all() and np.isfinite(self.b).all() and not np.isnan(self.h_u).any()
                and (hl is None or not np.isnan(hl).any())):
            return "non-finite problem data"
        return "crossed bounds"


@dataclass
class Solution:
    """``x`` is None unless solved; ``solve_ms`` is the time inside piqp (setup or update + solve)."""

    x: np.ndarray | None
    status: str                 # "solved", or why not (piqp's status name, or Problem.defect)
    solve_ms: float = 0.0
    iterations: int = 0
    slack_max: float = 0.0      # largest slack (the last Problem.n_soft variables), 0 without
    eq_residual: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.x is not None


def piqp_build_loads(name: str) -> bool:
    """Whether piqp's build ``name`` (a key of :data:`PIQP_BUILDS`) imports on this CPU.

    Asked in a child process: importing a build whose instructions the CPU lacks kills the
    interpreter with SIGILL rather than raising."""
    mod = f"piqp.{PIQP_BUILDS[name]}"
    r = subprocess.run([sys.executable, "-c", f"import {mod}"], capture_output=True, timeout=60)
    return r.returncode == 0


def use_piqp_build(name: str | None):
    """Solve every later QP with piqp's build ``name`` (``None``: piqp's own choice); returns the module.

    Only import a build that :func:`piqp_build_loads` said loads."""
    global _piqp
    _piqp = piqp if name is None else importlib.import_module(f"piqp.{PIQP_BUILDS[name]}")
    return _piqp


def piqp_build() -> str:
    """The build in use: a key of :data:`PIQP_BUILDS`, or ``"auto"`` (piqp's own choice)."""
    for k, v in PIQP_BUILDS.items():
        if _piqp.__name__.endswith("." + v):
            return k
    return "auto"


if os.environ.get("SWINGSAFE_PIQP_BUILD"):
    _name = os.environ["SWINGSAFE_PIQP_BUILD"]
    if _name not in PIQP_BUILDS:
        raise ValueError(f"SWINGSAFE_PIQP_BUILD={_name!r}: expected one of {', '.join(PIQP_BUILDS)}")
    use_piqp_build(_name)


def new_solver(eps: float, max_iter: int | None, preconditioner_iter: int | None = None):
    """A dense piqp solver (of the build in use); None leaves piqp's own default."""
    solver = _piqp.DenseSolver()
    solver.settings.eps_abs = eps
    solver.settings.eps_rel = eps
    if max_iter is not None:
        solver.settings.max_iter = max_iter
    if preconditioner_iter is not None:
        solver.settings.preconditioner_iter = preconditioner_iter
    return solver


class SolverPool:
    """Persistent piqp dense solvers, one per :attr:`Problem.shape`, and the one place piqp is called.

    ``reuse``: ``"setup"`` (every solve sets the solver up afresh: exact, bit for bit a new
    solver's answer) or ``"update"`` (after the first solve of a shape, only A, b, G and the
    bounds are handed over; for problems whose P and c never change).
    """

    def __init__(self, eps: float = 1e-8, max_iter: int | None = 60, preconditioner_iter: int | None = 2,
                 reuse: str = "setup"):
        if reuse not in ("setup", "update"):
            raise ValueError(f"SolverPool reuse {reuse!r}: expected 'setup' or 'update'")
        self.eps = eps
        self.max_iter = max_iter
        self.preconditioner_iter = preconditioner_iter
        self.reuse = reuse
        self._solvers: dict = {}
        self._set_up: set = set()
        # called as on_solve(problem, piqp result, status name) after every solve: how tests check
        # each QP against piqp's optimality conditions (None in the control path)
        self.on_solve = None

    def get(self, shape):
        s = self._solvers.get(shape)
        if s is None:
            if len(self._solvers) > 64:
                self._solvers.clear()
                self._set_up.clear()
            s = self._solvers[shape] = new_solver(self.eps, self.max_iter, self.preconditioner_iter)
        return s

    def solve(self, prob: Problem) -> Solution:
        why = prob.defect()
        if why is not None:
            return Solution(None, why)
        shape = prob.shape
        solver = self.get(shape)
        kw = {"h_u": prob.h_u}
        if prob.h_l is not None:
            kw["h_l"] = prob.h_l
        if prob.x_l is not None:
            kw["x_l"] = prob.x_l
        t = time.perf_counter()
        if self.reuse == "update" and shape in self._set_up:
            solver.update(A=prob.A, b=prob.b, G=prob.G, **kw)
        else:
            solver.setup(prob.P, prob.c, prob.A, prob.b, prob.G, **kw)
            self._set_up.add(shape)
        status = solver.solve()
        ms = (time.perf_counter() - t) * 1e3
        res = solver.result
        if self.on_solve is not None:
            self.on_solve(prob, res, status.name)
        if status.name != "PIQP_SOLVED":        # the enum of whichever build made this solver
            return Solution(None, getattr(status, "name", str(status)), ms, int(res.info.iter))
        x = np.array(res.x, dtype=float)
        slack = float(x[-prob.n_soft:].max()) if prob.n_soft else 0.0
        return Solution(x, "solved", ms, int(res.info.iter), slack)


def project_onto_equalities(x: np.ndarray, A: np.ndarray, b: np.ndarray, AAT: np.ndarray | None = None,
                            tol: float = 1e-12) -> tuple[np.ndarray, float]:
    """The minimum-norm correction of ``x`` onto A x = b (A of full row rank), and the residual after it.

    A solver meets equalities to its tolerance; this meets them to round-off (the planner's start
    and landing states and the C² joins, eqs. 39–47).  ``AAT``: A Aᵀ, when the caller has it.
    """
    if not A.shape[0]:
        return x, 0.0
    r = A @ x - b
    if np.abs(r).max() > tol:
        x = x - A.T @ np.linalg.solve(A @ A.T if AAT is None else AAT, r)
        r = A @ x - b
    return x, float(np.abs(r).max())
