"""The MLS-MPM substep as four Warp kernels: particle stress, particle-to-grid, grid update, grid-to-particle.

Notation follows mpm88 / PlasticineLab: x, v particle position and velocity; C the APIC affine
velocity matrix; F the deformation gradient; quadratic B-spline weights over the 3×3×3 stencil; grid
arrays are flat over (scene b, i, j, k) with index ((b·nx + i)·ny + j)·nz + k. Each per-substep
array is 2-D, (substep slot, item), so no kernel overwrites what an earlier recorded kernel read and
the adjoints of a whole segment can be replayed. Scalar parameters travel in ``@wp.struct``s
(:class:`GridParams`, :class:`MaterialParams`, :class:`BoundaryParams`, :class:`ToolParams`), so no two
of them can be swapped by position.

Kernels are built per (dtype, tools per scene, SVD method) by :func:`build_kernels` and cached; the tools'
SDFs and contact are :mod:`doughlab.sim.contact`'s, the adjoints :mod:`doughlab.sim.adjoints`'.
"""

import functools

import warp as wp

from doughlab.sim.contact import build_contact
from doughlab.sim.svd import build_svd3, build_svd3_warm

SIGMA_MIN = 0.05
"""Lower clamp of the singular values in the return mapping (PlasticineLab's), shared with its adjoint."""


@functools.cache
def build_kernels(dtype_name: str, n_tools: int, svd: str = "warp"):
    """Return a namespace of the substep kernels and their parameter structs.

    dtype_name: ``float32``/``float64``; n_tools: tools per scene; svd: ``warp``/``jacobi``/``jacobi-warm`` (see
    :mod:`doughlab.sim.svd`).
    """
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec3 = wp.types.vector(3, dtype)
    mat33 = wp.types.matrix((3, 3), dtype)
    quat = wp.types.quaternion(dtype)
    K = n_tools
    svd3 = build_svd3(dtype_name, svd)
    warm = svd == "jacobi-warm"
    svd3_warm = build_svd3_warm(dtype_name)
    tool_contact = build_contact(dtype_name).tool_contact

    @wp.struct
    class GridParams:
        """Cells nx, ny, nz; particles per scene; lower corner origin, cell size dx, substep dt (s)."""

        nx: int
        ny: int
        nz: int
        n_per_scene: int
        origin: vec3
        dx: dtype
        dt: dtype

    @wp.struct
    class MaterialParams:
        """Particle volume and mass; Lamé μ, λ; von Mises yield stress."""

        p_vol: dtype
        p_mass: dtype
        mu: dtype
        lam: dtype
        yield_stress: dtype

    @wp.struct
    class BoundaryParams:
        """Boundary band (cells), gravity, floor Coulomb friction, lightest node mass that is not empty."""

        bound: int
        gravity: vec3
        floor_friction: dtype
        min_mass: dtype

    @wp.struct
    class ToolParams:
        """Per tool of a scene (K entries): SDF shape id and size, Coulomb friction, soft-contact width."""

        shape: wp.array(dtype=wp.int32)
        size: wp.array(dtype=vec3)
        friction: wp.array(dtype=dtype)
        softness: wp.array(dtype=dtype)

    @wp.func
    def node_weights(f: dtype):
        # quadratic B-spline weights of the 3 stencil nodes along one axis; f = particle − first node (cells)
        t0 = dtype(1.5) - f
        t1 = f - dtype(1.0)
        t2 = f - dtype(0.5)
        return vec3(dtype(0.5) * t0 * t0, dtype(0.75) - t1 * t1, dtype(0.5) * t2 * t2)

    @wp.func
    def affine_in_offset(u: vec3, M: mat33, fx: vec3):
        # u + M·(o − fx) as a function of the node offset o = (a, c, e): its value at o = 0 and M's columns, so
        # a stencil loop builds it up per level (one vector step per node) instead of a 3×3 product per node
        return (u - M * fx, vec3(M[0, 0], M[1, 0], M[2, 0]), vec3(M[0, 1], M[1, 1], M[2, 1]),
                vec3(M[0, 2], M[1, 2], M[2, 2]))

    @wp.func
    def return_mapping(U: mat33, sig_tr: vec3, V: mat33, mu: dtype, yield_stress: dtype):
        # von Mises return mapping in log strain (PlasticineLab) of F_tr = U·diag(σ_tr)·Vᵀ: projected F and σ
        sig = sig_tr
        lo = dtype(SIGMA_MIN)
        sig = vec3(wp.max(sig[0], lo), wp.max(sig[1], lo), wp.max(sig[2], lo))
        eps = vec3(wp.log(sig[0]), wp.log(sig[1]), wp.log(sig[2]))
        eps_hat = eps - vec3((eps[0] + eps[1] + eps[2]) / dtype(3.0))
        eps_hat_norm = wp.length(eps_hat) + dtype(1e-20)
        delta_gamma = eps_hat_norm - yield_stress / (dtype(2.0) * mu)
        if delta_gamma > dtype(0.0):
            eps = eps - (delta_gamma / eps_hat_norm) * eps_hat
            sig = vec3(wp.exp(eps[0]), wp.exp(eps[1]), wp.exp(eps[2]))
        return U * wp.diag(sig) * wp.transpose(V), sig

    @wp.func
    def boundary_conditions(vel: vec3, i: int, j: int, k: int, grid: GridParams, bc: BoundaryParams):
        # walls stop outward motion; the floor (j < bound) has Coulomb friction
        vout = vel
        if j < bc.bound and vout[1] < dtype(0.0):
            vt2 = vout[0] * vout[0] + vout[2] * vout[2]
            scale = dtype(0.0)
            if vt2 > dtype(1e-60):  # √ inside the branch: its adjoint at a node at rest would be 0·∞
                vt_norm = wp.sqrt(vt2)
                scale = wp.max(dtype(0.0), vt_norm + bc.floor_friction * vout[1]) / vt_norm
            vout = vec3(vout[0] * scale, dtype(0.0), vout[2] * scale)
        if j > grid.ny - bc.bound and vout[1] > dtype(0.0):
            vout = vec3(vout[0], dtype(0.0), vout[2])
        if (i < bc.bound and vout[0] < dtype(0.0)) or (i > grid.nx - bc.bound and vout[0] > dtype(0.0)):
            vout = vec3(dtype(0.0), vout[1], vout[2])
        if (k < bc.bound and vout[2] < dtype(0.0)) or (k > grid.nz - bc.bound and vout[2] > dtype(0.0)):
            vout = vec3(vout[0], vout[1], dtype(0.0))
        return vout

    @wp.kernel(module="unique")
    def p2g_stress(s: int, grid: GridParams, mat: MaterialParams, C: wp.array2d(dtype=mat33),
                   F: wp.array2d(dtype=mat33), affine: wp.array2d(dtype=mat33), svd_U: wp.array2d(dtype=mat33),
                   svd_sigma: wp.array2d(dtype=vec3), svd_V: wp.array2d(dtype=mat33)):
        # the particle half of P2G: return mapping F[s+1] and the MLS-MPM affine momentum term; the trial
        # F's SVD is kept for the hand-written adjoint. jacobi-warm starts the SVD from the previous substep's
        # V, except on a segment's first substep (no earlier slot), so a replayed segment decomposes alike
        p = wp.tid()
        dt = grid.dt
        inv_dx = dtype(1.0) / grid.dx
        I = wp.identity(n=3, dtype=dtype)
        F_tr = (I + dt * C[s, p]) * F[s, p]
        U = mat33()
        sig_tr = vec3()
        V = mat33()
        if wp.static(warm):
            if s > 0:
                U, sig_tr, V = svd3_warm(F_tr, svd_V[s - 1, p])
            else:
                U, sig_tr, V = svd3(F_tr)
        else:
            U, sig_tr, V = svd3(F_tr)
        F_new, sig = return_mapping(U, sig_tr, V, mat.mu, mat.yield_stress)
        F[s + 1, p] = F_new
        svd_U[s, p] = U
        svd_sigma[s, p] = sig_tr
        svd_V[s, p] = V
        # fixed-corotated Kirchhoff stress 2μ(F−R)Fᵀ + λJ(J−1)I, then the MLS-MPM affine term
        J = sig[0] * sig[1] * sig[2]
        R = U * wp.transpose(V)
        tau = dtype(2.0) * mat.mu * (F_new - R) * wp.transpose(F_new) + mat.lam * J * (J - dtype(1.0)) * I
        stress = (-dt * mat.p_vol * dtype(4.0) * inv_dx * inv_dx) * tau
        affine[s, p] = stress + mat.p_mass * C[s, p]

    @wp.func
    def stencil_base(xg: vec3, grid: GridParams):
        # first node (i, j, k) of a particle's 3×3×3 stencil, clamped into the grid, and whether it was inside
        bi = int(wp.floor(xg[0] - dtype(0.5)))
        bj = int(wp.floor(xg[1] - dtype(0.5)))
        bk = int(wp.floor(xg[2] - dtype(0.5)))
        inside = not (bi < 0 or bj < 0 or bk < 0 or bi > grid.nx - 3 or bj > grid.ny - 3 or bk > grid.nz - 3)
        return (wp.vec3i(wp.clamp(bi, 0, grid.nx - 3), wp.clamp(bj, 0, grid.ny - 3), wp.clamp(bk, 0, grid.nz - 3)),
                inside)

    @wp.kernel(module="unique")
    def p2g(s: int, grid: GridParams, mat: MaterialParams, x: wp.array2d(dtype=vec3), v: wp.array2d(dtype=vec3),
            affine: wp.array2d(dtype=mat33), grid_mv: wp.array2d(dtype=vec3), grid_m: wp.array2d(dtype=dtype),
            out_of_grid: wp.array(dtype=wp.int32)):
        # the scatter half of P2G: momentum m·v + affine·(x_i − x_p) and mass onto the stencil's nodes
        p = wp.tid()
        b = p // grid.n_per_scene
        nx, ny, nz = grid.nx, grid.ny, grid.nz
        dx = grid.dx
        xg = (x[s, p] - grid.origin) * (dtype(1.0) / dx)
        base, inside = stencil_base(xg, grid)
        if not inside:
            wp.atomic_max(out_of_grid, 0, p + 1)
        fx = xg - vec3(dtype(base[0]), dtype(base[1]), dtype(base[2]))
        wx = node_weights(fx[0])
        wy = node_weights(fx[1])
        wz = node_weights(fx[2])
        # m·v + A·(x_i − x_p), x_i − x_p = (o − fx)·dx for the node offset o
        u0, ax, ay, az = affine_in_offset(mat.p_mass * v[s, p], dx * affine[s, p], fx)
        first = b * nx * ny * nz
        for a in range(3):
            ua = u0 + dtype(a) * ax
            for c in range(3):
                uac = ua + dtype(c) * ay
                wac = wx[a] * wy[c]
                for e in range(3):
                    weight = wac * wz[e]
                    idx = first + ((base[0] + a) * ny + (base[1] + c)) * nz + (base[2] + e)
                    wp.atomic_add(grid_mv, s, idx, weight * (uac + dtype(e) * az))
                    wp.atomic_add(grid_m, s, idx, weight * mat.p_mass)

    @wp.func
    def node_index(cell: int, grid: GridParams):
        # scene b and node (i, j, k) of a flat grid index
        ny, nz = grid.ny, grid.nz
        n_cells = grid.nx * ny * nz
        b = cell // n_cells
        r = cell - b * n_cells
        return b, r // (ny * nz), (r // nz) % ny, r % nz

    @wp.func
    def tool_contacts(n: int, vel: vec3, xpos: vec3, s: int, b: int, tools: ToolParams,
                      tool_pos: wp.array2d(dtype=vec3), tool_quat: wp.array2d(dtype=quat), dt: dtype):
        # node velocity after the contacts of scene b's first n tools over substep s, in order (the loop is
        # unrolled over all K tools, so Warp's generated adjoint differentiates it)
        v = vel
        for t in range(wp.static(K)):
            if t < n:
                tt = b * wp.static(K) + t
                v = tool_contact(v, xpos, tool_pos[s, tt], tool_quat[s, tt], tool_pos[s + 1, tt],
                                 tool_quat[s + 1, tt], tools.shape[t], tools.size[t], tools.friction[t],
                                 tools.softness[t], dt)
        return v

    @wp.kernel(module="unique")
    def grid_update(s: int, grid: GridParams, bc: BoundaryParams, tools: ToolParams,
                    grid_mv: wp.array2d(dtype=vec3), grid_m: wp.array2d(dtype=dtype), grid_v: wp.array2d(dtype=vec3),
                    tool_pos: wp.array2d(dtype=vec3), tool_quat: wp.array2d(dtype=quat)):
        # node velocity: momentum / mass + gravity, then each tool's contact (doughlab.sim.contact), then the walls
        cell = wp.tid()
        m = grid_m[s, cell]
        vout = vec3()
        if m > bc.min_mass:  # nodes with a vanishing B-spline weight are skipped (their adjoint 1/m² overflows)
            b, i, j, k = node_index(cell, grid)
            vout = grid_mv[s, cell] / m + grid.dt * bc.gravity
            xpos = grid.origin + vec3(dtype(i), dtype(j), dtype(k)) * grid.dx
            vout = tool_contacts(wp.static(K), vout, xpos, s, b, tools, tool_pos, tool_quat, grid.dt)
            vout = boundary_conditions(vout, i, j, k, grid, bc)
        grid_v[s, cell] = vout

    @wp.kernel(module="unique")
    def g2p(s: int, grid: GridParams, x: wp.array2d(dtype=vec3), v: wp.array2d(dtype=vec3),
            C: wp.array2d(dtype=mat33), grid_v: wp.array2d(dtype=vec3)):
        p = wp.tid()
        b = p // grid.n_per_scene
        nx, ny, nz = grid.nx, grid.ny, grid.nz
        inv_dx = dtype(1.0) / grid.dx
        xg = (x[s, p] - grid.origin) * inv_dx
        stencil, inside = stencil_base(xg, grid)
        bi, bj, bk = stencil[0], stencil[1], stencil[2]
        fx = xg - vec3(dtype(bi), dtype(bj), dtype(bk))
        wx = node_weights(fx[0])
        wy = node_weights(fx[1])
        wz = node_weights(fx[2])
        # v′ = Σ wᵢ vᵢ, C′ = (4/dx) Σ wᵢ vᵢ (oᵢ − fx)ᵀ = (4/dx) ([Σ wᵢvᵢaᵢ, Σ wᵢvᵢcᵢ, Σ wᵢvᵢeᵢ] − v′ fxᵀ) for the node
        # offset oᵢ = (a, c, e): the columns from partial sums per loop level, no outer product per node
        new_v = vec3()
        col_a = vec3()
        col_c = vec3()
        col_e = vec3()
        base = b * nx * ny * nz
        for a in range(3):
            sum_a = vec3()
            for c in range(3):
                sum_ac = vec3()
                wac = wx[a] * wy[c]
                for e in range(3):
                    wv = (wac * wz[e]) * grid_v[s, base + ((bi + a) * ny + (bj + c)) * nz + (bk + e)]
                    sum_ac = sum_ac + wv
                    col_e = col_e + dtype(e) * wv
                sum_a = sum_a + sum_ac
                col_c = col_c + dtype(c) * sum_ac
            new_v = new_v + sum_a
            col_a = col_a + dtype(a) * sum_a
        new_C = (dtype(4.0) * inv_dx) * (wp.matrix_from_cols(col_a, col_c, col_e) - wp.outer(new_v, fx))
        v[s + 1, p] = new_v
        C[s + 1, p] = new_C
        x[s + 1, p] = x[s, p] + grid.dt * new_v

    class Kernels:
        pass

    ns = Kernels()
    ns.p2g_stress, ns.p2g, ns.grid_update, ns.g2p = p2g_stress, p2g, grid_update, g2p
    ns.node_weights, ns.stencil_base, ns.affine_in_offset = node_weights, stencil_base, affine_in_offset
    ns.node_index, ns.tool_contacts = node_index, tool_contacts
    ns.GridParams, ns.MaterialParams, ns.BoundaryParams, ns.ToolParams = (GridParams, MaterialParams, BoundaryParams,
                                                                          ToolParams)
    ns.vec3, ns.mat33, ns.quat, ns.dtype = vec3, mat33, quat, dtype
    return ns
