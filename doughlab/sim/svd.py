"""3×3 singular value decompositions for the plasticity return mapping, as Warp functions.

All return ``U, sigma, V`` with ``A = U·diag(sigma)·Vᵀ``, U and V rotations (det +1), sigma sorted
descending and ``sigma[2] < 0`` when det A < 0 (Warp's convention):

- ``warp``: Warp's builtin ``wp.svd3`` (McAdams et al. 2011: approximate-Givens Jacobi on AᵀA, 4 sweeps
  in float32 / 8 in float64, then a Givens QR), differentiated by Warp's builtin adjoint.
- ``jacobi``: cyclic Jacobi on AᵀA with exact Givens rotations (no trigonometry; two √ and three
  divisions per rotation, 1/√ written as a division as Warp itself does on CPU) for a fixed number of
  sweeps, sorted, then Gram-Schmidt on the columns of A·V for U. Rotations whose off-diagonal is already
  negligible (≤ 1e-10 / 1e-20 of the diagonal) are
  skipped. Its adjoint is a custom one: the analytic SVD derivative (the same formula, and the same guard
  of near-equal singular values, as Warp's ``adj_svd3``), evaluated on a recomputed decomposition.
- ``jacobi-warm`` (the default): the same Jacobi, warm-started: ``svd3_warm(A, V0)`` diagonalises V0ᵀ·AᵀA·V0
  with V0 the previous substep's V of the same particle (re-orthonormalised), and sweeps only while the
  off-diagonal is not negligible (``WARM_CONVERGED``), at most the cold count — F changes by (I + dt·C) per
  substep, so V0ᵀ·AᵀA·V0 is nearly diagonal and fewer sweeps are needed. The substep kernel uses ``svd3``
  (cold) on the first substep of every segment and ``svd3_warm`` on the others, so a replayed segment
  decomposes exactly as it ran (``doughlab.sim.kernels``); the adjoint is the same analytic one.

Sweep counts, by measurement: 3 in float32 — on the 71,430 trial deformation gradients of the sim bench's
rolling episode, 3, 4 and 5 sweeps reconstruct F equally well (9.3e-7, float32 rounding) and 2 do not
(7.6e-4); FᵀF stays near I because the yield surface caps the elastic strain near 1 %, and 3 sweeps take
~7 % less time than 4. 6 in float64, where 4 already reproduce ``numpy.linalg.svd`` to 1e-15 on
I + 0.3·N(0,1), with margin for the finite-difference gradient tests.

Warm-start tolerance, by measurement (scripted ``quick`` episodes of train-003, train-062 and heldout-00,
float32): at 1e-6 every stored SVD reconstructs its trial F to 3.4e-6 (cold Jacobi 1.1e-6, float32 rounding)
and the particles end within 7e-6 of cold Jacobi's (Warp's builtin SVD: 1.5e-5); at 1e-7 the stress kernel
is barely faster than cold (float32 rounding rarely passes the test), at 1e-5 no faster than at 1e-6 with
10× the error. The sim bench's forward pass is 1.14–1.22× cold Jacobi's, its gradient 1.07–1.12×
(``bench/results/sim_cpu_5k_32_warm_amd.json``).
"""

import functools

import warp as wp

from doughlab.sim.config import SVD_METHODS

JACOBI_SWEEPS = {"float32": 3, "float64": 6}
WARM_CONVERGED = {"float32": 1e-6, "float64": 1e-15}
"""``jacobi-warm`` sweeps (up to ``JACOBI_SWEEPS``) only while Σ|off-diagonal| of V0ᵀ·AᵀA·V0 exceeds this fraction
of Σ|diagonal|."""


@functools.cache
def build_svd3(dtype_name: str, method: str):
    """The ``svd3(A) -> (U, sigma, V)`` Warp function of ``method`` for ``float32``/``float64``
    (``jacobi-warm``'s cold start, the ``jacobi`` one; its warm start is :func:`build_svd3_warm`)."""
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec3 = wp.types.vector(3, dtype)
    mat33 = wp.types.matrix((3, 3), dtype)

    if method == "warp":
        @wp.func
        def svd3_warp(A: mat33):
            U = mat33()
            sigma = vec3()
            V = mat33()
            wp.svd3(A, U, sigma, V)
            return U, sigma, V

        return svd3_warp
    if method not in ("jacobi", "jacobi-warm"):
        raise ValueError(f"svd method must be one of {SVD_METHODS}, got {method!r}")
    return _jacobi_functions(dtype_name)[0]


@functools.cache
def build_svd3_warm(dtype_name: str):
    """``svd3_warm(A, V0) -> (U, sigma, V)``: Jacobi started from the rotation V0, sweeping until converged."""
    return _jacobi_functions(dtype_name)[1]


@functools.cache
def _jacobi_functions(dtype_name: str):
    # the cold and the warm-started cyclic Jacobi SVD, sharing one sweep and one finish
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec3 = wp.types.vector(3, dtype)
    mat33 = wp.types.matrix((3, 3), dtype)
    sweeps = JACOBI_SWEEPS[dtype_name]
    skip = 1e-10 if dtype_name == "float32" else 1e-20  # negligible off-diagonal, relative to the diagonal
    converged = WARM_CONVERGED[dtype_name]

    @wp.func
    def givens(app: dtype, aqq: dtype, apq: dtype):
        # t = tan θ, c = cos θ, s = sin θ of the rotation in the (p, q) plane that zeroes apq
        t = dtype(0.0)
        if wp.abs(apq) > dtype(skip) * (wp.abs(app) + wp.abs(aqq)):
            theta = (aqq - app) / (dtype(2.0) * apq)
            t = wp.sign(theta) / (wp.abs(theta) + wp.sqrt(theta * theta + dtype(1.0)))
        c = dtype(1.0) / wp.sqrt(t * t + dtype(1.0))
        return t, c, t * c

    @wp.func
    def jacobi_rotate(app: dtype, aqq: dtype, apq: dtype, apr: dtype, aqr: dtype, vp: vec3, vq: vec3):
        # the Givens rotation in the (p, q) plane that zeroes apq of the symmetric S (r the third index):
        # the new app, aqq, apr, aqr, and the columns vp, vq of V turned with it
        t, c, s = givens(app, aqq, apq)
        return (app - t * apq, aqq + t * apq, c * apr - s * aqr, s * apr + c * aqr,
                c * vp - s * vq, s * vp + c * vq)

    @wp.func
    def jacobi_sweep(a00: dtype, a11: dtype, a22: dtype, a01: dtype, a02: dtype, a12: dtype,
                     v0: vec3, v1: vec3, v2: vec3):
        # one cyclic sweep over the planes (0,1), (1,2), (0,2) of the symmetric S = [[a00 a01 a02] …]
        a00, a11, a02, a12, v0, v1 = jacobi_rotate(a00, a11, a01, a02, a12, v0, v1)
        a01 = dtype(0.0)
        a11, a22, a01, a02, v1, v2 = jacobi_rotate(a11, a22, a12, a01, a02, v1, v2)
        a12 = dtype(0.0)
        a00, a22, a01, a12, v0, v2 = jacobi_rotate(a00, a22, a02, a01, a12, v0, v2)
        a02 = dtype(0.0)
        return a00, a11, a22, a01, a02, a12, v0, v1, v2

    @wp.func
    def jacobi_finish(A: mat33, a00: dtype, a11: dtype, a22: dtype, v0: vec3, v1: vec3, v2: vec3):
        # eigenvalues descending; each swap negates one column so that V stays a rotation
        if a00 < a11:
            tmp = a00
            a00 = a11
            a11 = tmp
            w = v0
            v0 = -v1
            v1 = w
        if a00 < a22:
            tmp = a00
            a00 = a22
            a22 = tmp
            w = v0
            v0 = -v2
            v2 = w
        if a11 < a22:
            tmp = a11
            a11 = a22
            a22 = tmp
            w = v1
            v1 = -v2
            v2 = w
        # U by Gram-Schmidt on the columns of A·V; u2 = u0 × u1 keeps U a rotation, so sigma[2] carries det A
        b0 = A * v0
        b1 = A * v1
        s0 = wp.length(b0)
        u0 = vec3(dtype(1.0), dtype(0.0), dtype(0.0))
        if s0 > dtype(1e-30):
            u0 = b0 / s0
        q = b1 - wp.dot(u0, b1) * u0
        s1 = wp.length(q)
        u1 = vec3()
        if s1 > dtype(1e-30):
            u1 = q / s1
        else:  # rank < 2: any unit vector orthogonal to u0
            e = vec3(dtype(0.0), dtype(1.0), dtype(0.0))
            if wp.abs(u0[1]) > dtype(0.9):
                e = vec3(dtype(1.0), dtype(0.0), dtype(0.0))
            u1 = wp.normalize(e - wp.dot(u0, e) * u0)
        u2 = wp.cross(u0, u1)
        s2 = wp.dot(u2, A * v2)
        return wp.matrix_from_cols(u0, u1, u2), vec3(s0, s1, s2), wp.matrix_from_cols(v0, v1, v2)

    @wp.func
    def svd3_jacobi(A: mat33):
        S = wp.transpose(A) * A
        a00, a11, a22, a01, a02, a12 = S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]
        v0 = vec3(dtype(1.0), dtype(0.0), dtype(0.0))
        v1 = vec3(dtype(0.0), dtype(1.0), dtype(0.0))
        v2 = vec3(dtype(0.0), dtype(0.0), dtype(1.0))
        for _sweep in range(wp.static(sweeps)):
            a00, a11, a22, a01, a02, a12, v0, v1, v2 = jacobi_sweep(a00, a11, a22, a01, a02, a12, v0, v1, v2)
        return jacobi_finish(A, a00, a11, a22, v0, v1, v2)

    @wp.func
    def svd3_jacobi_warm(A: mat33, V0: mat33):
        # V0's columns re-orthonormalised (Gram-Schmidt; v2 = v0 × v1 keeps det +1), so rounding in the
        # rotations does not accumulate from substep to substep
        v0 = wp.normalize(vec3(V0[0, 0], V0[1, 0], V0[2, 0]))
        c1 = vec3(V0[0, 1], V0[1, 1], V0[2, 1])
        v1 = wp.normalize(c1 - wp.dot(v0, c1) * v0)
        v2 = wp.cross(v0, v1)
        W = wp.matrix_from_cols(v0, v1, v2)
        AW = A * W
        S = wp.transpose(AW) * AW
        a00, a11, a22, a01, a02, a12 = S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]
        for _sweep in range(wp.static(sweeps)):
            if wp.abs(a01) + wp.abs(a02) + wp.abs(a12) > dtype(converged) * (wp.abs(a00) + wp.abs(a11) + wp.abs(a22)):
                a00, a11, a22, a01, a02, a12, v0, v1, v2 = jacobi_sweep(a00, a11, a22, a01, a02, a12, v0, v1, v2)
        return jacobi_finish(A, a00, a11, a22, v0, v1, v2)

    svd3_adjoint = build_svd3_adjoint(dtype_name)

    @wp.func_grad(svd3_jacobi)
    def adj_svd3_jacobi(A: mat33, adj_U: mat33, adj_sigma: vec3, adj_V: mat33):
        U, sigma, V = svd3_jacobi(A)
        wp.adjoint[A] += svd3_adjoint(U, sigma, V, adj_U, adj_sigma, adj_V)

    @wp.func_grad(svd3_jacobi_warm)
    def adj_svd3_jacobi_warm(A: mat33, V0: mat33, adj_U: mat33, adj_sigma: vec3, adj_V: mat33):
        # the decomposition does not depend on where the iteration started: V0 gets no adjoint
        U, sigma, V = svd3_jacobi_warm(A, V0)
        wp.adjoint[A] += svd3_adjoint(U, sigma, V, adj_U, adj_sigma, adj_V)

    return svd3_jacobi, svd3_jacobi_warm


@functools.cache
def build_svd3_adjoint(dtype_name: str):
    """``svd3_adjoint(U, sigma, V, adj_U, adj_sigma, adj_V) -> adj_A``: the analytic derivative of A = U·diag(σ)·Vᵀ
    (Warp's ``adj_svd3`` formula and guard of near-equal singular values) at a given decomposition."""
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec3 = wp.types.vector(3, dtype)
    mat33 = wp.types.matrix((3, 3), dtype)
    svd3_adjoint_rotated = build_svd3_adjoint_rotated(dtype_name)

    @wp.func
    def svd3_adjoint(U: mat33, sigma: vec3, V: mat33, adj_U: mat33, adj_sigma: vec3, adj_V: mat33):
        return svd3_adjoint_rotated(U, sigma, V, wp.transpose(U) * adj_U, adj_sigma, wp.transpose(V) * adj_V)

    return svd3_adjoint


@functools.cache
def build_rows_of(dtype_name: str):
    """``rows_of(d) -> mat33`` whose every row is d: ``wp.cw_mul(M, rows_of(d))`` = M·diag(d) and
    ``wp.cw_mul(M, wp.transpose(rows_of(d)))`` = diag(d)·M in 9 products instead of a full 3×3 product's 27."""
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    mat33 = wp.types.matrix((3, 3), dtype)
    vec3 = wp.types.vector(3, dtype)

    @wp.func
    def rows_of(d: vec3):
        return mat33(d[0], d[1], d[2], d[0], d[1], d[2], d[0], d[1], d[2])

    return rows_of


@functools.cache
def build_svd3_adjoint_rotated(dtype_name: str):
    """``svd3_adjoint_rotated(U, sigma, V, X, adj_sigma, Y) -> adj_A``: :func:`build_svd3_adjoint`'s derivative given
    X = Uᵀ·Ū and Y = Vᵀ·V̄ (a caller that has them in that frame saves the rotations):
    Ā = U·[(F ∘ (X − Xᵀ))·Σ + Σ·(F ∘ (Y − Yᵀ)) + diag(σ̄)]·Vᵀ, Fᵢⱼ = 1/(σⱼ² − σᵢ²) (guarded), Σ = diag(σ)."""
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec3 = wp.types.vector(3, dtype)
    mat33 = wp.types.matrix((3, 3), dtype)
    guard = 1e-6 if dtype_name == "float32" else 1e-12  # Warp's SVD_EPSILON: near-equal singular values
    rows_of = build_rows_of(dtype_name)

    @wp.func
    def svd3_adjoint_rotated(U: mat33, sigma: vec3, V: mat33, X: mat33, adj_sigma: vec3, Y: mat33):
        sx2 = sigma[0] * sigma[0]
        sy2 = sigma[1] * sigma[1]
        sz2 = sigma[2] * sigma[2]
        f01 = dtype(1.0) / wp.min(sy2 - sx2, dtype(-guard))
        f02 = dtype(1.0) / wp.min(sz2 - sx2, dtype(-guard))
        f12 = dtype(1.0) / wp.min(sz2 - sy2, dtype(-guard))
        Fm = mat33(dtype(0.0), f01, f02, -f01, dtype(0.0), f12, -f02, -f12, dtype(0.0))
        s_rows = rows_of(sigma)
        skew_u = wp.cw_mul(Fm, X - wp.transpose(X))
        skew_v = wp.cw_mul(Fm, Y - wp.transpose(Y))
        inner = wp.cw_mul(skew_u, s_rows) + wp.cw_mul(skew_v, wp.transpose(s_rows)) + wp.diag(adj_sigma)
        return U * inner * wp.transpose(V)

    return svd3_adjoint_rotated
