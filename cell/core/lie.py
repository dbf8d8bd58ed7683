"""GA(2), the Lie group of 2-D affine transformations (thesis §3.1.3–3.3).

Group elements are 3×3 homogeneous matrices ``[[a, b, tx], [c, d, ty], [0, 0, 1]]`` acting
on image points in pixels. Algebra elements are 6-vectors of coordinates on the thesis's
generators (eq. 3.4), in this order:

====  =========================  ======================
index mode                       unit
====  =========================  ======================
0     x translation              px
1     y translation              px
2     rotation                   rad
3     dilation                   ln(scale)
4     shear (stretch x, squash y) dimensionless
5     shear at 45°               dimensionless
====  =========================  ======================

``exp`` and ``log`` use closed forms for the 2×2 linear part, so the hot path (``fit`` then
``log`` on every camera frame) never calls scipy. With k cameras, the stacked functions
work on 6k-vectors laid out camera by camera, and on ``(k, 3, 3)`` arrays of matrices.

Errors::

    ValueError
     └── AffineError      a matrix or point set that has no meaningful affine reading
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "GENERATORS",
    "MODE_NAMES",
    "AffineError",
    "AffineFit",
    "between",
    "compose",
    "exp",
    "exp_parts",
    "fit",
    "hat",
    "interpolate",
    "inverse",
    "log",
    "log_parts",
    "stack_between",
    "stack_compose",
    "stack_exp",
    "stack_fit",
    "stack_interpolate",
    "stack_inverse",
    "stack_log",
    "vee",
]

FloatArray = NDArray[np.float64]

MODE_NAMES: tuple[str, ...] = ("tx", "ty", "rotation", "dilation", "shear", "shear45")

GENERATORS: FloatArray = np.array(
    [
        [[0, 0, 1], [0, 0, 0], [0, 0, 0]],  # G1: x translation
        [[0, 0, 0], [0, 0, 1], [0, 0, 0]],  # G2: y translation
        [[0, -1, 0], [1, 0, 0], [0, 0, 0]],  # G3: rotation
        [[1, 0, 0], [0, 1, 0], [0, 0, 0]],  # G4: dilation
        [[1, 0, 0], [0, -1, 0], [0, 0, 0]],  # G5: shear, stretch x and squash y
        [[0, 1, 0], [1, 0, 0], [0, 0, 0]],  # G6: shear at 45°
    ],
    dtype=np.float64,
)
GENERATORS.setflags(write=False)

# A point set whose RMS spread across its best-fit line is below this fraction of its
# spread along it is treated as collinear: the fitted shear/scale would be noise.
_COLLINEAR_RATIO = 1e-3
_LAST_ROW_TOL = 1e-9
# Below this |δ| (δ = N², N the traceless part of the linear block) the divided difference
# in the translation block's closed form loses digits to cancellation, so a power series
# in δ takes over (see _phi_coeffs).
_PHI_SERIES_DELTA = 1e-4
_PHI_MOMENTS = 8
# g_7's series coefficients 1/(k!·(8 + k)), highest first, cut at 6, 9, 13 and 19 terms.
_G7_HORNER = tuple(
    tuple(1.0 / (math.factorial(k) * (8 + k)) for k in range(n - 1, -1, -1)) for n in (6, 9, 13, 19)
)
_INV_FACT = tuple(1.0 / math.factorial(n) for n in range(_PHI_MOMENTS))


class AffineError(ValueError):
    """A matrix or point set that has no meaningful reading as an element of GA(2)."""


@dataclass(frozen=True)
class AffineFit:
    """Result of :func:`fit`.

    Attributes:
        matrix: 3×3 affine map taking source pixels to destination pixels.
        rms_px: root-mean-square residual of the fit, in pixels.
    """

    matrix: FloatArray
    rms_px: float


def hat(v: ArrayLike) -> FloatArray:
    """Algebra coordinates (6,) to the 3×3 algebra matrix ``Σ v_i G_i``."""
    t1, t2, r, s, h, g = _as_vec6(v)
    return np.array([[s + h, g - r, t1], [r + g, s - h, t2], [0.0, 0.0, 0.0]], dtype=np.float64)


def vee(x: ArrayLike) -> FloatArray:
    """3×3 algebra matrix to its coordinates (6,) on the generators; inverse of :func:`hat`.

    Raises:
        AffineError: if ``x`` is not 3×3 or its last row is not zero.
    """
    m = np.asarray(x, dtype=np.float64)
    if m.shape != (3, 3):
        raise AffineError(f"an algebra matrix must be 3x3, got shape {m.shape}")
    if np.any(np.abs(m[2]) > _LAST_ROW_TOL):
        raise AffineError("an algebra matrix of GA(2) must have a last row of zeros")
    a, b, c, d = m[0, 0], m[0, 1], m[1, 0], m[1, 1]
    return np.array(
        [m[0, 2], m[1, 2], 0.5 * (c - b), 0.5 * (a + d), 0.5 * (a - d), 0.5 * (c + b)],
        dtype=np.float64,
    )


def exp(v: ArrayLike) -> FloatArray:
    """The exponential map (eq. 3.7): algebra coordinates (6,) to a 3×3 affine matrix."""
    m00, m01, tx, m10, m11, ty = exp_parts(*_as_vec6(v))
    return np.array([[m00, m01, tx], [m10, m11, ty], [0.0, 0.0, 1.0]], dtype=np.float64)


def exp_parts(
    t1: float, t2: float, r: float, s: float, h: float, g: float
) -> tuple[float, float, float, float, float, float]:
    """:func:`exp` on plain floats, unchecked: the top two rows ``(a, b, tx, c, d, ty)``.

    For the control loop's hot path (the trajectory's samples), where the coordinates are
    known finite and numpy's per-call overhead would be most of the cost.
    """
    # Linear block L = s·I + N, with N traceless and N² = δ·I.
    n01, n10 = g - r, g + r
    delta = h * h + n01 * n10
    e = math.exp(s)
    c, k = _cosh_sinhc(delta)
    ek = e * k
    # Translation block: V·t with V = ∫₀¹ e^{uL} du = c0·I + c1·N.
    c0, c1 = _phi_coeffs(s, delta)
    return (
        e * c + ek * h,
        ek * n01,
        (c0 + c1 * h) * t1 + c1 * n01 * t2,
        ek * n10,
        e * c - ek * h,
        c1 * n10 * t1 + (c0 - c1 * h) * t2,
    )


def log(a: ArrayLike) -> FloatArray:
    """The principal logarithm (eq. 3.12): a 3×3 affine matrix to algebra coordinates (6,).

    Raises:
        AffineError: if the last row is not ``[0, 0, 1]``, the matrix is singular or
            mirrors the image (det ≤ 0), or it has no real principal logarithm (an
            eigenvalue of its linear part on the negative real axis, e.g. a 180° turn).
    """
    m = _as_affine(a)
    (a00, a01, t0), (a10, a11, t1) = m[:2].tolist()
    return np.array(log_parts(a00, a01, a10, a11, t0, t1), dtype=np.float64)


def log_parts(
    a00: float, a01: float, a10: float, a11: float, t0: float, t1: float
) -> tuple[float, float, float, float, float, float]:
    """:func:`log` on the top two rows of the matrix as plain floats, ``[[a00, a01, t0],
    [a10, a11, t1]]``: the algebra coordinates (6) as a tuple.

    The hot path's form (:class:`cell.core.control.AffinePoseMeter`, the trajectory's
    samples); the last row is taken to be [0, 0, 1]. Raises ``AffineError`` as :func:`log`.
    """
    det = a00 * a11 - a01 * a10
    scale = max(abs(a00), abs(a01), abs(a10), abs(a11))
    if not math.isfinite(det) or scale == 0.0 or abs(det) <= 1e-12 * scale * scale:
        raise AffineError(
            "the affine matrix is singular: it collapses the image onto a line or a point"
        )
    if det < 0.0:
        raise AffineError(
            "the affine matrix reverses orientation (det < 0, a mirror image); "
            "GA(2) servoing needs an orientation-preserving map"
        )
    # Linear block M = m·I + K with K traceless and K² = disc·I.
    m = 0.5 * (a00 + a11)
    k00, k01, k10 = 0.5 * (a00 - a11), a01, a10
    disc = m * m - det
    beta = _log_beta(m, disc, det)
    half_log_det = 0.5 * math.log(det)
    # log M = ½·ln(det)·I + β·K, so the traceless part of the algebra is N = β·K.
    s = half_log_det
    h = beta * k00
    n01 = beta * k01
    n10 = beta * k10
    r = 0.5 * (n10 - n01)
    g = 0.5 * (n10 + n01)
    delta = beta * beta * disc
    # The translation coordinates solve V·τ = t with V = c0·I + c1·N.
    c0, c1 = _phi_coeffs(s, delta)
    v00, v01, v10, v11 = c0 + c1 * h, c1 * n01, c1 * n10, c0 - c1 * h
    vdet = v00 * v11 - v01 * v10
    tau0 = (v11 * t0 - v01 * t1) / vdet
    tau1 = (v00 * t1 - v10 * t0) / vdet
    return tau0, tau1, r, s, h, g


def _log_beta(m: float, disc: float, det: float) -> float:
    """β with log M = ½ ln(det) I + β K, where M = m·I + K, K² = disc·I."""
    # atanh and atan2 are accurate for small arguments, so atanh(x)/x and atan2(ω, m)/ω
    # need no series near the identity.
    if disc > 0.0:
        root = math.sqrt(disc)
        if m <= 0.0 or m - root <= 0.0:
            raise AffineError(
                "the affine matrix has no real principal logarithm: its linear part has a "
                "negative eigenvalue (the marker image is flipped through a half turn)"
            )
        # ½·ln((m + √disc)/(m − √disc))/√disc
        return math.atanh(root / m) / root
    if disc < 0.0:
        omega = math.sqrt(-disc)
        return math.atan2(omega, m) / omega
    # disc == 0: a repeated eigenvalue m, with det > 0 so m ≠ 0.
    if m < 0.0:
        raise AffineError(
            "the affine matrix has no real principal logarithm: it turns the image by "
            "exactly 180 degrees, where the rotation angle is ambiguous"
        )
    return 1.0 / m


def _cosh_sinhc(delta: float) -> tuple[float, float]:
    """(cosh √δ, sinh √δ / √δ), continued analytically to δ < 0 (cos, sinc).

    cosh, sinh, cos and sin are accurate to the last bit for small arguments too, so the
    ratios need no series.
    """
    if delta > 0.0:
        root = math.sqrt(delta)
        return math.cosh(root), math.sinh(root) / root
    if delta < 0.0:
        root = math.sqrt(-delta)
        return math.cos(root), math.sin(root) / root
    return 1.0, 1.0


def _g_moments(a: float, count: int) -> list[float]:
    """g_n(a) = ∫₀¹ uⁿ e^{au} du for n < count."""
    ea = math.exp(a)
    if abs(a) < 1.0:
        # Series for the top moment, then the downward recurrence, stable for small |a|.
        top = count - 1
        acc, term = 0.0, 1.0
        for k in range(40):
            acc += term / (top + k + 1)
            term *= a / (k + 1)
            if abs(term) < 1e-19:
                break
        g = [0.0] * count
        g[top] = acc
        for n in range(top, 0, -1):
            g[n - 1] = (ea - a * g[n]) / n
        return g
    # Upward recurrence g_n = (e^a − n·g_{n−1})/a, stable for |a| ≥ 1.
    out = [math.expm1(a) / a]
    for n in range(1, count):
        out.append((ea - n * out[-1]) / a)
    return out


def _phi_coeffs(a: float, delta: float) -> tuple[float, float]:
    """(c0, c1) with ∫₀¹ e^{u(aI+N)} du = c0·I + c1·N, where N² = δ·I.

    With λ± = a ± √δ the eigenvalues of aI + N and φ(z) = (e^z − 1)/z, c0 is the mean of
    φ(λ±) and c1 their divided difference. The closed forms below use expm1 and the
    half-angle form of e^{iω} − 1, so φ itself never cancels; what is left is the divided
    difference, whose relative error is about ε/√|δ| (ε over the eigenvalue gap): below
    1e-14 outside |δ| < 1e-4, where a 4-term series in δ takes over.
    """
    if delta >= _PHI_SERIES_DELTA:
        root = math.sqrt(delta)
        fp, fm = _phi_real(a + root), _phi_real(a - root)
        return 0.5 * (fp + fm), (fp - fm) / (2.0 * root)
    if delta <= -_PHI_SERIES_DELTA:
        # φ(a ± iω) are conjugates: c0 = Re φ(a + iω), c1 = Im φ(a + iω)/ω.
        w = math.sqrt(-delta)
        cw, sw, sh = math.cos(w), math.sin(w), math.sin(0.5 * w)
        re = math.expm1(a) * cw - 2.0 * sh * sh  # Re(e^{a+iω} − 1), without cancellation
        im = math.exp(a) * sw
        den = a * a - delta  # |a + iω|²
        return (re * a + im * w) / den, (im * a - re * w) / (den * w)
    # cosh(u√δ) and sinh(u√δ)/√δ expanded in δ, integrated against e^{au}: the next
    # terms are below δ⁴/8! < 3e-21 relative.
    g = _g_moments8(a)
    c0 = g[0] + delta * (g[2] * 0.5 + delta * (g[4] * _INV_FACT[4] + delta * g[6] * _INV_FACT[6]))
    c1 = g[1] + delta * (
        g[3] * _INV_FACT[3] + delta * (g[5] * _INV_FACT[5] + delta * g[7] * _INV_FACT[7])
    )
    return c0, c1


def _g_moments8(a: float) -> list[float]:
    """g_0(a) … g_7(a), g_n(a) = ∫₀¹ uⁿ e^{au} du: :func:`_g_moments` for the series of
    :func:`_phi_coeffs`, with the top moment's series in Horner form, unrolled."""
    x = abs(a)
    if not x < 1.0:
        return _g_moments(a, _PHI_MOMENTS)
    # g_7(a) = Σ_k a^k / (k!·(8 + k)); enough terms that the first one left out is < 1e-18.
    coefs = _G7_HORNER[0 if x < 1e-3 else 1 if x < 0.03 else 2 if x < 0.25 else 3]
    g7 = 0.0
    for coef in coefs:
        g7 = g7 * a + coef
    ea = math.exp(a)
    # The downward recurrence g_{n−1} = (e^a − a·g_n)/n, stable for |a| < 1.
    g6 = (ea - a * g7) / 7.0
    g5 = (ea - a * g6) / 6.0
    g4 = (ea - a * g5) / 5.0
    g3 = (ea - a * g4) / 4.0
    g2 = (ea - a * g3) / 3.0
    g1 = (ea - a * g2) / 2.0
    return [ea - a * g1, g1, g2, g3, g4, g5, g6, g7]


def _phi_real(x: float) -> float:
    """φ(x) = (e^x − 1)/x for real x, with φ(0) = 1 (expm1 keeps it exact near 0)."""
    return 1.0 if x == 0.0 else math.expm1(x) / x


def fit(src: ArrayLike, dst: ArrayLike) -> AffineFit:
    """Least-squares affine map from N ≥ 3 point pairs (eq. 3.10).

    Args:
        src: N×2 source points in pixels (e.g. the reference marker image).
        dst: N×2 destination points in pixels (e.g. the current marker image).

    Returns:
        The 3×3 matrix A with ``A·[src, 1] ≈ [dst, 1]`` and the RMS residual in pixels.

    Raises:
        AffineError: for fewer than 3 pairs, mismatched shapes, non-finite values, or
            source points that are collinear or nearly so.
    """
    p = np.asarray(src, dtype=np.float64)
    q = np.asarray(dst, dtype=np.float64)
    if p.ndim != 2 or p.shape[1:] != (2,) or q.shape != p.shape:
        raise AffineError(
            f"fit needs two N×2 point arrays of the same shape, got {p.shape} and {q.shape}"
        )
    n = p.shape[0]
    if n < 3:
        raise AffineError(f"an affine fit needs at least 3 point pairs, got {n}")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise AffineError("the points for an affine fit contain NaN or infinite values")
    # Plain floats: for the handful of marker points numpy's per-call overhead dominates.
    xs, ys = p[:, 0].tolist(), p[:, 1].tolist()
    us, vs = q[:, 0].tolist(), q[:, 1].tolist()
    total = math.fsum(xs) + math.fsum(ys) + math.fsum(us) + math.fsum(vs)
    if not math.isfinite(total):
        raise AffineError("the points for an affine fit contain NaN or infinite values")
    pmx, pmy, qmx, qmy = sum(xs) / n, sum(ys) / n, sum(us) / n, sum(vs) / n
    sxx = sxy = syy = cxx = cxy = cyx = cyy = 0.0
    for x, y, u, v in zip(xs, ys, us, vs, strict=True):
        x -= pmx
        y -= pmy
        u -= qmx
        v -= qmy
        sxx += x * x
        sxy += x * y
        syy += y * y
        cxx += u * x
        cxy += u * y
        cyx += v * x
        cyy += v * y
    sdet = sxx * syy - sxy * sxy
    # Eigenvalues of the 2×2 scatter matrix: the spread along and across the best line.
    half_tr = 0.5 * (sxx + syy)
    root = math.sqrt(max(half_tr * half_tr - sdet, 0.0))
    lam_max, lam_min = half_tr + root, max(half_tr - root, 0.0)
    if lam_max <= 0.0 or lam_min < (_COLLINEAR_RATIO**2) * lam_max:
        raise AffineError(
            "the source points are collinear or nearly so: an affine map is not determined"
        )
    # M = (Qcᵀ Pc)(Pcᵀ Pc)⁻¹, written out for the 2×2 case.
    inv = 1.0 / sdet
    m00 = (cxx * syy - cxy * sxy) * inv
    m01 = (cxy * sxx - cxx * sxy) * inv
    m10 = (cyx * syy - cyy * sxy) * inv
    m11 = (cyy * sxx - cyx * sxy) * inv
    tx = qmx - m00 * pmx - m01 * pmy
    ty = qmy - m10 * pmx - m11 * pmy
    sq = 0.0
    for x, y, u, v in zip(xs, ys, us, vs, strict=True):
        du = m00 * x + m01 * y + tx - u
        dv = m10 * x + m11 * y + ty - v
        sq += du * du + dv * dv
    rms = math.sqrt(sq / n)
    mat = np.array([[m00, m01, tx], [m10, m11, ty], [0.0, 0.0, 1.0]], dtype=np.float64)
    return AffineFit(matrix=mat, rms_px=rms)


def compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """The thesis's ⊕ (eq. 3.9) on group elements: the matrix product ``a·b``.

    With algebra vectors, ``A ⊕ B`` is ``compose(exp(A), exp(B))``.
    """
    return _as_affine(a) @ _as_affine(b)


def inverse(a: ArrayLike) -> FloatArray:
    """Inverse of a 3×3 affine matrix, in closed form.

    Raises:
        AffineError: if ``a`` is not affine or is singular.
    """
    m = _as_affine(a)
    a00, a01, a10, a11 = m[0, 0], m[0, 1], m[1, 0], m[1, 1]
    det = a00 * a11 - a01 * a10
    if abs(det) <= 1e-12 * max(np.abs(m[:2, :2]).max(), 1e-300) ** 2:
        raise AffineError("the affine matrix is singular and has no inverse")
    i00, i01, i10, i11 = a11 / det, -a01 / det, -a10 / det, a00 / det
    tx, ty = m[0, 2], m[1, 2]
    return np.array(
        [
            [i00, i01, -(i00 * tx + i01 * ty)],
            [i10, i11, -(i10 * tx + i11 * ty)],
            [0.0, 0.0, 1.0],
        ],
        dtype=np.float64,
    )


def between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """The error on the group: algebra coordinates (6,) of the map that carries a onto b.

    Returns ``log(b · a⁻¹)``, so ``compose(exp(between(a, b)), a) == b``. The correction
    acts in image coordinates (on the left), where the measurements live.
    """
    return log(compose(b, inverse(a)))


def interpolate(a: ArrayLike, b: ArrayLike, s: float) -> FloatArray:
    """The geodesic from a (s = 0) to b (s = 1): ``exp(s · between(a, b)) · a``.

    Raises:
        AffineError: if s is outside [0, 1] or b·a⁻¹ has no principal logarithm.
    """
    if not (0.0 <= s <= 1.0):
        raise AffineError(f"the interpolation parameter must lie in [0, 1], got {s}")
    return compose(exp(s * between(a, b)), a)


# --- k cameras: 6k-vectors camera by camera, and (k, 3, 3) stacks of matrices ----------


def stack_exp(v: ArrayLike) -> FloatArray:
    """A 6k-vector (camera by camera) to a (k, 3, 3) stack of affine matrices."""
    vec = _as_stacked_vec(v)
    return np.stack([exp(vec[i : i + 6]) for i in range(0, vec.size, 6)])


def stack_log(a: ArrayLike) -> FloatArray:
    """A (k, 3, 3) stack of affine matrices to a 6k-vector, camera by camera."""
    mats = _as_stack(a)
    return np.concatenate([log(m) for m in mats])


def stack_fit(src: Sequence[ArrayLike], dst: Sequence[ArrayLike]) -> list[AffineFit]:
    """One :func:`fit` per camera; ``src[i]`` and ``dst[i]`` are camera i's N×2 points."""
    if len(src) != len(dst):
        raise AffineError(f"got points for {len(src)} cameras but {len(dst)} targets")
    return [fit(p, q) for p, q in zip(src, dst, strict=True)]


def stack_compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Camera-by-camera :func:`compose` of two (k, 3, 3) stacks."""
    sa, sb = _as_stack(a), _as_stack(b)
    _same_k(sa, sb)
    return np.stack([compose(x, y) for x, y in zip(sa, sb, strict=True)])


def stack_inverse(a: ArrayLike) -> FloatArray:
    """Camera-by-camera :func:`inverse` of a (k, 3, 3) stack."""
    return np.stack([inverse(m) for m in _as_stack(a)])


def stack_between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Camera-by-camera :func:`between`, as a 6k-vector."""
    sa, sb = _as_stack(a), _as_stack(b)
    _same_k(sa, sb)
    return np.concatenate([between(x, y) for x, y in zip(sa, sb, strict=True)])


def stack_interpolate(a: ArrayLike, b: ArrayLike, s: float) -> FloatArray:
    """Camera-by-camera :func:`interpolate` of two (k, 3, 3) stacks."""
    sa, sb = _as_stack(a), _as_stack(b)
    _same_k(sa, sb)
    return np.stack([interpolate(x, y, s) for x, y in zip(sa, sb, strict=True)])


# --- input checking -----------------------------------------------------------------------


def _as_vec6(v: ArrayLike) -> tuple[float, float, float, float, float, float]:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (6,):
        raise AffineError(f"an algebra vector of GA(2) has 6 coordinates, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise AffineError("the algebra vector contains NaN or infinite values")
    t1, t2, r, s, h, g = (float(x) for x in arr)
    return t1, t2, r, s, h, g


def _as_affine(a: ArrayLike) -> FloatArray:
    m = np.asarray(a, dtype=np.float64)
    if m.shape != (3, 3):
        raise AffineError(f"an affine matrix must be 3x3, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise AffineError("the affine matrix contains NaN or infinite values")
    if (
        abs(m[2, 0]) > _LAST_ROW_TOL
        or abs(m[2, 1]) > _LAST_ROW_TOL
        or abs(m[2, 2] - 1.0) > _LAST_ROW_TOL
    ):
        raise AffineError(
            "not an affine matrix: its last row must be [0, 0, 1] "
            f"but is {m[2].tolist()} (a projective map?)"
        )
    return m


def _as_stacked_vec(v: ArrayLike) -> FloatArray:
    vec = np.asarray(v, dtype=np.float64)
    if vec.ndim != 1 or vec.size == 0 or vec.size % 6:
        raise AffineError(
            f"a stacked algebra vector has 6 coordinates per camera, got shape {vec.shape}"
        )
    return vec


def _as_stack(a: ArrayLike) -> FloatArray:
    mats = np.asarray(a, dtype=np.float64)
    if mats.ndim != 3 or mats.shape[1:] != (3, 3) or mats.shape[0] == 0:
        raise AffineError(f"expected a (k, 3, 3) stack of affine matrices, got {mats.shape}")
    return mats


def _same_k(a: FloatArray, b: FloatArray) -> None:
    if a.shape[0] != b.shape[0]:
        raise AffineError(f"camera counts differ: {a.shape[0]} and {b.shape[0]}")
