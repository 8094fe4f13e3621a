"""Non-negative convolutional sparse coding: 1D, multichannel, batched.

For every signal ``s_b`` of a batch (``B`` signals of ``C`` channels and
length ``L``) and a dictionary of ``M`` atoms ``d_m`` (``C`` channels, width
``W <= L``), :func:`cbpdn` solves convolutional basis pursuit denoising with
non-negative coefficients::

    minimise over x_{b,m} >= 0:
        1/2 || sum_m d_m * x_{b,m} - s_b ||_2^2 + lam sum_m || x_{b,m} ||_1

where ``*`` is circular convolution along the last axis (length ``L``), the
same coefficient map ``x_{b,m}`` driving all channels of atom ``m`` and the
norm summing over channels. A coefficient at position ``l`` places atom
sample ``centre`` (default ``W // 2``) at position ``l``::

    model[b, c, l] = sum_m sum_w atoms[m, c, w] x[b, m, (l - w + centre) mod L]

The solver is ADMM with the splitting ``x = y`` (Wohlberg 2016, as SPORCO's
``ConvBPDN``): the ``x``-step is a ridge regression that is diagonal in the
frequency domain and is solved per rFFT frequency. With fewer channels than
atoms (``C < M``) the ``M x M`` system ``(D^H D + rho I) x = b`` of every
frequency is solved by the Woodbury identity
``x = (b - D^H (rho I + D D^H)^{-1} D b) / rho``, with the ``C x C`` inverses
computed once per value of ``rho`` (``C >= M``: the ``M x M`` inverses). With
``b = rho w_hat``, ``w = y - u + D^T s / rho``, the step is
``x_hat = w_hat - P D w_hat`` with ``P = D^H (rho I + D D^H)^{-1}``: one
iteration costs one rFFT, two batched matrix products and one inverse rFFT,
and a change of ``rho`` only the small inverses. The ``y``-step is the
non-negative soft threshold ``y = max(0, x_relaxed + u - lam / rho)``; ``rho``
is adapted by residual balancing.

Convergence: ADMM converges linearly, slowly when neighbouring atoms are
nearly alike (EPI atoms of neighbouring depths). On EPI-like test data
(M = 121, C = 19, W = 15, ``lam_rel`` 0.02-0.2) the objective came within
1e-3 of its optimum after 100-250 iterations, while the default ``tol =
1e-4`` took 650-900 iterations (``tol = 1e-3``: about 300).

Everything is written once against the Python array API standard (through
``array_api_compat``): NumPy, ``array_api_strict``, CuPy or PyTorch arrays go
in and the same kind comes out, with the input's floating dtype (float32 is
computed in float32 / complex64). For NumPy inputs the FFTs are taken from
:mod:`scipy.fft`, which computes the same transforms 3-5x faster than
:mod:`numpy.fft` on these shapes, and, when ``threadpoolctl`` is installed,
BLAS runs on one thread during the solve (multithreaded OpenBLAS made the
small per-frequency products 20-100x slower on a busy 2-core machine).

Inside the solver, frequency-domain arrays are laid out as ``(F, M, B)``
(``F = L // 2 + 1``) and spatial ones as ``(L, M, B)``, so that the products
with the per-frequency dictionary ``(F, C, M)`` are plain batched matrix
products with large inner dimensions.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from dataclasses import dataclass
from typing import Any

import array_api_compat

from ..errors import InputError
from ..parallel import one_blas_thread

__all__ = ["CSCResult", "reconstruct", "objective", "lambda_max", "cbpdn"]

#: Default penalty, relative to the mean atom energy ``mean_m ||d_m||^2`` (see :func:`cbpdn`).
RHO_REL_DEFAULT = 3.0
#: Residual balancing: every ``_RHO_PERIOD`` iterations, when the relative primal residual
#: is more than ``_RHO_RATIO`` times the relative dual one (or less than 1 / ``_RHO_RATIO``
#: times), rho is multiplied (divided) by ``sqrt(ratio)``, at most ``_RHO_FACTOR``.
_RHO_PERIOD = 1
_RHO_FACTOR = 2.0
_RHO_RATIO = 1.2
#: The residuals (stopping test, residual balancing) are evaluated every ``_CHECK_PERIOD``
#: iterations (and at ``max_iter``): they cost ~10 % of an iteration.
_CHECK_PERIOD = 2


@dataclass(frozen=True)
class CSCResult:
    """Result of :func:`cbpdn`.

    Attributes
    ----------
    coef : array, shape (B, M, L)
        Non-negative, exactly sparse coefficient maps (the ADMM ``y`` iterate),
        same array namespace and dtype as the input signals.
    lam : float
        The l1 weight that was used.
    iterations : int
        ADMM iterations run (0 when ``lam >= lambda_max``: the solution is zero).
    converged : bool
        Whether both relative residuals fell below ``tol``.
    primal_residual, dual_residual : float
        Relative primal residual ``||x - y|| / max(||x||, ||y||)`` and relative
        dual residual ``rho ||y - y_prev|| / ||rho u||`` at the last iteration.
    """

    coef: Any
    lam: float
    iterations: int
    converged: bool
    primal_residual: float
    dual_residual: float


# --------------------------------------------------------------------------- helpers


class _Problem:
    """Validated arrays, namespace, dtypes and the atoms in the frequency domain."""

    def __init__(self, xp: Any, atoms: Any, L: int, centre: int | None) -> None:
        self.xp = xp
        self.M, self.C, self.W = (int(n) for n in atoms.shape)
        self.L = L
        self.F = L // 2 + 1
        self.centre = _check_centre(centre, self.W)
        self.dtype = atoms.dtype
        self.fft = _fft_module(xp)
        self.energy = float(xp.sum(atoms * atoms)) / self.M
        # h[m, c, (w - centre) mod L] = atoms[m, c, w]: the atom as a length-L kernel.
        pad = xp.zeros((self.M, self.C, L - self.W), dtype=self.dtype)
        h = xp.roll(xp.concat([atoms, pad], axis=-1), -self.centre, axis=-1)
        # Both layouts are transformed separately so that each comes out C-contiguous
        # (strided operands would take NumPy's matmul off BLAS).
        self.D = self.fft.rfft(xp.permute_dims(h, (2, 1, 0)), axis=0)  # (F, C, M)
        self.DH = xp.conj(self.fft.rfft(xp.permute_dims(h, (2, 0, 1)), axis=0))  # (F, M, C)
        self.cdtype = self.D.dtype

    def to_freq(self, a: Any) -> Any:
        """Spatial ``(L, K, B)`` -> frequency ``(F, K, B)``."""
        return self.fft.rfft(a, axis=0)

    def to_space(self, a: Any, scratch: bool = False) -> Any:
        """Frequency ``(F, K, B)`` -> spatial ``(L, K, B)`` (``scratch``: may overwrite ``a``)."""
        if scratch:
            return self.fft.irfft_scratch(a, n=self.L, axis=0)
        return self.fft.irfft(a, n=self.L, axis=0)

    def signals_freq(self, signals: Any) -> Any:
        """Signals ``(B, C, L)`` -> ``(F, C, B)``."""
        return self.to_freq(self.xp.permute_dims(signals, (2, 1, 0)))

    def correlate(self, signals: Any) -> Any:
        """``D^T s`` in the frequency domain, ``(F, M, B)``."""
        return self.DH @ self.signals_freq(signals)

    def atom_energy(self) -> float:
        """Mean over atoms of ``||d_m||^2``."""
        return self.energy


class _FFT:
    """rfft / irfft with the standard's signature: the namespace's own ones."""

    def __init__(self, xp: Any) -> None:
        self.xp = xp

    def rfft(self, a: Any, axis: int = -1) -> Any:
        return self.xp.fft.rfft(a, axis=axis)

    def irfft(self, a: Any, n: int | None = None, axis: int = -1) -> Any:
        return self.xp.fft.irfft(a, n=n, axis=axis)

    def irfft_scratch(self, a: Any, n: int | None = None, axis: int = -1) -> Any:
        """irfft that may overwrite ``a``."""
        return self.irfft(a, n=n, axis=axis)


class _SciPyFFT(_FFT):
    """For NumPy arrays: :mod:`scipy.fft` (same transforms, multithreaded, several times faster)."""

    def __init__(self, xp: Any, sfft: Any) -> None:
        super().__init__(xp)
        self.sfft = sfft

    def rfft(self, a: Any, axis: int = -1) -> Any:
        return self.sfft.rfft(a, axis=axis, workers=-1)

    def irfft(self, a: Any, n: int | None = None, axis: int = -1) -> Any:
        return self.sfft.irfft(a, n=n, axis=axis, workers=-1)

    def irfft_scratch(self, a: Any, n: int | None = None, axis: int = -1) -> Any:
        return self.sfft.irfft(a, n=n, axis=axis, workers=-1, overwrite_x=True)


def _fft_module(xp: Any) -> _FFT:
    if array_api_compat.is_numpy_namespace(xp):
        try:
            import scipy.fft as sfft
        except ImportError:  # pragma: no cover - scipy is a dependency
            return _FFT(xp)
        return _SciPyFFT(xp, sfft)
    return _FFT(xp)


def _blas_one_thread(xp: Any) -> contextlib.AbstractContextManager[Any]:
    """One BLAS thread for NumPy-backed arrays (:func:`lfmloc.parallel.one_blas_thread`)."""
    if not (
        array_api_compat.is_numpy_namespace(xp)
        or array_api_compat.is_array_api_strict_namespace(xp)
    ):
        return contextlib.nullcontext()
    return one_blas_thread()


def _check_centre(centre: int | None, W: int) -> int:
    if centre is None:
        return W // 2
    if isinstance(centre, bool) or not isinstance(centre, numbers.Integral):
        raise InputError(f"centre = {centre!r} must be an integer in [0, {W})")
    if not 0 <= int(centre) < W:
        raise InputError(f"centre = {centre} must be in [0, {W}) (the atom width is {W})")
    return int(centre)


def _float_dtype(xp: Any, *arrays: Any) -> Any:
    for a in arrays:
        if xp.isdtype(a.dtype, "complex floating"):
            raise InputError("complex arrays are not supported: pass real signals and atoms")
        if not xp.isdtype(a.dtype, ("real floating", "integral", "bool")):
            raise InputError(f"arrays of dtype {a.dtype} are not supported: pass real numbers")
    dtypes = [a.dtype for a in arrays if xp.isdtype(a.dtype, "real floating")]
    return xp.result_type(*dtypes) if dtypes else xp.float64


def _check_array(xp: Any, a: Any, name: str, shape: str) -> None:
    if a.ndim != 3:
        raise InputError(f"{name} must be a 3-D array {shape}, got shape {tuple(a.shape)}")
    if 0 in a.shape:
        raise InputError(f"{name} of shape {tuple(a.shape)} is empty: every axis needs length > 0")
    if not bool(xp.all(xp.isfinite(a))):
        raise InputError(f"{name} contain NaN or infinite values: remove or replace them")


def _check_atoms(xp: Any, atoms: Any) -> None:
    _check_array(xp, atoms, "atoms", "(M, C, W)")
    energy = xp.sum(xp.reshape(atoms * atoms, (atoms.shape[0], -1)), axis=1)
    if float(xp.min(energy)) == 0.0:
        m = int(xp.argmin(energy))
        raise InputError(f"atom {m} (of {atoms.shape[0]}) is all zero: remove zero atoms")


def _prepare(
    signals: Any, atoms: Any, centre: int | None, coef: Any = None
) -> tuple[_Problem, Any, Any, Any]:
    """Validate, cast to a common floating dtype and build the frequency-domain atoms."""
    arrays = (signals, atoms) if coef is None else (signals, atoms, coef)
    arrays = tuple(a for a in arrays if a is not None)
    try:
        xp = array_api_compat.array_namespace(*arrays)
    except TypeError as exc:
        raise InputError(
            f"signals, atoms and coef must be arrays of one array library ({exc})"
        ) from None
    dtype = _float_dtype(xp, *arrays)
    atoms = xp.astype(atoms, dtype, copy=False)
    _check_atoms(xp, atoms)
    M, C, W = atoms.shape
    L = None
    if signals is not None:
        signals = xp.astype(signals, dtype, copy=False)
        _check_array(xp, signals, "signals", "(B, C, L)")
        if signals.shape[1] != C:
            raise InputError(
                f"signals have {signals.shape[1]} channels but the atoms have {C}: "
                "pass atoms of shape (M, C, W) with the signals' C"
            )
        L = int(signals.shape[2])
    if coef is not None:
        coef = xp.astype(coef, dtype, copy=False)
        _check_array(xp, coef, "coef", "(B, M, L)")
        if coef.shape[1] != M:
            raise InputError(
                f"coef has {coef.shape[1]} maps but there are {M} atoms: pass coef of "
                "shape (B, M, L)"
            )
        if L is not None and (coef.shape[0], coef.shape[2]) != (signals.shape[0], L):
            raise InputError(
                f"coef of shape {tuple(coef.shape)} does not match signals of shape "
                f"{tuple(signals.shape)}: pass coef of shape (B, M, L)"
            )
        L = int(coef.shape[2])
    assert L is not None
    if W > L:
        raise InputError(f"atom width W = {W} exceeds the signal length L = {L}: use W <= L")
    return _Problem(xp, atoms, L, centre), signals, atoms, coef


def _check_lam(lam: Any, name: str = "lam") -> float:
    if isinstance(lam, bool) or not isinstance(lam, numbers.Real):
        raise InputError(f"{name} = {lam!r} must be a real number >= 0")
    lam = float(lam)
    if not math.isfinite(lam) or lam < 0:
        raise InputError(f"{name} = {lam} must be finite and >= 0")
    return lam


def _norm(xp: Any, a: Any) -> float:
    """Euclidean norm of a whole real array (a flat dot product: fast on every backend)."""
    v = xp.reshape(a, (-1,))
    return math.sqrt(max(float(xp.vecdot(v, v)), 0.0))


def _lambda_max_freq(p: _Problem, dhs: Any) -> float:
    """Largest entry of ``D^T s`` (given in the frequency domain), floored at 0."""
    return max(float(p.xp.max(p.to_space(dhs))), 0.0)


# --------------------------------------------------------------------------- public API


def reconstruct(atoms: Any, coef: Any, centre: int | None = None) -> Any:
    """Synthesise signals from coefficient maps: ``sum_m d_m * x_{b,m}`` (circular).

    Parameters
    ----------
    atoms : array, shape (M, C, W)
        Dictionary: ``M`` atoms of ``C`` channels and width ``W``.
    coef : array, shape (B, M, L)
        Coefficient maps, ``L >= W``.
    centre : int, optional
        Atom sample placed at a coefficient's position; default ``W // 2``.

    Returns
    -------
    array, shape (B, C, L)
        ``model[b, c, l] = sum_m sum_w atoms[m, c, w] coef[b, m, (l - w + centre) mod L]``,
        in the namespace of the inputs.
    """
    p, _, _, coef = _prepare(None, atoms, centre, coef)
    xp = p.xp
    with _blas_one_thread(xp):
        x_hat = p.to_freq(xp.permute_dims(coef, (2, 1, 0)))  # (F, M, B)
        return xp.permute_dims(p.to_space(p.D @ x_hat), (2, 1, 0))


def objective(signals: Any, atoms: Any, coef: Any, lam: float, centre: int | None = None) -> float:
    """CBPDN objective ``1/2 ||D x - s||^2 + lam ||x||_1``, summed over the batch.

    Parameters
    ----------
    signals : array, shape (B, C, L)
    atoms : array, shape (M, C, W)
    coef : array, shape (B, M, L)
    lam : float
        l1 weight, >= 0.
    centre : int, optional
        Atom sample at a coefficient's position; default ``W // 2``.

    Returns
    -------
    float
    """
    lam = _check_lam(lam)
    p, signals, atoms, coef = _prepare(signals, atoms, centre, coef)
    xp = p.xp
    model = reconstruct(atoms, coef, p.centre)
    fid = 0.5 * _norm(xp, model - signals) ** 2
    return fid + lam * float(xp.sum(xp.abs(coef)))


def lambda_max(signals: Any, atoms: Any, centre: int | None = None) -> float:
    """Smallest ``lam`` for which ``x = 0`` solves the non-negative problem.

    ``x = 0`` is optimal iff ``D^T s <= lam`` everywhere, so this is the largest
    entry of the correlations ``D^T s`` over the batch (0 when none is positive).

    Parameters
    ----------
    signals : array, shape (B, C, L)
    atoms : array, shape (M, C, W)
    centre : int, optional
        Atom sample at a coefficient's position; default ``W // 2``.

    Returns
    -------
    float
    """
    p, signals, _, _ = _prepare(signals, atoms, centre)
    with _blas_one_thread(p.xp):
        return _lambda_max_freq(p, p.correlate(signals))


def cbpdn(
    signals: Any,
    atoms: Any,
    lam: float | None = None,
    *,
    lam_rel: float = 0.05,
    centre: int | None = None,
    rho: float | None = None,
    max_iter: int = 500,
    tol: float = 1e-4,
    relax: float = 1.8,
) -> CSCResult:
    """Non-negative convolutional basis pursuit denoising of a batch, by ADMM.

    Solves, for every signal ``b`` independently (one shared ``lam``)::

        min_{x_b >= 0}  1/2 || sum_m d_m * x_{b,m} - s_b ||^2 + lam sum_m ||x_{b,m}||_1

    Parameters
    ----------
    signals : array, shape (B, C, L)
        ``B`` signals of ``C`` channels and length ``L``.
    atoms : array, shape (M, C, W)
        ``M`` atoms of ``C`` channels and width ``W <= L``.
    lam : float, optional
        l1 weight, >= 0. Default ``lam_rel * lambda_max(signals, atoms)``.
    lam_rel : float
        ``lam`` relative to :func:`lambda_max` when ``lam`` is not given.
    centre : int, optional
        Atom sample at a coefficient's position; default ``W // 2``.
    rho : float, optional
        Initial ADMM penalty. Default ``3 mean_m ||d_m||^2`` (``RHO_REL_DEFAULT``
        times the mean atom energy). The penalty has the units of ``D^T D``, so
        this does not depend on the scale of the signals or of the atoms; for
        unit-norm atoms it is SPORCO's ``50 lam + 1`` at ``lam = 0.04``. On
        EPI-like data (121 coherent atoms, ``lam_rel`` 0.02-0.2) initial values
        1-3 needed the fewest iterations; 10 or more converged far slower.
        It is then adapted by residual balancing at every residual test: when
        the relative primal residual ``r`` is more than 1.2 times the relative
        dual one ``s`` (or less than 1 / 1.2 times), rho is multiplied (divided)
        by ``sqrt(r / s)`` (at most 2) and ``u`` rescaled (SPORCO's scheme; it
        needed ~20 % fewer iterations than x2 every 10 iterations on a > 10x
        imbalance).
    max_iter : int
        Maximum number of ADMM iterations.
    tol : float
        Stop when the relative primal residual ``||x - y|| / max(||x||, ||y||)``
        and the relative dual residual ``rho ||y - y_prev|| / ||rho u||`` are
        both below ``tol`` (tested every second iteration and at ``max_iter``).
    relax : float
        Over-relaxation parameter in (0, 2).

    Returns
    -------
    CSCResult
        ``coef`` of shape (B, M, L), non-negative and exactly sparse, in the
        namespace and floating dtype of the inputs.
    """
    p, signals, _, _ = _prepare(signals, atoms, centre)
    xp = p.xp
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) or max_iter < 1:
        raise InputError(f"max_iter = {max_iter!r} must be a positive integer")
    if not isinstance(tol, numbers.Real) or not tol > 0:
        raise InputError(f"tol = {tol!r} must be a number > 0")
    if not isinstance(relax, numbers.Real) or not 0 < relax < 2:
        raise InputError(f"relax = {relax!r} must be in (0, 2)")
    if rho is not None and (not isinstance(rho, numbers.Real) or not 0 < rho < math.inf):
        raise InputError(f"rho = {rho!r} must be a finite number > 0 (or None for the default)")

    if lam is None:
        lam_rel = _check_lam(lam_rel, "lam_rel")
    else:
        lam = _check_lam(lam)
    with _blas_one_thread(xp):
        dts = p.to_space(p.correlate(signals))  # D^T s, (L, M, B)
        lmax = max(float(xp.max(dts)), 0.0)
        if lam is None:
            lam = lam_rel * lmax
        if lam >= lmax:  # x = 0 satisfies the optimality conditions exactly
            zero = xp.zeros((int(signals.shape[0]), p.M, p.L), dtype=p.dtype)
            return CSCResult(zero, lam, 0, True, 0.0, 0.0)
        rho = float(rho) if rho is not None else RHO_REL_DEFAULT * p.atom_energy()
        y, it, converged, r_rel, s_rel = _admm(
            p, dts, lam, rho, int(max_iter), float(tol), float(relax)
        )
    coef = xp.permute_dims(y, (2, 1, 0))
    return CSCResult(coef, lam, it, converged, r_rel, s_rel)


def _admm(
    p: _Problem, dts: Any, lam: float, rho: float, max_iter: int, tol: float, relax: float
) -> tuple[Any, int, bool, float, float]:
    """The ADMM iterations from ``dts = D^T s`` of shape (L, M, B); returns ``y`` (L, M, B)
    and the convergence record (iterations, converged, relative residuals)."""
    xp = p.xp
    C, M = p.C, p.M
    woodbury = C < M
    eye = xp.eye(C if woodbury else M, dtype=p.cdtype)

    def factor(rho: float) -> Any:
        """The per-frequency operator of the x-step for this rho (see the loop)."""
        if woodbury:  # P = D^H (rho I + D D^H)^{-1}, (F, M, C)
            return p.DH @ xp.linalg.inv(rho * eye + p.D @ p.DH)
        return rho * xp.linalg.inv(rho * eye + p.DH @ p.D)  # rho (D^H D + rho I)^{-1}

    op = factor(rho)
    dts_rho = dts / rho
    y = xp.zeros(dts.shape, dtype=p.dtype)
    u = xp.zeros(dts.shape, dtype=p.dtype)
    thr = xp.asarray(lam / rho, dtype=p.dtype)
    r_rel = s_rel = math.inf
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        # x-step: x = (D^T D + rho I)^{-1} (D^T s + rho (y - u)) = rho A^{-1} w with
        # w = y - u + D^T s / rho; per frequency, rho A^{-1} W = W - P D W (Woodbury).
        w = y - u
        w += dts_rho
        z = p.to_freq(w)
        del w
        if woodbury:
            z -= op @ (p.D @ z)
        else:
            z = op @ z
        x = p.to_space(z, scratch=True)
        del z
        # Over-relaxation, then y-step and u-step with v = x_relaxed + u.
        if relax != 1.0:
            v = x * relax
            v += (1.0 - relax) * y
        else:
            v = x + 0.0
        v += u
        u = xp.minimum(v, thr)  # u = v - y = min(v, lam / rho)
        v -= u  # y = max(v - lam / rho, 0), bit for bit
        y_new = v
        del v
        if it % _CHECK_PERIOD and it < max_iter:
            y = y_new
            continue

        nx, ny, nu = _norm(xp, x), _norm(xp, y_new), _norm(xp, u)
        x -= y_new
        r = _norm(xp, x)
        y -= y_new
        s = rho * _norm(xp, y)
        y = y_new
        den = max(nx, ny)
        r_rel = r / den if den > 0 else 0.0
        s_rel = s / (rho * nu) if nu > 0 else (0.0 if s == 0 else math.inf)
        if r_rel < tol and s_rel < tol:
            converged = True
            break
        # Residual balancing (Wohlberg 2017): scale rho by sqrt(r / s), at most _RHO_FACTOR,
        # when the relative residuals differ by more than _RHO_RATIO.
        if it % _RHO_PERIOD == 0 and it < max_iter and r_rel > 0 and s_rel > 0:
            ratio = r_rel / s_rel
            if ratio > _RHO_RATIO or ratio < 1.0 / _RHO_RATIO:
                mult = min(math.sqrt(max(ratio, 1.0 / ratio)), _RHO_FACTOR)
                new_rho = rho * mult if ratio > 1.0 else rho / mult
                u *= rho / new_rho
                rho = new_rho
                op = factor(rho)
                dts_rho = dts / rho
                thr = xp.asarray(lam / rho, dtype=p.dtype)
    return y, it, converged, float(r_rel), float(s_rel)
