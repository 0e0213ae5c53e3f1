"""The rules of the Levenberg-Marquardt iteration, written once for both bundle adjustments.

An iteration solves the damped normal equations (the points eliminated by the Schur complement),
tries the step, and keeps it if the cost falls. What every driver shares is here: the start
of the damping, Nielsen's update of it from the gain ratio (actual / predicted decrease), its
growth after a rejected step, when it counts as saturated, and the stopping tests with their
texts (a small decrease stops the iteration only where the Gauss-Newton model agrees that little
is left: :func:`certified_stop`). The affine driver
(:func:`retinalib.curvature.affine.bundle.levenberg_marquardt`, Python, on problem objects) runs
these functions as Python (``.py_func``); the perspective driver
(:func:`retinalib.curvature.perspective._kernels.levenberg_marquardt`) is compiled and calls them
compiled. Both call the same compiled damping scales (:func:`damping_scales`) and damped point-block
inverses (:func:`damped_point_inverses`).

Both drivers run with BLAS on one thread (:func:`one_blas_thread`): their matrices are small (the
reduced system has under 200 unknowns, the Schur complement's products are O(n v^2) thin GEMMs),
so a thread pool brings no speed, and on a loaded machine its waiting threads made CABA-LDU six
times slower (#28). The solver sets this itself, whatever the environment says.

>>> lam, nu = accepted_damping(START_DAMPING, 1.0, 1.0)  # the step did what the model predicted
>>> round(lam / START_DAMPING, 6), nu
(0.333333, 2.0)
>>> STATUS[stop_status(1e-7, 1.0, 1.0, 1.0, 1e-5, 1e-10)]
'relative cost decrease below ftol'
>>> certified_stop(0.05, 1.0, 1e-5)  # ... but the Gauss-Newton model still sees 5 % of the cost to go
False
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np
from numba import njit

#: The damping (lambda) an adjustment starts from, and the factor (nu) it first grows by.
START_DAMPING, START_GROWTH = 1e-3, 2.0
#: Bounds of the damping. An accepted step is kept whatever the damping becomes; rejected steps that
#: drive it above the upper bound mean no step decreases the cost, and the iteration stops (saturated).
MIN_DAMPING, MAX_DAMPING = 1e-12, 1e12
#: A cost below this times the number of observed values is zero (exact data).
ZERO_COST_PER_VALUE = 1e-24

#: Why an adjustment stopped; the index is what the drivers return.
STATUS = ("cost at zero (exact data)", "no further decrease (damping saturated)",
          "relative cost decrease below ftol", "step below xtol", "maximum iterations reached")
AT_ZERO, SATURATED, BELOW_FTOL, BELOW_XTOL, MAX_ITERATIONS = range(5)
#: :func:`stop_status` of an iteration that goes on.
GOING_ON = -1


#: Nielsen's update lowers the damping by at most this factor per accepted step ...
DECREASE_FLOOR = 1.0 / 3.0
#: ... and by at most this one after an accelerated step (the affine driver's geodesic acceleration). Measured
#: on the 24 scenes of ``benchmarks/caba_ldu_iterations.py`` (1806 iterations without the acceleration): with
#: it 1271 at 1/3, 1059 at 1/10, 970 at 1/100, every final cost within 1e-5 of the unaccelerated one or lower;
#: 910 at 1/1000, one run 2.7e-4 above. Without the acceleration 1/100 gave 1529 and stopped one run 7 %
#: above the cost 1/3 reached.
ACCELERATED_DECREASE_FLOOR = 0.01
#: The compiled perspective driver's floor after an accelerated step (``PerspectiveProblem.solve``). On the start
#: screens of the bundle benchmark's 4 x 300 scene (seeds 0-2, five starts each; 874 iterations with the plain steps,
#: 151-190 ms): 289 iterations and 102 ms at 1/3, 255 and 96 ms at 1/10, 261 and 142 ms at 1/100 (its steps were then
#: rejected two times in three, and each rejection costs a Schur complement).
PERSPECTIVE_ACCELERATED_DECREASE_FLOOR = 0.1
#: Geodesic acceleration (Transtrum and Sethna 2012): the finite step ``h`` of the residuals' second
#: directional derivative, and the largest ratio 2 |a| / |v| of the acceleration to the velocity (the LM step)
#: that is taken (their paper's values); beyond it the plain step is tried. (Counting a large ratio as a
#: rejected step, as the paper does, cost a Schur complement each time: 56 more at 4 x 30 000.)
GEODESIC_H, GEODESIC_ALPHA = 0.1, 0.75


@njit(cache=True)
def accepted_damping(lam, decrease, predicted, floor=DECREASE_FLOOR):
    """Return (lambda, nu) after an accepted step: Nielsen's update from the gain ratio (lambda lowered by at
    most ``floor``), nu reset."""
    # from a gain of 0.94 on the factor is 1/3: the cap changes no value and keeps Python's ** from
    # overflowing when rounding leaves the predicted decrease at zero
    gain = min(decrease / max(predicted, 1e-300), 2.0)
    return max(lam * max(floor, 1.0 - (2.0 * gain - 1.0) ** 3), MIN_DAMPING), START_GROWTH


@njit(cache=True)
def geodesic_accepted(acceleration_norm, velocity_norm):
    """Whether the geodesic acceleration ``a`` of a step ``v`` is small enough to take the step ``v + a / 2``:
    ``2 |a| <= GEODESIC_ALPHA |v|`` (beyond it the second-order term is too large for its finite-difference
    estimate and the truncated expansion to be trusted)."""
    return 2.0 * acceleration_norm <= GEODESIC_ALPHA * velocity_norm


@njit(cache=True)
def rejected_damping(lam, nu):
    """Return (lambda, nu, saturated) after a rejected step: lambda grows by nu, nu doubles."""
    lam = lam * nu
    return lam, nu * 2.0, lam > MAX_DAMPING


@njit(cache=True)
def stop_status(decrease, previous_cost, step, size, ftol, xtol):
    """After an accepted step: :data:`BELOW_FTOL` when the relative cost decrease is at most ``ftol``,
    :data:`BELOW_XTOL` when the step is at most ``xtol`` relative to the parameters' size, else
    :data:`GOING_ON`."""
    if decrease <= ftol * previous_cost:
        return BELOW_FTOL
    if step <= xtol * (size + xtol):
        return BELOW_XTOL
    return GOING_ON


#: The damping of the check in :func:`certified_stop` (Marquardt's, relative to the diagonal): Gauss-Newton in
#: every direction the data determine to more than 1e-6 of its diagonal curvature. At zero damping the nearly
#: singular directions alone, where the gradient is rounding, predicted ~1e-5 of the cost: CABA-LDU on
#: distorted nodal-point scenes (notebook 02) then ran 400-800 iterations to certify a minimum that 1e-9 to
#: 1e-3 damping all put at 1e-7 of the cost to go.
CERTIFY_DAMPING = 1e-6


@njit(cache=True)
def certified_stop(predicted_gn, cost, ftol):
    """Whether an ftol stop (:data:`BELOW_FTOL`) may stand: the undamped Gauss-Newton step from the new point
    is predicted to lower the cost by at most ``ftol`` of it.

    A small decrease alone does not mean a minimum. In the long curved valley of CABA-LDU's relief
    (#28) the damping grows after an overshoot, and the next steps are short and lower the cost by
    1e-6 of it, between stretches of 1e-2: on 90-degree caps of 100 points (1 px, the paper's k) 2 of
    8 CABA-LDU(5) runs stopped there 1-10 % above their minimum, and CABA-LDU(2) on the bundle
    benchmark's 4 x 3 000 scene of seed 2 7.8 % above it with half its relief. The model's
    prediction for the undamped step measures the distance to a stationary point (zero at one),
    whatever the damping was. The drivers compute it only when the ftol test fires, and reuse its
    normal equations in the next iteration when the stop does not stand.
    """
    return predicted_gn <= ftol * cost


@njit(cache=True)
def damping_scales(u, vb):
    """Return Marquardt's damping scales (du, dv): the diagonals of the global block U (P x P) and of the point
    blocks V_j (n, 3, 3), floored at 1e-12 of the largest (at least 1) so that a zero diagonal still gets damped."""
    ng, n = u.shape[0], vb.shape[0]
    du = np.empty(ng)
    umax = 1.0
    for p in range(ng):
        umax = max(umax, u[p, p])
    for p in range(ng):
        du[p] = max(u[p, p], 1e-12 * umax)
    dv = np.empty((n, 3))
    vmax = 1.0
    for j in range(n):
        for c in range(3):
            vmax = max(vmax, vb[j, c, c])
    for j in range(n):
        for c in range(3):
            dv[j, c] = max(vb[j, c, c], 1e-12 * vmax)
    return du, dv


@njit(cache=True, error_model="numpy")
def damped_point_inverses(vb, dv, lam):
    """Return (V_j + lam diag(dv_j))^-1 for every point block (n, 3, 3), by the adjugate of the symmetric block
    (cheaper than a batched LAPACK call for 3 x 3). A singular block gives inf / NaN, as numpy's division
    would, not an exception (error_model numpy): the drivers' damping keeps every block positive definite,
    so only a direct call can meet one."""
    n = vb.shape[0]
    out = np.empty((n, 3, 3))
    for j in range(n):
        a, b, c = vb[j, 0, 0] + lam * dv[j, 0], vb[j, 0, 1], vb[j, 0, 2]
        d, e, f = vb[j, 1, 1] + lam * dv[j, 1], vb[j, 1, 2], vb[j, 2, 2] + lam * dv[j, 2]
        c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
        c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
        det = a * c00 + b * c01 + c * c02
        out[j, 0, 0], out[j, 0, 1], out[j, 0, 2] = c00 / det, c01 / det, c02 / det
        out[j, 1, 0], out[j, 1, 1], out[j, 1, 2] = c01 / det, c11 / det, c12 / det
        out[j, 2, 0], out[j, 2, 1], out[j, 2, 2] = c02 / det, c12 / det, c22 / det
    return out


@contextmanager
def one_blas_thread():
    """Within the block, BLAS (numpy's, scipy's, and the one numba's compiled linear algebra calls) runs on one
    thread; the previous limits come back when the last open block closes. The OpenBLAS we ship keeps one limit
    per process, so blocks are counted across threads: the first sets it, nested ones cost nothing; the thread
    that sets or restores it takes threadpoolctl's control of OpenBLAS for that moment
    (:func:`_release_openblas_control`), whichever thread it is.

    >>> import numpy as np
    >>> with one_blas_thread():
    ...     float(np.ones((3, 3)) @ np.ones(3) @ np.ones(3))
    9.0
    """
    global _OPEN_BLOCKS, _LIMITS
    with _LOCK:
        if _OPEN_BLOCKS == 0:
            _release_openblas_control()
            _LIMITS = _blas_controller().limit(limits=1, user_api="blas")
            _release_openblas_control()
        _OPEN_BLOCKS += 1
    try:
        yield
    finally:
        with _LOCK:
            _OPEN_BLOCKS -= 1
            if _OPEN_BLOCKS == 0:
                _release_openblas_control()
                _LIMITS.restore_original_limits()
                _release_openblas_control()
                _LIMITS = None


def _blas_controller():
    """threadpoolctl's view of the loaded BLAS libraries, found again only after a module was imported.

    Finding them reads the process's loaded libraries (about 1 ms, as long as a small adjustment);
    threadpoolctl (3.8) caches its view until the count of imported modules changes (a BLAS comes
    with a compiled module's import; one loaded by ctypes alone goes unlimited until the next import).
    """
    import threadpoolctl

    cached = getattr(threadpoolctl, "get_cached_controller", None)  # absent before threadpoolctl 3.8
    return cached() if cached is not None else threadpoolctl.ThreadpoolController()


def _release_openblas_control():
    """Let the next thread set OpenBLAS's limit. threadpoolctl (3.8) lets only one thread set the process-wide
    OpenBLAS limit, the first that sets it, until that thread clears it; other threads' settings are silently
    dropped. The blocks above are counted across threads, so the thread that closes the last one may not be
    the one that opened the first: without this its restore was dropped and BLAS stayed on one thread for the
    rest of the process (and a thread's limit was dropped while another thread held the control)."""
    from threadpoolctl import OpenBLASController

    clear = getattr(OpenBLASController, "clear_controlling_thread", None)  # absent before threadpoolctl 3.8
    if clear is not None:
        clear(force=True)


_LOCK = threading.Lock()
#: How many :func:`one_blas_thread` blocks are open in this process, and the limits the first one set.
_OPEN_BLOCKS, _LIMITS = 0, None
