"""The Jacobi 3×3 SVD (cold and warm-started) against numpy and against Warp's builtin, values and adjoints."""

import functools

import numpy as np
import pytest
import warp as wp

from doughlab.sim.svd import build_svd3, build_svd3_warm

wp.config.log_level = wp.LOG_WARNING


def _matrices(n: int, seed: int = 0) -> np.ndarray:
    """Perturbed identities, large stretches, inverted and (nearly) repeated-singular-value matrices."""
    rng = np.random.default_rng(seed)
    A = np.eye(3) + 0.3 * rng.standard_normal((n, 3, 3))
    A[: n // 4] = np.eye(3) + 1.5 * rng.standard_normal((n // 4, 3, 3))
    A[0], A[1], A[2] = np.eye(3), np.diag([1.2, 1.2, 0.7]), np.diag([0.9, 1.3, -0.8])
    A[3] = np.diag([2.0, 1.0, 1.0 + 1e-9])
    return A


def _run(dtype_name: str, method: str, A: np.ndarray):
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    mat33 = wp.types.matrix((3, 3), dtype)
    vec3 = wp.types.vector(3, dtype)
    svd3 = build_svd3(dtype_name, method)

    @wp.kernel(module="unique")
    def decompose(a: wp.array(dtype=mat33), u: wp.array(dtype=mat33), s: wp.array(dtype=vec3),
                  v: wp.array(dtype=mat33)):
        i = wp.tid()
        U, sig, V = svd3(a[i])
        u[i] = U
        s[i] = sig
        v[i] = V

    n = len(A)
    a = wp.array(A, dtype=mat33, device="cpu")
    u, s, v = (wp.zeros(n, dtype=mat33, device="cpu"), wp.zeros(n, dtype=vec3, device="cpu"),
               wp.zeros(n, dtype=mat33, device="cpu"))
    wp.launch(decompose, dim=n, inputs=[a, u, s, v], device="cpu")
    return u.numpy().astype(np.float64), s.numpy().astype(np.float64), v.numpy().astype(np.float64)


def _run_warm(dtype_name: str, A: np.ndarray, V0: np.ndarray):
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    mat33 = wp.types.matrix((3, 3), dtype)
    vec3 = wp.types.vector(3, dtype)
    svd3_warm = build_svd3_warm(dtype_name)

    @wp.kernel(module="unique")
    def decompose(a: wp.array(dtype=mat33), v0: wp.array(dtype=mat33), u: wp.array(dtype=mat33),
                  s: wp.array(dtype=vec3), v: wp.array(dtype=mat33)):
        i = wp.tid()
        U, sig, V = svd3_warm(a[i], v0[i])
        u[i] = U
        s[i] = sig
        v[i] = V

    n = len(A)
    a, v0 = wp.array(A, dtype=mat33, device="cpu"), wp.array(V0, dtype=mat33, device="cpu")
    u, s, v = (wp.zeros(n, dtype=mat33, device="cpu"), wp.zeros(n, dtype=vec3, device="cpu"),
               wp.zeros(n, dtype=mat33, device="cpu"))
    wp.launch(decompose, dim=n, inputs=[a, v0, u, s, v], device="cpu")
    return u.numpy().astype(np.float64), s.numpy().astype(np.float64), v.numpy().astype(np.float64)


def _rotations(n: int, seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 2] *= -1
    return q


def _decomposition(dtype_name: str, start: str, A: np.ndarray):
    if start == "cold":
        return _run(dtype_name, "jacobi", A)
    if start == "near":  # the previous substep's V: that of A·(I + dt·C) for a small random C
        noise = np.eye(3) + 2e-3 * np.random.default_rng(7).standard_normal(A.shape)
        V0 = _run(dtype_name, "jacobi", np.einsum("nij,njk->nik", A, noise).astype(A.dtype))[2]
    else:  # any rotation: the warm start still converges within the cold sweep count
        V0 = _rotations(len(A), seed=11)
    return _run_warm(dtype_name, A, V0.astype(A.dtype))


@pytest.mark.parametrize("start", ["cold", "near", "far"])
@pytest.mark.parametrize("dtype_name,tol", [("float32", 2e-5), ("float64", 1e-12)])
def test_jacobi_svd_reconstructs_and_matches_numpy(dtype_name, tol, start):
    A = _matrices(400)
    U, s, V = _decomposition(dtype_name, start, A.astype(np.float32 if dtype_name == "float32" else np.float64))
    scale = np.abs(A).max(axis=(1, 2))
    rec = np.einsum("nij,nj,nkj->nik", U, s, V)
    assert (np.abs(rec - A).max(axis=(1, 2)) <= tol * 10 * np.maximum(scale, 1)).all()
    eye = np.eye(3)
    assert np.abs(np.einsum("nji,njk->nik", U, U) - eye).max() < tol * 10
    assert np.abs(np.einsum("nji,njk->nik", V, V) - eye).max() < tol * 10
    assert np.allclose(np.linalg.det(U), 1, atol=tol * 10) and np.allclose(np.linalg.det(V), 1, atol=tol * 10)
    ref = np.linalg.svd(A, compute_uv=False)
    assert np.abs(np.abs(s) - ref).max() <= tol * 10 * max(1.0, ref.max())
    assert (s[:, 0] >= s[:, 1] - tol).all() and (s[:, 1] >= np.abs(s[:, 2]) - tol).all()
    assert (np.sign(s[:, 2]) == np.sign(np.linalg.det(A))).all()  # Warp's convention: σ₂ carries det A


def test_jacobi_and_warp_agree_on_the_singular_values():
    A = _matrices(200, seed=3)
    for dtype_name, tol in (("float32", 1e-4), ("float64", 1e-10)):
        _, s_j, _ = _run(dtype_name, "jacobi", A)
        _, s_w, _ = _run(dtype_name, "warp", A)
        assert np.abs(s_j - s_w).max() < tol


@functools.cache
def _loss_kernel(method: str):
    mat33 = wp.types.matrix((3, 3), wp.float64)
    vec3 = wp.types.vector(3, wp.float64)
    svd3 = build_svd3("float64", method)

    @wp.kernel(module="unique")
    def loss(a: wp.array(dtype=mat33), w: wp.array(dtype=mat33), out: wp.array(dtype=wp.float64)):
        i = wp.tid()
        U, s, V = svd3(a[i])
        P = U * wp.diag(vec3(wp.sqrt(s[0]), wp.sqrt(s[1]), wp.sqrt(s[2]))) * wp.transpose(V)
        out[i] = wp.ddot(w[i], P + U * wp.transpose(V))

    return loss, mat33


def _isotropic_loss_grad(method: str, A: np.ndarray, W: np.ndarray):
    """d/dA of Σ W∘(U·diag(√σ)·Vᵀ + U·Vᵀ) by the method's adjoint, and the loss values (float64)."""
    loss, mat33 = _loss_kernel(method)
    n = len(A)
    a = wp.array(A, dtype=mat33, requires_grad=True, device="cpu")
    w = wp.array(W, dtype=mat33, device="cpu")
    out = wp.zeros(n, dtype=wp.float64, requires_grad=True, device="cpu")
    tape = wp.Tape()
    with tape:
        wp.launch(loss, dim=n, inputs=[a, w, out], device="cpu")
    tape.backward(grads={out: wp.ones(n, dtype=wp.float64, device="cpu")})
    return out.numpy(), a.grad.numpy()


def test_jacobi_adjoint_matches_finite_differences():
    rng = np.random.default_rng(5)
    A = np.eye(3) + 0.25 * rng.standard_normal((50, 3, 3))
    A = A[np.linalg.det(A) > 0.2]  # √σ needs σ > 0
    W = rng.standard_normal(A.shape)
    _, grad = _isotropic_loss_grad("jacobi", A, W)
    _, grad_warp = _isotropic_loss_grad("warp", A, W)
    h = 1e-6
    fd = np.zeros_like(A)
    for i in range(3):
        for j in range(3):
            Ap, Am = A.copy(), A.copy()
            Ap[:, i, j] += h
            Am[:, i, j] -= h
            fd[:, i, j] = (_isotropic_loss_grad("jacobi", Ap, W)[0]
                           - _isotropic_loss_grad("jacobi", Am, W)[0]) / (2 * h)
    assert np.abs(grad - fd).max() < 1e-6 * max(1.0, np.abs(fd).max())
    assert np.abs(grad - grad_warp).max() < 1e-9 * max(1.0, np.abs(fd).max())
