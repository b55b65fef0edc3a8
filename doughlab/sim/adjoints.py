"""Hand-written adjoints of the substep's four kernels (P2G stress, P2G scatter, grid update, G2P), as Warp kernels.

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
- grid update: v = mv/m + dt·g, then each tool's contact, then the walls and the floor's friction → m̄v = v̄/m,
  m̄ = −v̄·mv/m² through the walls' and the contacts' adjoints (:mod:`doughlab.sim.contact`), the tools'
  pose adjoints accumulated over the nodes. A node without mass returns at once: Warp's generated adjoint
  spends ~9 ns on each of them, 97 % of a 32³ grid under the dough task.

The grid's adjoints m̄vᵢ, m̄ᵢ, v̄ᵢ live only within one substep's backward pass, so they have one slot (index 0),
reused by every substep: 0.9 MB on a 32³ grid that stays in cache, instead of S slots. Each slot's x̄, v̄, C̄, F̄,
Ā and the grid's m̄v, m̄ are *assigned* by the first (or only) kernel that writes them, and the grid update's
adjoint clears v̄ᵢ (the G2P adjoint's scatter) after reading it, so of the adjoint buffers only the tools' pose
adjoints (and v̄ᵢ, in case an earlier pass stopped half-way) are zeroed before a segment's backward pass.

The stencil base is piecewise constant in x (zero derivative), as in Warp's own adjoint of ``floor``.
``SimConfig(adjoint="auto")`` uses Warp's generated adjoints instead; the tests compare the two.
"""


import functools

import warp as wp

from doughlab.sim.contact import build_contact
from doughlab.sim.kernels import SIGMA_MIN, build_kernels
from doughlab.sim.svd import build_rows_of, build_svd3_adjoint_rotated


@functools.cache
def build_adjoint_kernels(dtype_name: str, n_tools: int, svd: str = "warp"):
    """The hand-written adjoints (``stress``, ``p2g``, ``grid``, ``g2p``) of :func:`build_kernels`' four kernels."""
    k = build_kernels(dtype_name, n_tools, svd)
    dtype, vec3, mat33, quat = k.dtype, k.vec3, k.mat33, k.quat
    GridParams, MaterialParams = k.GridParams, k.MaterialParams
    BoundaryParams, ToolParams = k.BoundaryParams, k.ToolParams
    node_index, tool_contacts = k.node_index, k.tool_contacts
    tool_contact_adjoint = build_contact(dtype_name).tool_contact_adjoint
    K = n_tools
    node_weights, stencil_base, affine_in_offset = k.node_weights, k.stencil_base, k.affine_in_offset
    svd3_adjoint_rotated = build_svd3_adjoint_rotated(dtype_name)
    rows_of = build_rows_of(dtype_name)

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
        sig_rows = rows_of(sig)
        X = wp.cw_mul(M + wp.transpose(M), rows_of(d)) + wp.cw_mul(G, sig_rows)
        Y = wp.cw_mul(wp.transpose(G), sig_rows)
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
        adj_C[s, p] = mat.p_mass * adj_A + dt * adj_F_tr * wp.transpose(F[s, p])  # the first (only) writers
        adj_F[s, p] = wp.transpose(I + dt * C[s, p]) * adj_F_tr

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
        # G = Σ wᵢ m̄vᵢ, Ā = Σ wᵢ m̄vᵢ dᵢᵀ = dx ([Σ wᵢm̄vᵢaᵢ, Σ wᵢm̄vᵢcᵢ, Σ wᵢm̄vᵢeᵢ] − G fxᵀ) and
        # x̄ ∝ Σ ∇wᵢ (m̄vᵢ·(m vₚ + Aₚ dᵢ) + m̄ᵢ m): wᵢ = wx_a wy_c wz_e is separable, so every sum is taken one axis
        # at a time (innermost e, then c, then a) and the per-node work is two FMAs per sum
        G = vec3()
        col_a = vec3()
        col_c = vec3()
        col_e = vec3()
        adj_fx = vec3()
        for a in range(3):
            ua = u0 + dtype(a) * ax
            g_a = vec3()  # Σ_c wy Σ_e wz m̄v, and with the offsets c and e
            gc_a = vec3()
            ge_a = vec3()
            px_a = dtype(0.0)  # Σ_c wy Σ_e wz ·along, Σ_c sy Σ_e wz ·along, Σ_c wy Σ_e sz ·along
            py_a = dtype(0.0)
            pz_a = dtype(0.0)
            for c in range(3):
                uac = ua + dtype(c) * ay
                g_ac = vec3()
                ge_ac = vec3()
                w_ac = dtype(0.0)
                s_ac = dtype(0.0)
                for e in range(3):
                    idx = first + ((base[0] + a) * ny + (base[1] + c)) * nz + (base[2] + e)
                    g_mv = adj_grid_mv[0, idx]
                    h = wz[e] * g_mv
                    g_ac = g_ac + h
                    ge_ac = ge_ac + dtype(e) * h
                    along = wp.dot(g_mv, uac + dtype(e) * az) + adj_grid_m[0, idx] * mat.p_mass
                    w_ac = w_ac + wz[e] * along
                    s_ac = s_ac + sz[e] * along
                g_a = g_a + wy[c] * g_ac
                gc_a = gc_a + (dtype(c) * wy[c]) * g_ac
                ge_a = ge_a + wy[c] * ge_ac
                px_a = px_a + wy[c] * w_ac
                py_a = py_a + sy[c] * w_ac
                pz_a = pz_a + wy[c] * s_ac
            G = G + wx[a] * g_a
            col_a = col_a + (dtype(a) * wx[a]) * g_a
            col_c = col_c + wx[a] * gc_a
            col_e = col_e + wx[a] * ge_a
            adj_fx = adj_fx + vec3(sx[a] * px_a, wx[a] * py_a, wx[a] * pz_a)
        adj_v[s, p] = mat.p_mass * G  # the first (only) writers of v̄ and Ā of this slot
        adj_affine[s, p] = dx * (wp.matrix_from_cols(col_a, col_c, col_e) - wp.outer(G, fx))
        # the −wᵢ dx Aₚᵀ m̄vᵢ terms sum to −dx Aₚᵀ G: once, outside the stencil loop
        adj_x[s, p] = adj_x[s, p] + (adj_fx - wp.transpose(A_dx) * G) * (dtype(1.0) / dx)

    @wp.func
    def boundary_conditions_adjoint(vel: vec3, i: int, j: int, k: int, grid: GridParams, bc: BoundaryParams,
                                    adj_out: vec3):
        # v̄ of kernels.boundary_conditions at vel given v̄′: the walls zero a component's adjoint where they zeroed
        # the component; the floor's friction scales (vx, vz) by s = max(0, |vt| + μ vy)/|vt|
        floor = j < bc.bound and vel[1] < dtype(0.0)
        vt2 = vel[0] * vel[0] + vel[2] * vel[2]
        sliding = floor and vt2 > dtype(1e-60)
        vt_norm = dtype(1.0)
        push = dtype(0.0)
        scale = dtype(0.0)
        v1 = vel
        if floor:
            v1 = vec3()
        if sliding:
            vt_norm = wp.sqrt(vt2)
            push = vt_norm + bc.floor_friction * vel[1]
            scale = wp.max(dtype(0.0), push) / vt_norm
            v1 = vec3(vel[0] * scale, dtype(0.0), vel[2] * scale)
        top = j > grid.ny - bc.bound and v1[1] > dtype(0.0)
        wall_x = (i < bc.bound and v1[0] < dtype(0.0)) or (i > grid.nx - bc.bound and v1[0] > dtype(0.0))
        v2 = v1
        if wall_x:
            v2 = vec3(dtype(0.0), v1[1], v1[2])
        wall_z = (k < bc.bound and v2[2] < dtype(0.0)) or (k > grid.nz - bc.bound and v2[2] > dtype(0.0))
        a = adj_out
        if wall_z:
            a = vec3(a[0], a[1], dtype(0.0))
        if wall_x:
            a = vec3(dtype(0.0), a[1], a[2])
        if top:
            a = vec3(a[0], dtype(0.0), a[2])
        if floor:
            adj = vec3()
            if sliding:
                adj_scale = a[0] * vel[0] + a[2] * vel[2]
                adj_vt_norm = -adj_scale * scale / vt_norm
                adj_vy = dtype(0.0)
                if push >= dtype(0.0):  # the max passed push through (Warp routes a tie to it too)
                    adj_vt_norm = adj_vt_norm + adj_scale / vt_norm
                    adj_vy = bc.floor_friction * adj_scale / vt_norm
                adj_vt2 = adj_vt_norm * dtype(0.5) / vt_norm
                adj = vec3(a[0] * scale + dtype(2.0) * vel[0] * adj_vt2, adj_vy,
                           a[2] * scale + dtype(2.0) * vel[2] * adj_vt2)
            a = adj
        return a

    @wp.kernel(module="unique")
    def grid_update_adjoint(s: int, grid: GridParams, bc: BoundaryParams, tools: ToolParams,
                            grid_mv: wp.array2d(dtype=vec3), grid_m: wp.array2d(dtype=dtype),
                            tool_pos: wp.array2d(dtype=vec3), tool_quat: wp.array2d(dtype=quat),
                            adj_grid_v: wp.array2d(dtype=vec3), adj_grid_mv: wp.array2d(dtype=vec3),
                            adj_grid_m: wp.array2d(dtype=dtype), adj_tool_pos: wp.array2d(dtype=vec3),
                            adj_tool_quat: wp.array2d(dtype=quat)):
        # v = mv/m + dt·g → each tool's contact → the walls, in reverse; an empty node's velocity is the constant 0
        cell = wp.tid()
        m = grid_m[s, cell]
        adj_mv = vec3()
        adj_m = dtype(0.0)
        if m > bc.min_mass:
            b, i, j, k = node_index(cell, grid)
            mv = grid_mv[s, cell]
            v0 = mv / m + grid.dt * bc.gravity
            xpos = grid.origin + vec3(dtype(i), dtype(j), dtype(k)) * grid.dx
            v = tool_contacts(wp.static(K), v0, xpos, s, b, tools, tool_pos, tool_quat, grid.dt)
            adj = boundary_conditions_adjoint(v, i, j, k, grid, bc, adj_grid_v[0, cell])
            for back in range(wp.static(K)):
                t = wp.static(K) - 1 - back
                # the tool's input velocity: the contacts before it, again
                v = tool_contacts(t, v0, xpos, s, b, tools, tool_pos, tool_quat, grid.dt)
                tt = b * wp.static(K) + t
                adj, adj_p0, adj_q0, adj_p1, adj_q1 = tool_contact_adjoint(
                    v, xpos, tool_pos[s, tt], tool_quat[s, tt], tool_pos[s + 1, tt], tool_quat[s + 1, tt],
                    tools.shape[t], tools.size[t], tools.friction[t], tools.softness[t], grid.dt, adj)
                wp.atomic_add(adj_tool_pos, s, tt, adj_p0)
                wp.atomic_add(adj_tool_quat, s, tt, adj_q0)
                wp.atomic_add(adj_tool_pos, s + 1, tt, adj_p1)
                wp.atomic_add(adj_tool_quat, s + 1, tt, adj_q1)
            adj_mv = adj / m
            adj_m = -wp.dot(adj, mv) / (m * m)
        adj_grid_mv[0, cell] = adj_mv  # every node written, so these need no zeroing
        adj_grid_m[0, cell] = adj_m
        adj_grid_v[0, cell] = vec3()  # consumed: clean for the next substep's G2P scatter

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
        # Gv = Σ wᵢ vᵢ and x̄ ∝ Σ ∇wᵢ (vᵢ·qᵢ), one axis at a time as in p2g_adjoint
        Gv = vec3()
        adj_fx = vec3()
        for a in range(3):
            qa = q0 + dtype(a) * cx
            g_a = vec3()
            px_a = dtype(0.0)
            py_a = dtype(0.0)
            pz_a = dtype(0.0)
            for c in range(3):
                qac = qa + dtype(c) * cy
                wac = wx[a] * wy[c]
                g_ac = vec3()
                w_ac = dtype(0.0)
                s_ac = dtype(0.0)
                for e in range(3):
                    idx = first + ((base[0] + a) * ny + (base[1] + c)) * nz + (base[2] + e)
                    gv = grid_v[s, idx]
                    q = qac + dtype(e) * cz
                    wp.atomic_add(adj_grid_v, 0, idx, (wac * wz[e]) * q)
                    g_ac = g_ac + wz[e] * gv
                    along = wp.dot(gv, q)
                    w_ac = w_ac + wz[e] * along
                    s_ac = s_ac + sz[e] * along
                g_a = g_a + wy[c] * g_ac
                px_a = px_a + wy[c] * w_ac
                py_a = py_a + sy[c] * w_ac
                pz_a = pz_a + wy[c] * s_ac
            Gv = Gv + wx[a] * g_a
            adj_fx = adj_fx + vec3(sx[a] * px_a, wx[a] * py_a, wx[a] * pz_a)
        # the −(4/dx) wᵢ C̄′ᵀ vᵢ terms sum to −kCᵀ Gv: once, outside the stencil loop
        adj_x[s, p] = adj_x_new + (adj_fx - wp.transpose(kC) * Gv) * inv_dx  # the first writer of x̄ at this slot

    class AdjointKernels:
        pass

    ns = AdjointKernels()
    ns.stress, ns.p2g, ns.grid, ns.g2p = stress_adjoint, p2g_adjoint, grid_update_adjoint, g2p_adjoint
    return ns
