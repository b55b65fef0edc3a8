"""Rigid tools on grid nodes: signed distances, the contact velocity update, and their adjoints (Warp funcs).

Tools are given in their own frame: ``shape`` 0 capsule along x (size = radius, half length), 1 cylinder along x
with flat caps (radius, half length), 2 box (half extents), 3 sphere (radius). Poses are (p, q) with q an xyzw
quaternion; a tool moves from (p0, q0) to (p1, q1) over one substep of dt seconds.

:func:`build_contact` returns ``tool_contact`` (the grid update's per-tool step) and ``tool_contact_adjoint``, its
reverse mode written out: at the same inputs and the adjoint v̄′ of the node velocity it returns v̄, p̄0, q̄0, p̄1,
q̄1. It takes the derivatives Warp's autodiff takes of the forward code — at the kinks of clamp, max, min and abs
the branch the forward took; the normal, a central difference of the SDF, through the SDF's gradient at its six
sample points; the quaternion rotations as the polynomials Warp evaluates — so it equals Warp's generated adjoint
to rounding (the tests compare them) without its per-node cost on the nodes no tool touches.
"""

import functools

import warp as wp

NORMAL_STEP = 1e-4
"""Step (m) of the central differences that give a tool's surface normal."""


@functools.cache
def build_contact(dtype_name: str):
    """Namespace of the tool funcs for ``float32``/``float64``: ``sdf_local``, ``sdf_grad_local``,
    ``sdf_normal_local``, ``tool_contact``, ``tool_contact_adjoint``."""
    dtype = wp.float32 if dtype_name == "float32" else wp.float64
    vec2 = wp.types.vector(2, dtype)
    vec3 = wp.types.vector(3, dtype)
    quat = wp.types.quaternion(dtype)

    @wp.func
    def sdf_local(shape: int, size: vec3, p: vec3):
        # signed distance of point p (tool frame) to the tool surface
        if shape == 0:  # capsule along x
            q = vec3(p[0] - wp.clamp(p[0], -size[1], size[1]), p[1], p[2])
            return wp.length(q) - size[0]
        if shape == 1:  # cylinder along x, flat caps
            r = wp.length(vec2(p[1], p[2])) - size[0]
            h = wp.abs(p[0]) - size[1]
            ro = wp.max(r, dtype(0.0))
            ho = wp.max(h, dtype(0.0))
            return wp.length(vec2(ro, ho)) + wp.min(wp.max(r, h), dtype(0.0))
        if shape == 2:  # box, half extents
            q = vec3(wp.abs(p[0]) - size[0], wp.abs(p[1]) - size[1], wp.abs(p[2]) - size[2])
            qo = vec3(wp.max(q[0], dtype(0.0)), wp.max(q[1], dtype(0.0)), wp.max(q[2], dtype(0.0)))
            return wp.length(qo) + wp.min(wp.max(q[0], wp.max(q[1], q[2])), dtype(0.0))
        return wp.length(p) - size[0]  # sphere

    @wp.func
    def unit_or_zero(a: vec3):
        # a / |a|, and 0 at a = 0: the derivative of wp.length as Warp takes it
        n = wp.length(a)
        g = vec3()
        if n > dtype(0.0):
            g = a / n
        return g

    @wp.func
    def abs_slope(x: dtype):
        # d|x|/dx as Warp takes it (+1 at 0)
        g = dtype(1.0)
        if x < dtype(0.0):
            g = dtype(-1.0)
        return g

    @wp.func
    def sdf_grad_local(shape: int, size: vec3, p: vec3):
        # ∇ of sdf_local at p (tool frame)
        if shape == 0:
            q = vec3(p[0] - wp.clamp(p[0], -size[1], size[1]), p[1], p[2])
            g = unit_or_zero(q)
            if p[0] >= -size[1] and p[0] < size[1]:  # the clamp passes p[0] through, so q[0] does not move
                g = vec3(dtype(0.0), g[1], g[2])
            return g
        if shape == 1:
            rr = wp.length(vec2(p[1], p[2]))
            r = rr - size[0]
            h = wp.abs(p[0]) - size[1]
            ro = wp.max(r, dtype(0.0))
            ho = wp.max(h, dtype(0.0))
            outside = wp.length(vec2(ro, ho))
            gr = dtype(0.0)
            gh = dtype(0.0)
            if outside > dtype(0.0):
                if r > dtype(0.0):
                    gr = ro / outside
                if h > dtype(0.0):
                    gh = ho / outside
            if wp.max(r, h) < dtype(0.0):
                if r > h:
                    gr = gr + dtype(1.0)
                else:
                    gh = gh + dtype(1.0)
            g = vec3(gh * abs_slope(p[0]), dtype(0.0), dtype(0.0))
            if rr > dtype(0.0):
                g = vec3(g[0], gr * p[1] / rr, gr * p[2] / rr)
            return g
        if shape == 2:
            q = vec3(wp.abs(p[0]) - size[0], wp.abs(p[1]) - size[1], wp.abs(p[2]) - size[2])
            qo = vec3(wp.max(q[0], dtype(0.0)), wp.max(q[1], dtype(0.0)), wp.max(q[2], dtype(0.0)))
            g = unit_or_zero(qo)
            # the inner term min(max(q0, max(q1, q2)), 0): slope 1 on the axis the two max pick, while negative
            if wp.max(q[0], wp.max(q[1], q[2])) < dtype(0.0):
                if q[0] > wp.max(q[1], q[2]):
                    g = g + vec3(dtype(1.0), dtype(0.0), dtype(0.0))
                elif q[1] > q[2]:
                    g = g + vec3(dtype(0.0), dtype(1.0), dtype(0.0))
                else:
                    g = g + vec3(dtype(0.0), dtype(0.0), dtype(1.0))
            return vec3(g[0] * abs_slope(p[0]), g[1] * abs_slope(p[1]), g[2] * abs_slope(p[2]))
        return unit_or_zero(p)

    @wp.func
    def sdf_differences(shape: int, size: vec3, p: vec3):
        # the central differences of the SDF along x, y, z (not yet divided by 2h)
        h = dtype(NORMAL_STEP)
        ex = vec3(h, dtype(0.0), dtype(0.0))
        ey = vec3(dtype(0.0), h, dtype(0.0))
        ez = vec3(dtype(0.0), dtype(0.0), h)
        return vec3(sdf_local(shape, size, p + ex) - sdf_local(shape, size, p - ex),
                    sdf_local(shape, size, p + ey) - sdf_local(shape, size, p - ey),
                    sdf_local(shape, size, p + ez) - sdf_local(shape, size, p - ez))

    @wp.func
    def sdf_normal_local(shape: int, size: vec3, p: vec3):
        # outward unit normal by central differences of the SDF (tool frame)
        g = sdf_differences(shape, size, p)
        return g / (wp.length(g) + dtype(1e-12))

    @wp.func
    def sdf_normal_local_adjoint(shape: int, size: vec3, p: vec3, adj_n: vec3):
        # p̄ of sdf_normal_local given its adjoint n̄: through g/(|g| + ε), then each difference's two SDF gradients
        g = sdf_differences(shape, size, p)
        length = wp.length(g)
        denom = length + dtype(1e-12)
        adj_g = adj_n / denom
        if length > dtype(0.0):
            adj_g = adj_g - g * (wp.dot(adj_n, g) / (denom * denom * length))
        h = dtype(NORMAL_STEP)
        ex = vec3(h, dtype(0.0), dtype(0.0))
        ey = vec3(dtype(0.0), h, dtype(0.0))
        ez = vec3(dtype(0.0), dtype(0.0), h)
        return (adj_g[0] * (sdf_grad_local(shape, size, p + ex) - sdf_grad_local(shape, size, p - ex))
                + adj_g[1] * (sdf_grad_local(shape, size, p + ey) - sdf_grad_local(shape, size, p - ey))
                + adj_g[2] * (sdf_grad_local(shape, size, p + ez) - sdf_grad_local(shape, size, p - ez)))

    @wp.func
    def rotate_adjoint_q(q: quat, x: vec3, a: vec3, sign: dtype):
        # q̄ of a·r for r = wp.quat_rotate(q, x) (sign +1) or wp.quat_rotate_inv(q, x) (sign −1), Warp's polynomial
        # r = x(2w² − 1) + 2u(u·x) ± 2w(u × x) with u the vector part
        u = vec3(q[0], q[1], q[2])
        w = q[3]
        adj_u = dtype(2.0) * (wp.dot(u, x) * a + wp.dot(a, u) * x + sign * w * wp.cross(x, a))
        adj_w = dtype(4.0) * w * wp.dot(a, x) + sign * dtype(2.0) * wp.dot(a, wp.cross(u, x))
        return quat(adj_u[0], adj_u[1], adj_u[2], adj_w)

    @wp.func
    def tool_contact(vel: vec3, xpos: vec3, p0: vec3, q0: quat, p1: vec3, q1: quat, shape: int, size: vec3,
                     friction: dtype, softness: dtype, dt: dtype):
        # node velocity after contact with one rigid tool moving from pose (p0, q0) to (p1, q1) over the substep
        local = wp.quat_rotate_inv(q0, xpos - p0)
        dist = sdf_local(shape, size, local)
        influence = wp.min(wp.exp(-dist * softness), dtype(1.0))
        vout = vel
        if (softness > dtype(0.0) and influence > dtype(0.1)) or dist <= dtype(0.0):
            n = wp.quat_rotate(q0, sdf_normal_local(shape, size, local))
            tool_v = (wp.quat_rotate(q1, local) + p1 - xpos) / dt  # the tool's velocity at this node
            rel = vel - tool_v
            vn = wp.dot(rel, n)
            rel_new = rel
            if vn < dtype(0.0):
                vt = rel - vn * n
                vt_norm = wp.length(vt)
                if vt_norm > dtype(1e-30):
                    rel_new = vt * (wp.max(dtype(0.0), vt_norm + friction * vn) / vt_norm)
                else:
                    rel_new = vt
            vout = tool_v + rel_new * influence + rel * (dtype(1.0) - influence)
        return vout

    @wp.func
    def tool_contact_adjoint(vel: vec3, xpos: vec3, p0: vec3, q0: quat, p1: vec3, q1: quat, shape: int, size: vec3,
                             friction: dtype, softness: dtype, dt: dtype, adj_out: vec3):
        # (v̄, p̄0, q̄0, p̄1, q̄1) of tool_contact at these inputs given v̄′ = adj_out: its forward again, then reverse
        d = xpos - p0
        local = wp.quat_rotate_inv(q0, d)
        dist = sdf_local(shape, size, local)
        decay = wp.exp(-dist * softness)
        influence = wp.min(decay, dtype(1.0))
        adj_vel = adj_out
        adj_p0 = vec3()
        adj_q0 = quat(dtype(0.0), dtype(0.0), dtype(0.0), dtype(0.0))
        adj_p1 = vec3()
        adj_q1 = quat(dtype(0.0), dtype(0.0), dtype(0.0), dtype(0.0))
        if (softness > dtype(0.0) and influence > dtype(0.1)) or dist <= dtype(0.0):
            n_local = sdf_normal_local(shape, size, local)
            n = wp.quat_rotate(q0, n_local)
            tool_v = (wp.quat_rotate(q1, local) + p1 - xpos) / dt
            rel = vel - tool_v
            vn = wp.dot(rel, n)
            vt = rel - vn * n
            vt_norm = wp.length(vt)
            sliding = vn < dtype(0.0) and vt_norm > dtype(1e-30)
            push = vt_norm + friction * vn
            scale = dtype(0.0)
            if sliding:
                scale = wp.max(dtype(0.0), push) / vt_norm
            rel_new = rel
            if vn < dtype(0.0):
                rel_new = vt
                if sliding:
                    rel_new = vt * scale
            # vout = tool_v + rel_new·influence + rel·(1 − influence)
            adj_rel_new = adj_out * influence
            adj_rel = adj_out * (dtype(1.0) - influence)
            adj_tool_v = adj_out
            adj_influence = wp.dot(adj_out, rel_new - rel)
            adj_n = vec3()
            adj_vn = dtype(0.0)
            if vn < dtype(0.0):
                adj_vt = adj_rel_new
                if sliding:
                    adj_vt = adj_rel_new * scale
                    adj_scale = wp.dot(adj_rel_new, vt)
                    adj_vt_norm = -adj_scale * scale / vt_norm
                    if push >= dtype(0.0):  # the max passed push through (Warp routes a tie to it too)
                        adj_vt_norm = adj_vt_norm + adj_scale / vt_norm
                        adj_vn = adj_vn + friction * adj_scale / vt_norm
                    adj_vt = adj_vt + vt * (adj_vt_norm / vt_norm)
                # vt = rel − vn·n
                adj_rel = adj_rel + adj_vt
                adj_vn = adj_vn - wp.dot(adj_vt, n)
                adj_n = adj_n - vn * adj_vt
            else:
                adj_rel = adj_rel + adj_rel_new
            # vn = rel·n, rel = vel − tool_v
            adj_rel = adj_rel + adj_vn * n
            adj_n = adj_n + adj_vn * rel
            adj_vel = adj_rel
            adj_tool_v = adj_tool_v - adj_rel
            # tool_v = (R(q1)·local + p1 − xpos)/dt
            adj_r1 = adj_tool_v / dt
            adj_p1 = adj_r1
            adj_q1 = rotate_adjoint_q(q1, local, adj_r1, dtype(1.0))
            adj_local = wp.quat_rotate_inv(q1, adj_r1)
            # n = R(q0)·n_local
            adj_q0 = rotate_adjoint_q(q0, n_local, adj_n, dtype(1.0))
            adj_local = adj_local + sdf_normal_local_adjoint(shape, size, local, wp.quat_rotate_inv(q0, adj_n))
            # influence = min(exp(−dist·softness), 1)
            if decay < dtype(1.0):
                adj_local = adj_local - (adj_influence * decay * softness) * sdf_grad_local(shape, size, local)
            # local = R(q0)ᵀ·(xpos − p0)
            adj_q0 = adj_q0 + rotate_adjoint_q(q0, d, adj_local, dtype(-1.0))
            adj_p0 = -wp.quat_rotate(q0, adj_local)
        return adj_vel, adj_p0, adj_q0, adj_p1, adj_q1

    class Contact:
        pass

    ns = Contact()
    ns.sdf_local, ns.sdf_grad_local, ns.sdf_normal_local = sdf_local, sdf_grad_local, sdf_normal_local
    ns.tool_contact, ns.tool_contact_adjoint = tool_contact, tool_contact_adjoint
    return ns
