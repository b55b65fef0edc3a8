"""The MLS-MPM substep as three Warp kernels: particle-to-grid, grid update, grid-to-particle.

Notation follows mpm88 / PlasticineLab: x, v particle position and velocity; C the APIC affine
velocity matrix; F the deformation gradient; quadratic B-spline weights over the 3×3×3 stencil; grid
arrays are flat over (scene b, i, j, k) with index ((b·nx + i)·ny + j)·nz + k. Each per-substep
array is 2-D, (substep slot, item), so no kernel overwrites what an earlier recorded kernel read and
Warp's tape can replay the adjoints of a whole segment.

Kernels are built per (dtype, tools per scene) by :func:`build_kernels` and cached.
"""

import functools

import warp as wp


@functools.cache
def build_kernels(dtype_name: str, n_tools: int):
    """Return a namespace of the substep kernels for ``float32``/``float64`` and ``n_tools`` tools."""
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec3 = wp.types.vector(3, dtype)
    mat33 = wp.types.matrix((3, 3), dtype)
    quat = wp.types.quaternion(dtype)
    K = n_tools

    @wp.func
    def node_weights(f: dtype):
        # quadratic B-spline weights of the 3 stencil nodes along one axis; f = particle − first node (cells)
        t0 = dtype(1.5) - f
        t1 = f - dtype(1.0)
        t2 = f - dtype(0.5)
        return vec3(dtype(0.5) * t0 * t0, dtype(0.75) - t1 * t1, dtype(0.5) * t2 * t2)

    @wp.func
    def stencil_offset(fx: vec3, a: int, c: int, e: int):
        # node (a, c, e) minus particle, in cells
        return vec3(dtype(a) - fx[0], dtype(c) - fx[1], dtype(e) - fx[2])

    @wp.func
    def sdf_local(shape: int, size: vec3, p: vec3):
        # signed distance of point p (tool frame) to the tool surface
        if shape == 0:  # capsule along x
            q = vec3(p[0] - wp.clamp(p[0], -size[1], size[1]), p[1], p[2])
            return wp.length(q) - size[0]
        if shape == 1:  # cylinder along x, flat caps
            r = wp.sqrt(p[1] * p[1] + p[2] * p[2]) - size[0]
            h = wp.abs(p[0]) - size[1]
            ro = wp.max(r, dtype(0.0))
            ho = wp.max(h, dtype(0.0))
            outside = wp.sqrt(ro * ro + ho * ho)
            return outside + wp.min(wp.max(r, h), dtype(0.0))
        if shape == 2:  # box, half extents
            q = vec3(wp.abs(p[0]) - size[0], wp.abs(p[1]) - size[1], wp.abs(p[2]) - size[2])
            qo = vec3(wp.max(q[0], dtype(0.0)), wp.max(q[1], dtype(0.0)), wp.max(q[2], dtype(0.0)))
            return wp.length(qo) + wp.min(wp.max(q[0], wp.max(q[1], q[2])), dtype(0.0))
        return wp.length(p) - size[0]  # sphere

    @wp.func
    def sdf_normal_local(shape: int, size: vec3, p: vec3):
        # outward unit normal by central differences of the SDF (tool frame)
        h = dtype(1e-4)
        ex = vec3(h, dtype(0.0), dtype(0.0))
        ey = vec3(dtype(0.0), h, dtype(0.0))
        ez = vec3(dtype(0.0), dtype(0.0), h)
        g = vec3(sdf_local(shape, size, p + ex) - sdf_local(shape, size, p - ex),
                 sdf_local(shape, size, p + ey) - sdf_local(shape, size, p - ey),
                 sdf_local(shape, size, p + ez) - sdf_local(shape, size, p - ez))
        return g / (wp.length(g) + dtype(1e-12))

    @wp.kernel(module="unique")
    def p2g(s: int, n_per_scene: int, nx: int, ny: int, nz: int,
            x: wp.array2d(dtype=vec3), v: wp.array2d(dtype=vec3), C: wp.array2d(dtype=mat33),
            F: wp.array2d(dtype=mat33),
            grid_mv: wp.array2d(dtype=vec3), grid_m: wp.array2d(dtype=dtype),
            origin: vec3, dx: dtype, dt: dtype, p_vol: dtype, p_mass: dtype,
            mu: dtype, lam: dtype, yield_stress: dtype, out_of_grid: wp.array(dtype=wp.int32)):
        p = wp.tid()
        b = p // n_per_scene
        inv_dx = dtype(1.0) / dx
        xg = (x[s, p] - origin) * inv_dx
        bi = int(wp.floor(xg[0] - dtype(0.5)))
        bj = int(wp.floor(xg[1] - dtype(0.5)))
        bk = int(wp.floor(xg[2] - dtype(0.5)))
        if bi < 0 or bj < 0 or bk < 0 or bi > nx - 3 or bj > ny - 3 or bk > nz - 3:
            wp.atomic_max(out_of_grid, 0, p + 1)
            bi = wp.clamp(bi, 0, nx - 3)
            bj = wp.clamp(bj, 0, ny - 3)
            bk = wp.clamp(bk, 0, nz - 3)
        fx = xg - vec3(dtype(bi), dtype(bj), dtype(bk))
        wx = node_weights(fx[0])
        wy = node_weights(fx[1])
        wz = node_weights(fx[2])

        # deformation update, then von Mises return mapping in log strain (PlasticineLab)
        I = wp.identity(n=3, dtype=dtype)
        F_tr = (I + dt * C[s, p]) * F[s, p]
        U = mat33()
        sig = vec3()
        V = mat33()
        wp.svd3(F_tr, U, sig, V)
        sig = vec3(wp.max(sig[0], dtype(0.05)), wp.max(sig[1], dtype(0.05)), wp.max(sig[2], dtype(0.05)))
        eps = vec3(wp.log(sig[0]), wp.log(sig[1]), wp.log(sig[2]))
        eps_hat = eps - vec3((eps[0] + eps[1] + eps[2]) / dtype(3.0))
        eps_hat_norm = wp.length(eps_hat) + dtype(1e-20)
        delta_gamma = eps_hat_norm - yield_stress / (dtype(2.0) * mu)
        if delta_gamma > dtype(0.0):
            eps = eps - (delta_gamma / eps_hat_norm) * eps_hat
            sig = vec3(wp.exp(eps[0]), wp.exp(eps[1]), wp.exp(eps[2]))
        F_new = U * wp.diag(sig) * wp.transpose(V)
        F[s + 1, p] = F_new

        # fixed-corotated Kirchhoff stress 2μ(F−R)Fᵀ + λJ(J−1)I, then the MLS-MPM affine term
        J = sig[0] * sig[1] * sig[2]
        R = U * wp.transpose(V)
        tau = dtype(2.0) * mu * (F_new - R) * wp.transpose(F_new) + lam * J * (J - dtype(1.0)) * I
        stress = (-dt * p_vol * dtype(4.0) * inv_dx * inv_dx) * tau
        affine = stress + p_mass * C[s, p]
        mv = p_mass * v[s, p]
        base = b * nx * ny * nz
        for a in range(3):
            for c in range(3):
                for e in range(3):
                    weight = wx[a] * wy[c] * wz[e]
                    idx = base + ((bi + a) * ny + (bj + c)) * nz + (bk + e)
                    dpos = stencil_offset(fx, a, c, e) * dx
                    wp.atomic_add(grid_mv, s, idx, weight * (mv + affine * dpos))
                    wp.atomic_add(grid_m, s, idx, weight * p_mass)

    @wp.kernel(module="unique")
    def grid_update(s: int, nx: int, ny: int, nz: int, bound: int,
                    grid_mv: wp.array2d(dtype=vec3), grid_m: wp.array2d(dtype=dtype),
                    grid_v: wp.array2d(dtype=vec3),
                    tool_pos: wp.array2d(dtype=vec3), tool_quat: wp.array2d(dtype=quat),
                    tool_shape: wp.array(dtype=wp.int32), tool_size: wp.array(dtype=vec3),
                    tool_friction: wp.array(dtype=dtype), tool_softness: wp.array(dtype=dtype),
                    origin: vec3, dx: dtype, dt: dtype, gravity: vec3, floor_friction: dtype, min_mass: dtype):
        cell = wp.tid()
        n_cells = nx * ny * nz
        b = cell // n_cells
        r = cell - b * n_cells
        i = r // (ny * nz)
        j = (r // nz) % ny
        k = r % nz
        m = grid_m[s, cell]
        vout = vec3()
        if m > min_mass:  # nodes with a vanishing B-spline weight are skipped (their adjoint 1/m² overflows)
            vout = grid_mv[s, cell] / m + dt * gravity
            xpos = origin + vec3(dtype(i), dtype(j), dtype(k)) * dx
            for t in range(wp.static(K)):
                tt = b * wp.static(K) + t
                shape = tool_shape[t]
                q0 = tool_quat[s, tt]
                p0 = tool_pos[s, tt]
                local = wp.quat_rotate_inv(q0, xpos - p0)
                dist = sdf_local(shape, tool_size[t], local)
                softness = tool_softness[t]
                influence = wp.min(wp.exp(-dist * softness), dtype(1.0))
                if (softness > dtype(0.0) and influence > dtype(0.1)) or dist <= dtype(0.0):
                    n = wp.quat_rotate(q0, sdf_normal_local(shape, tool_size[t], local))
                    # velocity of the rigid tool at this node over the substep
                    tool_v = (wp.quat_rotate(tool_quat[s + 1, tt], local) + tool_pos[s + 1, tt] - xpos) / dt
                    rel = vout - tool_v
                    vn = wp.dot(rel, n)
                    rel_new = rel
                    if vn < dtype(0.0):
                        vt = rel - vn * n
                        vt_norm = wp.length(vt)
                        if vt_norm > dtype(1e-30):
                            rel_new = vt * (wp.max(dtype(0.0), vt_norm + tool_friction[t] * vn) / vt_norm)
                        else:
                            rel_new = vt
                    vout = tool_v + rel_new * influence + rel * (dtype(1.0) - influence)
            # walls stop outward motion; the floor (j < bound) has Coulomb friction
            if j < bound and vout[1] < dtype(0.0):
                vt_norm = wp.sqrt(vout[0] * vout[0] + vout[2] * vout[2])
                scale = dtype(0.0)
                if vt_norm > dtype(1e-30):
                    scale = wp.max(dtype(0.0), vt_norm + floor_friction * vout[1]) / vt_norm
                vout = vec3(vout[0] * scale, dtype(0.0), vout[2] * scale)
            if j > ny - bound and vout[1] > dtype(0.0):
                vout = vec3(vout[0], dtype(0.0), vout[2])
            if (i < bound and vout[0] < dtype(0.0)) or (i > nx - bound and vout[0] > dtype(0.0)):
                vout = vec3(dtype(0.0), vout[1], vout[2])
            if (k < bound and vout[2] < dtype(0.0)) or (k > nz - bound and vout[2] > dtype(0.0)):
                vout = vec3(vout[0], vout[1], dtype(0.0))
        grid_v[s, cell] = vout

    @wp.kernel(module="unique")
    def g2p(s: int, n_per_scene: int, nx: int, ny: int, nz: int,
            x: wp.array2d(dtype=vec3), v: wp.array2d(dtype=vec3), C: wp.array2d(dtype=mat33),
            grid_v: wp.array2d(dtype=vec3), origin: vec3, dx: dtype, dt: dtype):
        p = wp.tid()
        b = p // n_per_scene
        inv_dx = dtype(1.0) / dx
        xg = (x[s, p] - origin) * inv_dx
        bi = wp.clamp(int(wp.floor(xg[0] - dtype(0.5))), 0, nx - 3)
        bj = wp.clamp(int(wp.floor(xg[1] - dtype(0.5))), 0, ny - 3)
        bk = wp.clamp(int(wp.floor(xg[2] - dtype(0.5))), 0, nz - 3)
        fx = xg - vec3(dtype(bi), dtype(bj), dtype(bk))
        wx = node_weights(fx[0])
        wy = node_weights(fx[1])
        wz = node_weights(fx[2])
        new_v = vec3()
        new_C = mat33()
        base = b * nx * ny * nz
        for a in range(3):
            for c in range(3):
                for e in range(3):
                    weight = wx[a] * wy[c] * wz[e]
                    gv = grid_v[s, base + ((bi + a) * ny + (bj + c)) * nz + (bk + e)]
                    dpos = stencil_offset(fx, a, c, e)
                    new_v = new_v + weight * gv
                    new_C = new_C + (dtype(4.0) * inv_dx * weight) * wp.outer(gv, dpos)
        v[s + 1, p] = new_v
        C[s + 1, p] = new_C
        x[s + 1, p] = x[s, p] + dt * new_v

    class Kernels:
        pass

    ns = Kernels()
    ns.p2g, ns.grid_update, ns.g2p = p2g, grid_update, g2p
    ns.vec3, ns.mat33, ns.quat, ns.dtype = vec3, mat33, quat, dtype
    return ns
