"""SQP with OSQP as the QP solver: a Gauss-Newton, l1-merit, line-search SQP for the planning NLP.

The NLP is ``min f(z)  s.t.  lbg <= g(z) <= ubg,  lbz <= z <= ubz`` given as CasADi Functions (the
``Nlp`` of :mod:`formulations.nlp`, or :func:`least_squares_nlp` for any CasADi problem). At each iterate
the constraints are linearised and the convex QP

    min_d  1/2 d^T H d + grad_f^T d   s.t.  lbg <= g + J d <= ubg,  lbz <= z + d <= ubz

is solved by OSQP. ``H`` is the Gauss-Newton Hessian (``J_r^T J_r`` for the least-squares part of the
objective, ``softplus''(F) grad F grad F^T`` for the field penalty) plus a Levenberg-Marquardt shift
``mu I``: positive definite, so every QP is convex with a unique solution. Each OSQP workspace is set up
once with the fixed sparsity pattern of triu(H) and [J; I]; each iteration only updates the numbers
(``Px, Ax, q, l, u``) and warm-starts from the current multipliers.

Globalisation: backtracking (Armijo) on the l1 exact penalty ``phi = f + nu ||viol(g)||_1`` with an
adaptive, non-decreasing penalty ``nu >= (1 + margin) ||lambda||_inf``; a second-order correction when
the full step is rejected (the Maratos effect of nonlinear equalities); the LM shift ``mu`` grows when a
step is rejected and shrinks after full steps. When the linearised constraints are inconsistent (common
far from feasibility, e.g. an equality whose gradient vanishes) the step comes from the elastic QP
(S-l1-QP: the constraints relaxed by slacks costing ``nu`` each), whose solution is a descent direction
of the same merit. Multipliers are OSQP's duals in CasADi's sign convention
(``grad f + J^T lam_g + lam_x = 0``, positive on an active upper bound).
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from formulations import interrupt
from formulations.result import SolveResult
from formulations.status import Status

OSQP_INFTY = 1e30  # OSQP treats |bound| >= 1e30 as infinite

HESSIANS = ("gauss_newton", "exact_regularised")

# OSQP outcomes whose primal/dual we use as a search direction (the line search judges it).
QP_USABLE = frozenset({"solved", "solved inaccurate", "maximum iterations reached", "run time limit reached"})
QP_INFEASIBLE = frozenset({"primal infeasible", "primal infeasible inaccurate"})


@dataclass(frozen=True)
class SqpConfig:
    """Settings of :func:`solve`.

    Convergence (all must hold), with ``s = max(1, ||grad f||_inf)``: stationarity
    ``||grad f + J^T lam_g + lam_x||_inf <= tol_stationarity * s``; primal ``max violation <=
    tol_primal`` (units of g); complementarity ``max |lam_i| * slack_i <= tol_complementarity * s``.
    Or: a QP step ``||d||_inf <= tol_step * (1 + ||z||_inf)`` at a primal-feasible point (z is then a
    KKT point up to the QP's accuracy, with the QP's duals as multipliers).

    hessian: "gauss_newton" (the Nlp's ``hess_gn``, PSD) or "exact_regularised" (exact Hessian of the
    Lagrangian shifted by its most negative eigenvalue; a dense eigen-decomposition per iteration, there
    for comparison). lm_*: the Levenberg-Marquardt shift mu (units of H), divided by lm_decrease after a
    full step, multiplied by lm_increase after a step shorter than lm_short_step or a rejected QP step.
    penalty_*: the l1 merit's nu. armijo: sufficient-decrease fraction; backtrack: step shrink factor;
    min_alpha: smallest step tried; max_qp_retries: QP re-solves with a larger mu after a rejected
    step. elastic_*: the elastic QP used when the linearised constraints are inconsistent.
    osqp_*: OSQP settings. ``polishing`` recovers the active set and solves it exactly, so loose ADMM
    tolerances still give exact steps (on the crossing NLP eps 1e-3 needs ~40x fewer ADMM iterations
    than 1e-5, same steps); a QP whose polishing fails is re-solved warm at ``osqp_eps_refine``.
    """

    max_iter: int = 200
    max_seconds: float = 10.0
    tol_stationarity: float = 1e-6
    tol_primal: float = 1e-8
    tol_complementarity: float = 1e-6
    tol_step: float = 1e-10
    hessian: str = "gauss_newton"
    lm_init: float = 1e-6
    lm_min: float = 1e-9
    lm_max: float = 1e8
    lm_increase: float = 10.0
    lm_decrease: float = 3.0
    lm_short_step: float = 0.1
    penalty_init: float = 1.0
    penalty_margin: float = 0.1
    armijo: float = 1e-4
    backtrack: float = 0.5
    min_alpha: float = 1e-6
    second_order_correction: bool = True
    max_qp_retries: int = 6
    elastic_penalty_min: float = 10.0
    elastic_penalty_increase: float = 10.0
    elastic_max_increases: int = 4
    osqp_eps_abs: float = 1e-5
    osqp_eps_rel: float = 1e-5
    osqp_eps_refine: float = 1e-7
    osqp_polishing: bool = True
    osqp_warm_starting: bool = True
    osqp_adaptive_rho: bool = True
    osqp_max_iter: int = 20000
    osqp_verbose: bool = False

    def __post_init__(self) -> None:
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")
        if self.max_iter < 0:
            raise ValueError(f"max_iter must be >= 0, got {self.max_iter}")
        for name in ("tol_stationarity", "tol_primal", "tol_complementarity", "lm_min", "osqp_eps_abs",
                     "penalty_init", "elastic_penalty_min"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.backtrack < 1:
            raise ValueError(f"backtrack must be in (0, 1), got {self.backtrack}")
        if not 0 < self.armijo < 0.5:
            raise ValueError(f"armijo must be in (0, 0.5), got {self.armijo}")
        if not self.lm_min <= self.lm_init <= self.lm_max:
            raise ValueError(f"need lm_min <= lm_init <= lm_max, got {self.lm_min}, {self.lm_init}, "
                             f"{self.lm_max}")
        if self.lm_increase <= 1 or self.lm_decrease <= 1 or self.elastic_penalty_increase <= 1:
            raise ValueError("lm_increase, lm_decrease and elastic_penalty_increase must exceed 1")


@dataclass(frozen=True)
class CasadiNlp:
    """A generic NLP in the shape :func:`solve` needs (the same fields as ``formulations.nlp.Nlp``).

    f: z -> scalar; g: z -> (ng,); grad_f: z -> (nz,); jac_g: z -> (ng, nz) sparse; hess_gn: z -> (nz, nz)
    sparse PSD. unpack maps z to the caller's shape (identity for a generic problem).
    """

    nz: int
    f: ca.Function
    g: ca.Function
    grad_f: ca.Function
    jac_g: ca.Function
    hess_gn: ca.Function
    lbz: np.ndarray
    ubz: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    unpack: Callable[[np.ndarray], np.ndarray] = np.asarray
    cache: dict[str, Any] = field(default_factory=dict)


def least_squares_nlp(
    z: ca.SX | ca.MX,
    residual: ca.SX | ca.MX,
    g: ca.SX | ca.MX,
    lbz: Any,
    ubz: Any,
    lbg: Any,
    ubg: Any,
    convex_extra: ca.SX | ca.MX | None = None,
) -> CasadiNlp:
    """``min 1/2 ||residual(z)||^2 + convex_extra(z)`` s.t. ``lbg <= g(z) <= ubg``, ``lbz <= z <= ubz``.

    The Gauss-Newton Hessian is ``J_r^T J_r`` plus the exact Hessian of ``convex_extra``, which must be
    convex (a linear or convex quadratic cost); bounds are scalars or vectors, +-inf where unbounded.
    """
    f = 0.5 * ca.dot(residual, residual)
    jr = ca.jacobian(residual, z)
    hess = ca.mtimes(jr.T, jr)
    if convex_extra is not None:
        f = f + convex_extra
        hess = hess + ca.hessian(convex_extra, z)[0]
    nz, ng = int(z.numel()), int(g.numel())
    lo_z, hi_z, lo_g, hi_g = (np.broadcast_to(np.asarray(b, float), (n,)).copy()
                              for b, n in ((lbz, nz), (ubz, nz), (lbg, ng), (ubg, ng)))
    return CasadiNlp(
        nz=nz,
        f=ca.Function("f", [z], [f]),
        g=ca.Function("g", [z], [g]),
        grad_f=ca.Function("grad_f", [z], [ca.gradient(f, z)]),
        jac_g=ca.Function("jac_g", [z], [ca.jacobian(g, z)]),
        hess_gn=ca.Function("hess_gn", [z], [hess]),
        lbz=lo_z, ubz=hi_z, lbg=lo_g, ubg=hi_g,
    )


# --------------------------------------------------------------------------------------------------
# Sparsity bookkeeping: CasADi nonzeros -> OSQP CSC data arrays, computed once per NLP.


@dataclass(frozen=True)
class CscMap:
    """A CSC pattern plus the linear map from a source vector to its data array (duplicates summed)."""

    indices: np.ndarray
    indptr: np.ndarray
    shape: tuple[int, int]
    gather: sp.csr_matrix  # (nnz, n_source): data = gather @ source

    def matrix(self, source: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((self.gather @ source, self.indices, self.indptr), shape=self.shape)


def csc_map(rows: np.ndarray, cols: np.ndarray, weights: np.ndarray, shape: tuple[int, int]) -> CscMap:
    """CSC pattern of the (row, col) entries, source entry k contributing ``weights[k]`` times itself."""
    keys = cols.astype(np.int64) * shape[0] + rows.astype(np.int64)
    uniq, inverse = np.unique(keys, return_inverse=True)
    urows, ucols = uniq % shape[0], uniq // shape[0]
    indptr = np.searchsorted(ucols, np.arange(shape[1] + 1))
    gather = sp.csr_matrix((weights, (inverse, np.arange(rows.size))), shape=(uniq.size, rows.size))
    return CscMap(indices=urows.astype(np.int64), indptr=indptr.astype(np.int64), shape=shape, gather=gather)


def _triplets(sparsity: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    r, c = sparsity.get_triplet()
    return np.asarray(r, dtype=np.int64), np.asarray(c, dtype=np.int64)


def hessian_map(sparsity: ca.Sparsity, n_total: int) -> CscMap:
    """triu of a symmetric CasADi pattern (nz x nz) plus the full diagonal of an (n_total)^2 matrix.

    Source: the CasADi nonzeros, then n_total diagonal values. An off-diagonal entry stored on both
    sides contributes half from each, so a full, lower or upper stored Hessian all assemble right.
    """
    r, c = _triplets(sparsity)
    stored = set(zip(r.tolist(), c.tolist(), strict=True))
    pairs = zip(r.tolist(), c.tolist(), strict=True)
    mirrored = np.array([(ci, ri) in stored for ri, ci in pairs], dtype=bool)
    w = np.where((r != c) & mirrored, 0.5, 1.0)
    diag = np.arange(n_total)
    return csc_map(np.concatenate([np.minimum(r, c), diag]), np.concatenate([np.maximum(r, c), diag]),
                   np.concatenate([w, np.ones(n_total)]), (n_total, n_total))


def constraint_map(sparsity: ca.Sparsity, ng: int, nz: int, elastic: bool) -> tuple[CscMap, np.ndarray]:
    """A = [J; I] (plain) or [J, -I, I; I] (elastic, slacks p, n >= 0), and A's constant source part.

    Source: J's CasADi nonzeros followed by the returned constants.
    """
    r, c = _triplets(sparsity)
    nv = nz + (2 * ng if elastic else 0)
    rows, cols, const = [r], [c], []
    if elastic:
        eye = np.arange(ng)
        rows += [eye, eye]
        cols += [nz + eye, nz + ng + eye]
        const += [-np.ones(ng), np.ones(ng)]
    rows.append(ng + np.arange(nv))
    cols.append(np.arange(nv))
    const.append(np.ones(nv))
    rows_a, cols_a = np.concatenate(rows), np.concatenate(cols)
    return csc_map(rows_a, cols_a, np.ones(rows_a.size), (ng + nv, nv)), np.concatenate(const)


# --------------------------------------------------------------------------------------------------
# Small pure helpers on the NLP's numbers.


def _nonzeros(f: ca.Function, *args: Any) -> np.ndarray:
    """The structural nonzeros of a sparse CasADi output, in CasADi's column-major order."""
    return np.asarray(ca.DM(f(*args)).nonzeros(), dtype=float)


def _viol(gv: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> np.ndarray:
    """Per-constraint violation max(lbg - g, g - ubg, 0) (units of g)."""
    return np.maximum(np.maximum(lbg - gv, gv - ubg), 0.0)


def _complementarity(v: np.ndarray, lam: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """max |lam_i| times the slack to the bound its sign says is active (0 for an equality)."""
    with np.errstate(invalid="ignore"):
        slack = np.where(lam > 0, ub - v, np.where(lam < 0, v - lb, 0.0))
    slack = np.where(np.isfinite(slack), np.abs(slack), 1e300)  # a multiplier on an infinite bound
    return float(np.max(np.abs(lam) * slack, initial=0.0))


def _clip_inf(v: np.ndarray) -> np.ndarray:
    return np.clip(v, -OSQP_INFTY, OSQP_INFTY)


@dataclass(frozen=True)
class Bounds:
    lbz: np.ndarray
    ubz: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


@dataclass(frozen=True)
class Point:
    """An iterate with its objective, constraints and violation (l1 sum and max)."""

    z: np.ndarray
    f: float
    g: np.ndarray
    viol1: float
    viol_max: float

    @property
    def finite(self) -> bool:
        return bool(np.isfinite(self.f) and np.all(np.isfinite(self.g)))

    def merit(self, nu: float) -> float:
        return self.f + nu * self.viol1


def evaluate(nlp: Any, z: np.ndarray, b: Bounds) -> Point:
    """f, g and the violation at z (z is clipped into the simple bounds first)."""
    z = np.clip(z, b.lbz, b.ubz)
    gv = np.asarray(nlp.g(z), dtype=float).ravel()
    v = _viol(gv, b.lbg, b.ubg)
    return Point(z=z, f=float(nlp.f(z)), g=gv, viol1=float(np.sum(v)), viol_max=float(np.max(v, initial=0.0)))


def kkt_residuals(grad: np.ndarray, jac: sp.csr_matrix, lam_g: np.ndarray, lam_x: np.ndarray, p: Point,
                  b: Bounds) -> dict[str, float]:
    """Stationarity, primal violation and complementarity at ``p``, plus the gradient scale s."""
    stat = grad + jac.T @ lam_g + lam_x
    return {
        "stationarity": float(np.max(np.abs(stat), initial=0.0)),
        "primal": p.viol_max,
        "complementarity": max(_complementarity(p.g, lam_g, b.lbg, b.ubg),
                               _complementarity(p.z, lam_x, b.lbz, b.ubz)),
        "scale": max(1.0, float(np.max(np.abs(grad), initial=0.0))),
    }


def kkt_converged(kkt: dict[str, float], config: SqpConfig) -> bool:
    return (kkt["stationarity"] <= config.tol_stationarity * kkt["scale"]
            and kkt["primal"] <= config.tol_primal
            and kkt["complementarity"] <= config.tol_complementarity * kkt["scale"])


# --------------------------------------------------------------------------------------------------
# The QP subproblem: one OSQP workspace per shape (plain, elastic), set up once, then updated.


@dataclass(frozen=True)
class QpResult:
    """One QP solve: primal x and dual y of the workspace's shape, OSQP's status and iteration count."""

    x: np.ndarray
    y: np.ndarray
    status: str
    iters: int
    refined: bool  # re-solved at osqp_eps_refine because polishing failed

    @property
    def usable(self) -> bool:
        return self.status in QP_USABLE and bool(np.all(np.isfinite(self.x)))

    @property
    def infeasible(self) -> bool:
        return self.status in QP_INFEASIBLE


class QpWorkspace:
    """OSQP on ``min 1/2 v^T P v + q^T v, l <= A v <= u`` with fixed patterns; v = d (plain) or (d, p, n).

    Holds solver state (the OSQP object), so it is created per NLP and kept in ``nlp.cache``; reuse
    across solves only re-sends numbers. Solves run at the loose ``osqp_eps_*`` and rely on polishing
    for an exact active-set solution; when polishing fails the QP is re-solved, warm, at
    ``osqp_eps_refine``.
    """

    def __init__(self, hess_sp: ca.Sparsity, jac_sp: ca.Sparsity, nz: int, ng: int, elastic: bool,
                 config: SqpConfig):
        self.nz, self.ng, self.elastic = nz, ng, elastic
        self.nv = nz + (2 * ng if elastic else 0)
        self.hmap = hessian_map(hess_sp, self.nv)
        self.amap, self.a_const = constraint_map(jac_sp, ng, nz, elastic)
        self.config = config
        self.solver = osqp.OSQP()
        self.ready = False

    def _bounds(self, lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.elastic:
            ns = 2 * self.ng
            lower = np.concatenate([lower, np.zeros(ns)])
            upper = np.concatenate([upper, np.full(ns, np.inf)])
        return _clip_inf(lower), _clip_inf(upper)

    def _run(self, x0: np.ndarray, y0: np.ndarray) -> QpResult:
        self.solver.warm_start(x=x0, y=y0)
        res = osqp_solve(self.solver)
        out = QpResult(res.x, res.y, str(res.info.status), int(res.info.iter), False)
        if _interrupted(out):
            return out
        c = self.config
        polish_failed = c.osqp_polishing and res.info.status_polish != 1
        if polish_failed and not out.infeasible and c.osqp_eps_refine < c.osqp_eps_abs:
            self.solver.update_settings(eps_abs=c.osqp_eps_refine, eps_rel=c.osqp_eps_refine)
            x0, y0 = (out.x, out.y) if out.usable else (x0, y0)
            self.solver.warm_start(x=x0, y=y0)
            res = osqp_solve(self.solver)
            self.solver.update_settings(eps_abs=c.osqp_eps_abs, eps_rel=c.osqp_eps_rel)
            iters = out.iters + int(res.info.iter)
            out = QpResult(res.x, res.y, str(res.info.status), iters, True)
            _interrupted(out)
        return out

    def solve(self, hess_nz: np.ndarray, diag: float, jac_nz: np.ndarray, grad: np.ndarray, lower: np.ndarray,
              upper: np.ndarray, y0: np.ndarray, nu: float = 0.0) -> QpResult:
        """One QP; lower/upper: (ng + nz,) bounds on (J d, d); y0: (ng + nz,) dual start; nu: slack price."""
        px = self.hmap.gather @ np.concatenate([hess_nz, np.full(self.nv, diag)])
        ax = self.amap.gather @ np.concatenate([jac_nz, self.a_const])
        q = np.concatenate([grad, np.full(self.nv - self.nz, nu)])
        lo, hi = self._bounds(lower, upper)
        if not self.ready:
            pmat = sp.csc_matrix((px, self.hmap.indices, self.hmap.indptr), shape=self.hmap.shape)
            amat = sp.csc_matrix((ax, self.amap.indices, self.amap.indptr), shape=self.amap.shape)
            self.solver.setup(pmat, q, amat, lo, hi, **osqp_settings(self.config))
            self.ready = True
        else:
            self.solver.update(q=q, l=lo, u=hi, Px=px, Ax=ax)
        return self._run(np.zeros(self.nv), np.concatenate([y0, np.zeros(self.nv - self.nz)]))

    def resolve_bounds(self, lower: np.ndarray, upper: np.ndarray, x0: np.ndarray,
                       y0: np.ndarray) -> QpResult:
        """Re-solve the last QP with new bounds only (the second-order correction), warm from (x0, y0)."""
        lo, hi = self._bounds(lower, upper)
        self.solver.update(l=lo, u=hi)
        return self._run(x0, y0)


def _interrupted(qp: QpResult) -> bool:
    """Pass on a Ctrl-C that OSQP caught during ``qp`` (its own SIGINT handler) to the SQP loop."""
    if "interrupt" in qp.status:
        interrupt.request()
        return True
    return False


@dataclass(frozen=True)
class OsqpApi:
    """How one OSQP release spells what this module uses; OSQP 1.0 renamed settings and solve's options.

    polishing, warm_starting: the setup keywords of those settings ("polish" / "warm_start" in 0.6,
    "polishing" / "warm_starting" from 1.0, where the old names are deprecated). solve_kwargs: keyword
    arguments of ``OSQP.solve`` (1.x: ``raise_error=False``, so a QP that is not solved returns its
    status instead of raising and no deprecation warning is printed; 0.6 takes none and never raises).
    """

    version: tuple[int, int]
    polishing: str
    warm_starting: str
    solve_kwargs: tuple[tuple[str, Any], ...]


def osqp_api(version: str) -> OsqpApi:
    """The OsqpApi of OSQP ``version`` (a version string such as "0.6.7.post3" or "1.1.3")."""
    m = re.match(r"(\d+)\.(\d+)", str(version))
    if m is None:
        raise ValueError(f"version must be an OSQP version string like '1.1.3', got {version!r}")
    major, minor = int(m.group(1)), int(m.group(2))
    if (major, minor) < (0, 6):
        raise ValueError(f"OSQP {version} is too old: this solver needs osqp >= 0.6.3")
    if major == 0:
        return OsqpApi((major, minor), "polish", "warm_start", ())
    return OsqpApi((major, minor), "polishing", "warm_starting", (("raise_error", False),))


#: the installed OSQP's spelling, detected once at import
OSQP_API = osqp_api(osqp.__version__)


def osqp_settings(config: SqpConfig, api: OsqpApi = OSQP_API) -> dict[str, Any]:
    """Setup keywords of OSQP (spelled for ``api``, the installed release by default) from ``config``."""
    return {"eps_abs": config.osqp_eps_abs, "eps_rel": config.osqp_eps_rel,
            api.polishing: config.osqp_polishing, api.warm_starting: config.osqp_warm_starting,
            "adaptive_rho": config.osqp_adaptive_rho, "max_iter": config.osqp_max_iter,
            "verbose": config.osqp_verbose}


def osqp_solve(solver: osqp.OSQP, api: OsqpApi = OSQP_API) -> SimpleNamespace:
    """``solver.solve()`` with ``api``'s options; x and y as float arrays (NaN where OSQP has no value).

    OSQP 0.6 returns object arrays of None for an infeasible QP, 1.x returns numbers (certificates or
    the last iterate); float arrays make ``QpResult.usable``'s finiteness test valid for both.
    """
    res = solver.solve(**dict(api.solve_kwargs))
    return SimpleNamespace(x=np.asarray(res.x, dtype=float), y=np.asarray(res.y, dtype=float), info=res.info)


def _exact_hessian_fn(nlp: Any) -> ca.Function:
    """Hessian of the Lagrangian f + lam_g^T g, built from the Nlp's own Functions."""
    z = ca.MX.sym("z", nlp.nz)
    lam = ca.MX.sym("lam", int(np.size(nlp.lbg)))
    lag = nlp.f(z) + ca.dot(lam, nlp.g(z))
    return ca.Function("hess_lag", [z, lam], [ca.hessian(lag, z)[0]])


def _psd_shift(hess_nz: np.ndarray, hmap: CscMap, nz: int) -> float:
    """The diagonal shift that makes the assembled symmetric (nz x nz) Hessian positive semi-definite."""
    upper = hmap.matrix(np.concatenate([hess_nz, np.zeros(hmap.shape[0])])).toarray()[:nz, :nz]
    full = upper + np.triu(upper, k=1).T
    return max(0.0, -float(np.linalg.eigvalsh(full)[0]))


@dataclass
class _Setup:
    """What a solve needs beyond the NLP, built once per NLP and Hessian kind (kept in nlp.cache)."""

    hess_fn: ca.Function
    plain: QpWorkspace
    elastic: QpWorkspace


def _setup(nlp: Any, config: SqpConfig) -> _Setup:
    cache = getattr(nlp, "cache", None)
    key = ("sqp_osqp", config)  # the workspaces hold OSQP settings taken from the config
    if cache is not None and key in cache:
        return cache[key]
    hess_fn = _exact_hessian_fn(nlp) if config.hessian == "exact_regularised" else nlp.hess_gn
    ng = int(np.size(nlp.lbg))
    args = (hess_fn.sparsity_out(0), nlp.jac_g.sparsity_out(0), nlp.nz, ng)
    out = _Setup(hess_fn, QpWorkspace(*args, elastic=False, config=config),
                 QpWorkspace(*args, elastic=True, config=config))
    if cache is not None:
        cache[key] = out
    return out


def prepare(nlp: Any, config: SqpConfig = SqpConfig()) -> None:
    """Build the sparsity maps (and the exact Hessian Function) ahead of a timed solve; kept in nlp.cache."""
    _setup(nlp, config)


# --------------------------------------------------------------------------------------------------
# One SQP iteration.


@dataclass
class _Linearisation:
    """Derivatives at the current point: everything the QP and the KKT test need."""

    grad: np.ndarray
    jac_nz: np.ndarray
    jac: sp.csr_matrix
    hess_nz: np.ndarray | None = None
    shift: float = 0.0


def _linearise(nlp: Any, point: Point, ng: int) -> _Linearisation:
    grad = np.asarray(nlp.grad_f(point.z), float).ravel()
    jac_dm = ca.DM(nlp.jac_g(point.z))
    jac = sp.csr_matrix(jac_dm.sparse(), shape=(ng, point.z.size))
    return _Linearisation(grad=grad, jac_nz=np.asarray(jac_dm.nonzeros(), float), jac=jac)


@dataclass
class _Step:
    """An accepted step (point set) or the reason there is none."""

    point: Point | None
    alpha: float = 0.0
    norm: float = 0.0
    y: np.ndarray | None = None  # QP duals (ng + nz) of the step
    penalty: float = 1.0
    qp_iters: int = 0
    qp_status: str = ""
    elastic: bool = False
    kind: str = "step"  # "step", "kkt" (QP step ~ 0 at a feasible point), "infeasible", "failed"


def _qp_bounds(point: Point, b: Bounds, g_shift: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on (J d, d): lbg - g <= J d <= ubg - g, lbz - z <= d <= ubz - z."""
    gv = point.g if g_shift is None else g_shift
    return np.concatenate([b.lbg - gv, b.lbz - point.z]), np.concatenate([b.ubg - gv, b.ubz - point.z])


def _line_search(nlp: Any, point: Point, d: np.ndarray, y_g: np.ndarray, lin: _Linearisation, nu: float,
                 config: SqpConfig, b: Bounds, qp: QpWorkspace, y_full: np.ndarray,
                 x_full: np.ndarray) -> tuple[Point | None, float, float, float, int]:
    """Armijo backtracking on phi = f + nu ||viol||_1, with a second-order correction at alpha = 1.

    nu is raised to (1 + margin) ||y_g||_inf (never lowered), which makes the QP step a descent
    direction of phi. The directional derivative uses the linearised violation, which stays right
    for an inexact QP solution. Returns (point or None, alpha, |step|_inf, nu, extra QP iterations).
    """
    nu = max(nu, (1 + config.penalty_margin) * float(np.max(np.abs(y_g), initial=0.0)))
    jd = lin.jac @ d
    lin_viol = float(np.sum(_viol(point.g + jd, b.lbg, b.ubg)))
    deriv = float(lin.grad @ d) - nu * (point.viol1 - lin_viol)
    if not deriv < 0:
        return None, 0.0, 0.0, nu, 0  # not a descent direction: the caller raises the LM shift
    phi0 = point.merit(nu)
    norm = float(np.max(np.abs(d), initial=0.0))

    def ok(trial: Point, alpha: float) -> bool:
        return trial.finite and trial.merit(nu) <= phi0 + config.armijo * alpha * deriv

    full = evaluate(nlp, point.z + d, b)
    if ok(full, 1.0):
        return full, 1.0, norm, nu, 0
    qp_iters = 0
    if config.second_order_correction and full.finite:
        # Same QP with the constraints re-centred on g(z + d) - J d: corrects for g's curvature along d.
        res = qp.resolve_bounds(*_qp_bounds(point, b, full.g - jd), x_full, y_full)
        qp_iters = res.iters
        if res.usable:
            d_soc = res.x[: point.z.size]
            soc = evaluate(nlp, point.z + d_soc, b)
            if ok(soc, 1.0):
                return soc, 1.0, float(np.max(np.abs(d_soc))), nu, qp_iters
    alpha = config.backtrack
    while alpha >= config.min_alpha:
        trial = evaluate(nlp, point.z + alpha * d, b)
        if ok(trial, alpha):
            return trial, alpha, alpha * norm, nu, qp_iters
        alpha *= config.backtrack
    return None, 0.0, 0.0, nu, qp_iters


def _find_step(nlp: Any, ws: _Setup, point: Point, lin: _Linearisation, lam: np.ndarray, nu: float, mu: float,
               config: SqpConfig, b: Bounds) -> tuple[_Step, float]:
    """Solve the QP (elastic when inconsistent), line-search, and raise mu until a step is accepted.

    Returns the step and the LM shift mu it was found with.
    """
    nz, ng = point.z.size, b.lbg.size
    lower, upper = _qp_bounds(point, b)
    qp, nu_el, qp_iters, status = ws.plain, nu, 0, ""
    increases = 0
    retries = 0
    while True:
        if retries > config.max_qp_retries:
            if qp.elastic:
                break
            # The linearisation is consistent but no step helps: try the elastic QP before giving up.
            qp, nu_el, retries = ws.elastic, max(nu, config.elastic_penalty_min), 0
        res = qp.solve(lin.hess_nz, mu + lin.shift, lin.jac_nz, lin.grad, lower, upper, lam, nu_el)
        qp_iters += res.iters
        status = res.status
        if res.infeasible and not qp.elastic:
            qp, nu_el = ws.elastic, max(nu, config.elastic_penalty_min)
            continue
        if not res.usable:
            mu, retries = min(mu * config.lm_increase, config.lm_max), retries + 1
            continue
        x, y = res.x, res.y
        d, y_g = x[:nz], y[:ng]
        scale_z = 1 + np.max(np.abs(point.z), initial=0.0)
        tiny = np.max(np.abs(d), initial=0.0) <= config.tol_step * scale_z
        if tiny and point.viol_max <= config.tol_primal:
            return _Step(point, 0.0, 0.0, y[: ng + nz], nu, qp_iters, status, qp.elastic, "kkt"), mu
        new = None
        if not tiny:
            penalty = max(nu, nu_el) if qp.elastic else nu
            new, alpha, norm, nu, ls_iters = _line_search(nlp, point, d, y_g, lin, penalty, config, b, qp,
                                                          y, x)
            qp_iters += ls_iters
            if new is not None:
                return _Step(new, alpha, norm, y[: ng + nz], nu, qp_iters, status, qp.elastic), mu
        if qp.elastic:
            # No progress at this slack price: price feasibility higher; if even a very high price gives
            # no descent, z is (locally) a stationary point of the constraint violation.
            if increases >= config.elastic_max_increases:
                return _Step(None, penalty=nu, qp_iters=qp_iters, qp_status=status, elastic=True,
                             kind="infeasible"), mu
            nu_el, increases = nu_el * config.elastic_penalty_increase, increases + 1
            continue
        mu, retries = min(mu * config.lm_increase, config.lm_max), retries + 1
    return _Step(None, penalty=nu, qp_iters=qp_iters, qp_status=status, elastic=qp.elastic, kind="failed"), mu


# --------------------------------------------------------------------------------------------------
# The solver.


def _adapt_lm(mu: float, alpha: float, config: SqpConfig) -> float:
    """Levenberg-Marquardt rule on the accepted step length: a full step trusts the QP model more (mu
    down), a step cut below ``lm_short_step`` says the model is poor at that length (mu up), as with a
    ReLU field whose linearisation holds only up to the next activation kink."""
    if alpha == 1.0:
        return max(mu / config.lm_decrease, config.lm_min)
    if alpha < config.lm_short_step:
        return min(mu * config.lm_increase, config.lm_max)
    return mu


def _check_nlp(nlp: Any, z0: np.ndarray) -> None:
    for name in ("nz", "f", "g", "grad_f", "jac_g", "lbz", "ubz", "lbg", "ubg", "unpack"):
        if not hasattr(nlp, name):
            raise ValueError(f"the NLP lacks {name!r}; build it with formulations.nlp.build_nlp or "
                             "formulations.sqp_osqp.least_squares_nlp")
    if z0.shape != (nlp.nz,):
        raise ValueError(f"the start point must have shape ({nlp.nz},), got {z0.shape}")
    if not np.all(np.isfinite(z0)):
        raise ValueError("the start point contains NaN or inf")
    if np.any(np.asarray(nlp.lbz) > np.asarray(nlp.ubz)) or np.any(np.asarray(nlp.lbg) > np.asarray(nlp.ubg)):
        raise ValueError("a lower bound exceeds its upper bound in lbz/ubz or lbg/ubg")


def _warm_vector(warm: dict[str, Any], key: str, n: int) -> np.ndarray:
    v = np.asarray(warm.get(key, np.zeros(n)), dtype=float).ravel()
    if v.size != n:
        raise ValueError(f"warm[{key!r}] has {v.size} entries, the NLP needs {n}")
    return v


def solve(nlp: Any, z0: np.ndarray | None = None, config: SqpConfig = SqpConfig(),
          warm: dict[str, Any] | None = None) -> SolveResult:
    """Solve the NLP by SQP from ``z0`` (nz,), or from ``warm['x']`` when z0 is None.

    warm: the ``warm`` dict of an earlier result of this solver or of ``formulations.ipopt`` (keys ``x``,
    ``lam_g``, ``lam_x``; optionally ``penalty`` and ``lm``): its multipliers seed the QPs and the merit
    penalty. Returns a SolveResult whose ``poses`` is ``nlp.unpack(z)`` of the converged point, or of the
    best iterate (lowest l1 merit) when the status is not converged. ``iterations`` counts SQP
    iterations (QP linearisations); ``extra`` holds the KKT residuals at the returned point, the OSQP
    iteration total and how many steps came from the elastic QP.
    """
    # Ctrl-C only sets a flag here: raised inside a CasADi callback (the field) it would become a
    # RuntimeError; the loop checks the flag and the context raises KeyboardInterrupt on the way out
    with interrupt.deferring():
        return _solve(nlp, z0, config, warm)


def _solve(nlp: Any, z0: np.ndarray | None, config: SqpConfig, warm: dict[str, Any] | None) -> SolveResult:
    t_start = time.perf_counter()
    warm = dict(warm or {})
    if z0 is None:
        if "x" not in warm:
            raise ValueError("give z0 or a warm dict with 'x'")
        z0 = warm["x"]
    z0 = np.asarray(z0, dtype=float).ravel()
    _check_nlp(nlp, z0)
    b = Bounds(*(np.asarray(getattr(nlp, k), float).ravel() for k in ("lbz", "ubz", "lbg", "ubg")))
    nz, ng = nlp.nz, b.lbg.size
    ws = _setup(nlp, config)
    exact = config.hessian == "exact_regularised"
    lam = np.concatenate([_warm_vector(warm, "lam_g", ng), _warm_vector(warm, "lam_x", nz)])
    nu = max(float(warm.get("penalty", config.penalty_init)), config.penalty_init)
    mu = float(np.clip(warm.get("lm", config.lm_init), config.lm_min, config.lm_max))

    point = evaluate(nlp, z0, b)  # z0 clipped into the simple bounds; every QP step keeps it there
    if not point.finite:
        raise ValueError("f or g is not finite at the start point")
    history, trace = [point], []
    qp_total, n_elastic, it = 0, 0, 0
    status, message = Status.MAX_ITERATIONS, f"no convergence in {config.max_iter} iterations"
    while True:
        interrupt.check()  # a Ctrl-C seen by the flag, or caught by OSQP itself (its QP ends "interrupted")
        lin = _linearise(nlp, point, ng)
        kkt = kkt_residuals(lin.grad, lin.jac, lam[:ng], lam[ng:], point, b)
        if kkt_converged(kkt, config):
            status, message = Status.SOLVED, f"KKT conditions met after {it} iterations"
            break
        if it >= config.max_iter:
            break
        if time.perf_counter() - t_start > config.max_seconds:
            status, message = Status.TIME_LIMIT, f"time limit {config.max_seconds} s after {it} iterations"
            break
        lin.hess_nz = _nonzeros(ws.hess_fn, point.z, lam[:ng]) if exact else _nonzeros(ws.hess_fn, point.z)
        lin.shift = _psd_shift(lin.hess_nz, ws.plain.hmap, nz) if exact else 0.0
        step, mu = _find_step(nlp, ws, point, lin, lam, nu, mu, config, b)
        it += 1
        qp_total += step.qp_iters
        nu = step.penalty
        if step.kind == "kkt":
            lam = step.y
            kkt = kkt_residuals(lin.grad, lin.jac, lam[:ng], lam[ng:], point, b)
            trace.append(_trace_row(it, t_start, point, step, mu, nu, kkt))
            status = Status.SOLVED
            message = f"QP step below tol_step at a feasible point after {it} iterations"
            break
        if step.kind == "infeasible":
            status = Status.INFEASIBLE
            message = (f"iteration {it}: no descent even with the violation priced at "
                       f"{config.elastic_penalty_increase:g}^{config.elastic_max_increases} x the merit "
                       f"penalty (max violation {point.viol_max:.3g}): locally infeasible")
            break
        if step.kind == "failed":
            status = Status.NUMERICAL_ERROR
            message = (f"iteration {it}: no step decreases the l1 merit (OSQP status {step.qp_status!r}, "
                       f"LM shift {mu:.3g})")
            break
        n_elastic += int(step.elastic)
        point = step.point
        lam = lam + step.alpha * (step.y - lam)
        mu = _adapt_lm(mu, step.alpha, config)
        history.append(point)
        trace.append(_trace_row(it, t_start, point, step, mu, nu, kkt))

    if not status.converged:
        best = min(history, key=lambda p: p.merit(nu))
        if best is not point:
            point = best
            lin = _linearise(nlp, point, ng)
            kkt = kkt_residuals(lin.grad, lin.jac, lam[:ng], lam[ng:], point, b)
    return SolveResult(
        poses=np.asarray(nlp.unpack(point.z)),
        status=status,
        iterations=it,
        objective=point.f,
        seconds=time.perf_counter() - t_start,
        trace=trace,
        warm={"x": point.z.copy(), "lam_g": lam[:ng].copy(), "lam_x": lam[ng:].copy(), "penalty": nu,
              "lm": mu},
        message=message,
        extra={"kkt": kkt, "violation": point.viol_max, "qp_iterations": qp_total,
               "elastic_steps": n_elastic},
    )


def _trace_row(it: int, t_start: float, point: Point, step: _Step, mu: float, nu: float,
               kkt: dict[str, float]) -> dict[str, Any]:
    """One trace row; ``stationarity`` is the KKT residual at the start of the iteration."""
    return {
        "iter": it,
        "wall_s": time.perf_counter() - t_start,
        "objective": point.f,
        "violation": point.viol_max,
        "step": step.norm,
        "alpha": step.alpha,
        "stationarity": kkt["stationarity"],
        "lm": mu,
        "penalty": nu,
        "qp_iterations": step.qp_iters,
        "elastic": float(step.elastic),
    }


__all__ = ["CasadiNlp", "SqpConfig", "least_squares_nlp", "prepare", "solve"]
