"""Hand-written adjoints of the P2G stress, P2G scatter and G2P gather kernels, as Warp kernels.

Warp differentiates a kernel by replaying its forward body and then the reverse of every statement
(27 stencil nodes unrolled, and for the stress two more SVDs: the replay's and the one inside the SVD's
custom adjoint): ~3× the forward pass over a substep. Written out here instead:

- stress: τ = U·diag(d)·Uᵀ with d = 2μ(σ′−1)σ′ + λJ(J−1) (V cancels in (F−R)Fᵀ), A = k·τ + m·C; the adjoint
  runs through the return mapping's σ → σ′ (clamp, log, deviatoric projection) and the analytic SVD
  derivative at the decomposition the forward pass stored — no decomposition in the backward pass — taken in
  the SVD's frame (Uᵀ·Ū, Vᵀ·V̄ straight from UᵀτU and UᵀF̄V).
- P2G scatter: mvᵢ += wᵢ (m vₚ + Aₚ dᵢ), mᵢ += wᵢ m, dᵢ = (i − fx)·dx → a gather: v̄ₚ += m Σ wᵢ m̄vᵢ,
  Āₚ += Σ wᵢ m̄vᵢ dᵢᵀ, x̄ₚ += (1/dx) Σ [∇wᵢ (m̄vᵢ·(m vₚ + Aₚ dᵢ) + m̄ᵢ m) − wᵢ dx Aₚᵀ m̄vᵢ]; the last term is
  summed once as −dx Aₚᵀ Σ wᵢ m̄vᵢ, m vₚ + Aₚ dᵢ is built up over the loop levels (Aₚ dᵢ is affine in i), and
  Āₚ comes from per-level partial sums of wᵢ m̄vᵢ times the node offset, minus (Σ wᵢ m̄vᵢ) fxᵀ.
- G2P gather: v′ = Σ wᵢ vᵢ, C′ = (4/dx) Σ wᵢ vᵢ eᵢᵀ, x′ = x + dt v′, eᵢ = i − fx (cells) → a scatter: with
  v̄ = v̄′ + dt x̄′, v̄ᵢ += wᵢ v̄ + (4/dx) wᵢ C̄′ eᵢ and
  x̄ += x̄′ + (1/dx) Σ [∇wᵢ (vᵢ·v̄ + (4/dx) vᵢ·C̄′eᵢ) − (4/dx) wᵢ C̄′ᵀ vᵢ]; likewise the last term is summed once
  and v̄ + (4/dx) C̄′eᵢ built up over the loop levels. Both halve the stencil loop's arithmetic.

The stencil base is piecewise constant in x (zero derivative), as in Warp's own adjoint of ``floor``.
``SimConfig(adjoint="auto")`` uses Warp's generated adjoints instead; the tests compare the two.
"""


import functools

import warp as wp

from doughlab.sim.kernels import SIGMA_MIN, build_kernels
from doughlab.sim.svd import build_svd3_adjoint_rotated


@functools.cache
def build_adjoint_kernels(dtype_name: str, n_tools: int, svd: str = "warp"):
    """The hand-written adjoints ``p2g_adjoint`` and ``g2p_adjoint`` of :func:`build_kernels`' kernels."""
    k = build_kernels(dtype_name, n_tools, svd)
    dtype, vec3, mat33 = k.dtype, k.vec3, k.mat33
    GridParams, MaterialParams = k.GridParams, k.MaterialParams
    node_weights, stencil_base, affine_in_offset = k.node_weights, k.stencil_base, k.affine_in_offset
    svd3_adjoint_rotated = build_svd3_adjoint_rotated(dtype_name)

    @wp.func
    def node_slopes(f: dtype):
        # d/df of node_weights(f)
        return vec3(f - dtype(1.5), dtype(2.0) * (dtype(1.0) - f), f - dtype(0.5))

    @wp.kernel(module="unique")
    def stress_adjoint(s: int, grid: GridParams, mat: MaterialParams, C: wp.array2d(dtype=mat33),
                       F: wp.array2d(dtype=mat33), svd_U: wp.array2d(dtype=mat33), svd_sigma: wp.array2d(dtype=vec3),
                       svd_V: wp.array2d(dtype=mat33), adj_F: wp.array2d(dtype=mat33),
                       adj_affine: wp.array2d(dtype=mat33), adj_C: wp.array2d(dtype=mat33)):
        p = wp.tid()
        dt = grid.dt
        mu, lam = mat.mu, mat.lam
        I = wp.identity(n=3, dtype=dtype)
        U = svd_U[s, p]
        V = svd_V[s, p]
        sig_tr = svd_sigma[s, p]
        # the forward return mapping again, from the stored SVD (no decomposition here)
        lo = dtype(SIGMA_MIN)
        sig_c = vec3(wp.max(sig_tr[0], lo), wp.max(sig_tr[1], lo), wp.max(sig_tr[2], lo))
        eps = vec3(wp.log(sig_c[0]), wp.log(sig_c[1]), wp.log(sig_c[2]))
        eps_hat = eps - vec3((eps[0] + eps[1] + eps[2]) / dtype(3.0))
        hat_len = wp.length(eps_hat)
        eps_hat_norm = hat_len + dtype(1e-20)
        ratio = mat.yield_stress / (dtype(2.0) * mu)
        plastic = eps_hat_norm - ratio > dtype(0.0)
        sig = sig_c
        if plastic:
            e_new = eps - ((eps_hat_norm - ratio) / eps_hat_norm) * eps_hat
            sig = vec3(wp.exp(e_new[0]), wp.exp(e_new[1]), wp.exp(e_new[2]))
        J = sig[0] * sig[1] * sig[2]
        # τ = U·diag(d)·Uᵀ with d = 2μ(σ−1)σ + λJ(J−1) (V cancels in (F − R)Fᵀ); A = k·τ + m·C
        d = vec3(dtype(2.0) * mu * (sig[0] - dtype(1.0)) * sig[0], dtype(2.0) * mu * (sig[1] - dtype(1.0)) * sig[1],
                 dtype(2.0) * mu * (sig[2] - dtype(1.0)) * sig[2]) + vec3(lam * J * (J - dtype(1.0)))
        k = -dt * mat.p_vol * dtype(4.0) / (grid.dx * grid.dx)
        adj_A = adj_affine[s, p]
        adj_tau = k * adj_A
        adj_Fn = adj_F[s + 1, p]
        UT = wp.transpose(U)
        M = UT * adj_tau * U
        G = UT * adj_Fn * V
        # Ū = (τ̄ + τ̄ᵀ)·U·diag(d) + F̄′·V·diag(σ′), V̄ = F̄′ᵀ·U·diag(σ′), taken straight to the SVD's frame:
        # X = Uᵀ·Ū = (M + Mᵀ)·diag(d) + G·diag(σ′), Y = Vᵀ·V̄ = Gᵀ·diag(σ′) — no rotation of Ū, V̄ needed
        X = (M + wp.transpose(M)) * wp.diag(d) + G * wp.diag(sig)
        Y = wp.transpose(G) * wp.diag(sig)
        trace_d = M[0, 0] + M[1, 1] + M[2, 2]
        adj_sig = vec3()
        for i in range(3):
            adj_sig[i] = (G[i, i] + M[i, i] * dtype(2.0) * mu * (dtype(2.0) * sig[i] - dtype(1.0))
                          + lam * (dtype(2.0) * J - dtype(1.0)) * (J / sig[i]) * trace_d)
        adj_sig_c = adj_sig
        if plastic:
            # ε′ = mean(ε)·1 + r·ε̂/|ε̂|: its transpose Jacobian on ē = σ̄′ ⊙ σ′, then d log σ
            adj_e = wp.cw_mul(adj_sig, sig)
            q = (ratio / eps_hat_norm) * (adj_e - eps_hat * (wp.dot(eps_hat, adj_e) / (hat_len * eps_hat_norm)))
            q_hat = q - vec3((q[0] + q[1] + q[2]) / dtype(3.0))
            adj_eps = vec3((adj_e[0] + adj_e[1] + adj_e[2]) / dtype(3.0)) + q_hat
            adj_sig_c = wp.cw_div(adj_eps, sig_c)
        adj_sig_tr = vec3()
        for i in range(3):
            if sig_tr[i] > lo:
                adj_sig_tr[i] = adj_sig_c[i]
        adj_F_tr = svd3_adjoint_rotated(U, sig_tr, V, X, adj_sig_tr, Y)
        adj_C[s, p] = adj_C[s, p] + mat.p_mass * adj_A + dt * adj_F_tr * wp.transpose(F[s, p])
        adj_F[s, p] = adj_F[s, p] + wp.transpose(I + dt * C[s, p]) * adj_F_tr

    @wp.kernel(module="unique")
    def p2g_adjoint(s: int, grid: GridParams, mat: MaterialParams, x: wp.array2d(dtype=vec3),
                    v: wp.array2d(dtype=vec3), affine: wp.array2d(dtype=mat33), adj_grid_mv: wp.array2d(dtype=vec3),
                    adj_grid_m: wp.array2d(dtype=dtype), adj_x: wp.array2d(dtype=vec3),
                    adj_v: wp.array2d(dtype=vec3), adj_affine: wp.array2d(dtype=mat33)):
        p = wp.tid()
        b = p // grid.n_per_scene
        ny, nz = grid.ny, grid.nz
        dx = grid.dx
        xg = (x[s, p] - grid.origin) * (dtype(1.0) / dx)
        base, inside = stencil_base(xg, grid)
        fx = xg - vec3(dtype(base[0]), dtype(base[1]), dtype(base[2]))
        wx, wy, wz = node_weights(fx[0]), node_weights(fx[1]), node_weights(fx[2])
        sx, sy, sz = node_slopes(fx[0]), node_slopes(fx[1]), node_slopes(fx[2])
        A_dx = dx * affine[s, p]
        # m vₚ + Aₚ dᵢ with dᵢ = (oᵢ − fx)·dx for the node offset oᵢ = (a, c, e), built up per loop level
        u0, ax, ay, az = affine_in_offset(mat.p_mass * v[s, p], A_dx, fx)
        first = b * grid.nx * ny * nz
        # G = Σ wᵢ m̄vᵢ and Ā = Σ wᵢ m̄vᵢ dᵢᵀ = dx ([Σ wᵢm̄vᵢaᵢ, Σ wᵢm̄vᵢcᵢ, Σ wᵢm̄vᵢeᵢ] − G fxᵀ), the columns from
        # partial sums per loop level (as in the forward G2P)
        G = vec3()
        col_a = vec3()
        col_c = vec3()
        col_e = vec3()
        adj_fx = vec3()
        for a in range(3):
            ua = u0 + dtype(a) * ax
            sum_a = vec3()
            for c in range(3):
                uac = ua + dtype(c) * ay
                wac = wx[a] * wy[c]
                sum_ac = vec3()
                for e in range(3):
                    idx = first + ((base[0] + a) * ny + (base[1] + c)) * nz + (base[2] + e)
                    g_mv = adj_grid_mv[s, idx]
                    wg = (wac * wz[e]) * g_mv
                    sum_ac = sum_ac + wg
                    col_e = col_e + dtype(e) * wg
                    along = wp.dot(g_mv, uac + dtype(e) * az) + adj_grid_m[s, idx] * mat.p_mass
                    slope = vec3(sx[a] * wy[c] * wz[e], wx[a] * sy[c] * wz[e], wac * sz[e])
                    adj_fx = adj_fx + along * slope
                sum_a = sum_a + sum_ac
                col_c = col_c + dtype(c) * sum_ac
            G = G + sum_a
            col_a = col_a + dtype(a) * sum_a
        adj_v[s, p] = adj_v[s, p] + mat.p_mass * G
        adj_affine[s, p] = adj_affine[s, p] + dx * (wp.matrix_from_cols(col_a, col_c, col_e) - wp.outer(G, fx))
        # the −wᵢ dx Aₚᵀ m̄vᵢ terms sum to −dx Aₚᵀ G: once, outside the stencil loop
        adj_x[s, p] = adj_x[s, p] + (adj_fx - wp.transpose(A_dx) * G) * (dtype(1.0) / dx)

    @wp.kernel(module="unique")
    def g2p_adjoint(s: int, grid: GridParams, x: wp.array2d(dtype=vec3), grid_v: wp.array2d(dtype=vec3),
                    adj_x: wp.array2d(dtype=vec3), adj_v: wp.array2d(dtype=vec3), adj_C: wp.array2d(dtype=mat33),
                    adj_grid_v: wp.array2d(dtype=vec3)):
        p = wp.tid()
        b = p // grid.n_per_scene
        ny, nz = grid.ny, grid.nz
        inv_dx = dtype(1.0) / grid.dx
        xg = (x[s, p] - grid.origin) * inv_dx
        base, inside = stencil_base(xg, grid)
        fx = xg - vec3(dtype(base[0]), dtype(base[1]), dtype(base[2]))
        wx, wy, wz = node_weights(fx[0]), node_weights(fx[1]), node_weights(fx[2])
        sx, sy, sz = node_slopes(fx[0]), node_slopes(fx[1]), node_slopes(fx[2])
        adj_x_new = adj_x[s + 1, p]
        kC = (dtype(4.0) * inv_dx) * adj_C[s + 1, p]
        # qᵢ = v̄ + (4/dx) C̄′ eᵢ with eᵢ = oᵢ − fx, built up per loop level
        q0, cx, cy, cz = affine_in_offset(adj_v[s + 1, p] + grid.dt * adj_x_new, kC, fx)
        first = b * grid.nx * ny * nz
        Gv = vec3()  # Σ wᵢ vᵢ
        adj_fx = vec3()
        for a in range(3):
            qa = q0 + dtype(a) * cx
            for c in range(3):
                qac = qa + dtype(c) * cy
                wac = wx[a] * wy[c]
                for e in range(3):
                    weight = wac * wz[e]
                    idx = first + ((base[0] + a) * ny + (base[1] + c)) * nz + (base[2] + e)
                    gv = grid_v[s, idx]
                    q = qac + dtype(e) * cz
                    wp.atomic_add(adj_grid_v, s, idx, weight * q)
                    Gv = Gv + weight * gv
                    slope = vec3(sx[a] * wy[c] * wz[e], wx[a] * sy[c] * wz[e], wac * sz[e])
                    adj_fx = adj_fx + wp.dot(gv, q) * slope
        # the −(4/dx) wᵢ C̄′ᵀ vᵢ terms sum to −kCᵀ Gv: once, outside the stencil loop
        adj_x[s, p] = adj_x[s, p] + adj_x_new + (adj_fx - wp.transpose(kC) * Gv) * inv_dx

    class AdjointKernels:
        pass

    ns = AdjointKernels()
    ns.stress, ns.p2g, ns.g2p = stress_adjoint, p2g_adjoint, g2p_adjoint
    return ns
