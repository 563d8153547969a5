"""Warp kernels of the Newton backend: particle contacts with a kinematic rigid body and the table,
robot-A grasp springs, and trajectory bookkeeping.

Why our own contact kernel instead of Newton's collision pipeline: the rigid body is *kinematic*
(its pose is an input, not a simulated state), so its pose must enter the force computation
directly as a differentiable input array. Writing the pose into ``State.body_q`` every substep
would overwrite an array the tape already recorded, which double-counts gradients in reverse mode.
Here every force is a smooth (piecewise-C1) function of particle state and pose, and the adjoint
kernels Warp generates give exact gradients.

Layout: ``B`` worlds of ``P`` particles each, stored contiguously (world ``w`` owns particles
``[w P, (w + 1) P)``). Poses are ``wp.transform`` (p, q xyzw), one per world per frame boundary:
``poses[w * (F + 1) + f]``. Worlds may differ (heterogeneous batches): every physical parameter is
read per world (``contact[w]`` = ``(ke, kd, mu, kf)``, ``ground_height[w]``, ``grasp_gains[w]``), each
world has its own rows of rigid primitives (``capsules[w * C + c]``, the first ``capsule_count[w]``
real), and a world with fewer particles than ``P`` is padded with particles of radius 0 that every
contact kernel skips (Newton does not integrate them: they are inactive).
"""

from __future__ import annotations

import warp as wp

CAPSULE_ROW = 7  # ax ay az bx by bz radius
BOX_ROW = 11  # cx cy cz qx qy qz qw hx hy hz r (r: rounding radius of the edges along the box's x axis)


@wp.func
def interpolate_transform(a: wp.transform, b: wp.transform, alpha: float):
    """Linear position, normalised-lerp rotation (shortest arc) between two transforms."""
    pa = wp.transform_get_translation(a)
    pb = wp.transform_get_translation(b)
    qa = wp.transform_get_rotation(a)
    qb = wp.transform_get_rotation(b)
    if wp.dot(qa, qb) < 0.0:
        qb = -qb
    q = wp.normalize(qa * (1.0 - alpha) + qb * alpha)
    return wp.transform(pa * (1.0 - alpha) + pb * alpha, q)


@wp.func
def capsule_distance(x: wp.vec3, a: wp.vec3, b: wp.vec3, radius: float):
    """Signed distance of point x to a capsule and the outward unit normal (body frame)."""
    ab = b - a
    t = wp.clamp(wp.dot(x - a, ab) / wp.max(wp.dot(ab, ab), 1.0e-12), 0.0, 1.0)
    closest = a + ab * t
    d = x - closest
    dist = wp.length(d)
    n = wp.vec3(0.0, 0.0, 1.0)
    if dist > 1.0e-9:
        n = d / dist
    return dist - radius, n


@wp.func
def box_distance(x: wp.vec3, center: wp.vec3, rot: wp.quat, half: wp.vec3):
    """Signed distance of point x to an oriented box and its outward normal (body frame)."""
    local = wp.quat_rotate_inv(rot, x - center)
    q = wp.vec3(wp.abs(local[0]) - half[0], wp.abs(local[1]) - half[1], wp.abs(local[2]) - half[2])
    outside = wp.vec3(wp.max(q[0], 0.0), wp.max(q[1], 0.0), wp.max(q[2], 0.0))
    out_len = wp.length(outside)
    n_local = wp.vec3(0.0, 0.0, 1.0)
    dist = 0.0
    if out_len > 1.0e-9:
        dist = out_len
        n_local = (
            wp.vec3(wp.sign(local[0]) * outside[0], wp.sign(local[1]) * outside[1], wp.sign(local[2]) * outside[2])
            / out_len
        )
    else:
        # inside: push out through the nearest face
        dist = wp.max(q[0], wp.max(q[1], q[2]))
        if q[0] >= q[1] and q[0] >= q[2]:
            n_local = wp.vec3(wp.sign(local[0]), 0.0, 0.0)
        elif q[1] >= q[2]:
            n_local = wp.vec3(0.0, wp.sign(local[1]), 0.0)
        else:
            n_local = wp.vec3(0.0, 0.0, wp.sign(local[2]))
    return dist, wp.quat_rotate(rot, n_local)


@wp.func
def rounded_box_distance(x: wp.vec3, center: wp.vec3, rot: wp.quat, half: wp.vec3, rounding: float):
    """Signed distance of point x to a box whose four edges along its own x axis are rounded by
    ``rounding`` (its cross-section a rounded rectangle, its ends flat: a tube's box becomes the
    tube), and the outward normal (body frame). ``rounding == 0`` is :func:`box_distance`."""
    if rounding <= 0.0:
        return box_distance(x, center, rot, half)
    local = wp.quat_rotate_inv(rot, x - center)
    # the cross-section (y, z): a rectangle of half sides half.yz rounded by `rounding`
    qy = wp.abs(local[1]) - (half[1] - rounding)
    qz = wp.abs(local[2]) - (half[2] - rounding)
    oy = wp.max(qy, 0.0)
    oz = wp.max(qz, 0.0)
    o_len = wp.sqrt(oy * oy + oz * oz)
    d_section = o_len + wp.min(wp.max(qy, qz), 0.0) - rounding
    n_section = wp.vec3(0.0, 0.0, wp.sign(local[2]))
    if o_len > 1.0e-9:
        n_section = wp.vec3(0.0, wp.sign(local[1]) * oy / o_len, wp.sign(local[2]) * oz / o_len)
    elif qy > qz:
        n_section = wp.vec3(0.0, wp.sign(local[1]), 0.0)
    # extruded along x between the flat ends |x| = half.x
    d_end = wp.abs(local[0]) - half[0]
    n_end = wp.vec3(wp.sign(local[0]), 0.0, 0.0)
    dist = 0.0
    n_local = n_section
    if d_section > 0.0 and d_end > 0.0:
        dist = wp.sqrt(d_section * d_section + d_end * d_end)
        n_local = (n_section * d_section + n_end * d_end) / dist
    elif d_end > d_section:
        dist = d_end
        n_local = n_end
    else:
        dist = d_section
    return dist, wp.quat_rotate(rot, n_local)


@wp.func
def penalty_force(
    penetration: float,
    normal: wp.vec3,
    rel_vel: wp.vec3,
    ke: float,
    kd: float,
    mu: float,
    kf: float,
):
    """Normal spring-damper plus regularised Coulomb friction for a penetrating particle."""
    vn = wp.dot(rel_vel, normal)
    # symmetric damping keeps resting contacts critically damped, so adjoints do not grow
    fn = ke * penetration - kd * vn
    fn = wp.max(fn, 0.0)
    vt = rel_vel - normal * vn
    vt_len = wp.length(vt)
    ft = wp.vec3(0.0)
    if vt_len > 1.0e-9:
        ft = -vt / vt_len * wp.min(kf * vt_len, mu * fn)
    return normal * fn + ft


@wp.func
def body_pose_at(poses: wp.array[wp.transform], world: int, frames_plus_one: int, frame: int, alpha: float):
    base = world * frames_plus_one + frame
    return poses[base], poses[base + 1], interpolate_transform(poses[base], poses[base + 1], alpha)


@wp.func
def add_rigid_contact(
    particle_f: wp.array[wp.vec3],
    tid: int,
    penetration: float,
    n_body: wp.vec3,
    x_body: wp.vec3,
    v: wp.vec3,
    pose_a: wp.transform,
    pose_b: wp.transform,
    pose: wp.transform,
    frame_dt: float,
    c: wp.vec4,
):
    """Add the penalty force of a particle penetrating the kinematic body (body-frame normal n_body);
    ``c`` = ``(ke, kd, mu, kf)``."""
    if penetration > 0.0:
        # velocity of the body point under the particle, from the frame's pose change
        body_vel = (wp.transform_point(pose_b, x_body) - wp.transform_point(pose_a, x_body)) / frame_dt
        normal = wp.quat_rotate(wp.transform_get_rotation(pose), n_body)
        wp.atomic_add(particle_f, tid, penalty_force(penetration, normal, v - body_vel, c[0], c[1], c[2], c[3]))


@wp.kernel
def ground_contact(
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
    particle_radius: wp.array[float],
    particles_per_world: int,
    ground_height: wp.array[float],
    contact: wp.array[wp.vec4],
    particle_f: wp.array[wp.vec3],
):
    """Penalty contact of every particle with its world's static table plane z = ground_height[w]."""
    tid = wp.tid()
    radius = particle_radius[tid]
    if radius <= 0.0:
        return
    world = tid / particles_per_world
    x = particle_q[tid]
    pen = ground_height[world] + radius - x[2]
    if pen > 0.0:
        c = contact[world]
        up = wp.vec3(0.0, 0.0, 1.0)
        wp.atomic_add(particle_f, tid, penalty_force(pen, up, particle_qd[tid], c[0], c[1], c[2], c[3]))


# Rigid contacts are launched on a 2D grid (particle, primitive) so no kernel has a loop:
# Warp's reverse mode does not support state carried across iterations of dynamic loops.
@wp.kernel
def capsule_contact(
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
    particle_radius: wp.array[float],
    poses: wp.array[wp.transform],
    capsules: wp.array2d[float],
    capsule_count: wp.array[int],
    max_capsules: int,
    particles_per_world: int,
    frames_plus_one: int,
    frame: int,
    alpha: float,
    frame_dt: float,
    contact: wp.array[wp.vec4],
    particle_f: wp.array[wp.vec3],
):
    """Penalty contact between particles and one capsule of their world's kinematic body (per thread pair)."""
    tid, i = wp.tid()
    world = tid / particles_per_world
    radius = particle_radius[tid]
    if i >= capsule_count[world] or radius <= 0.0:
        return
    c = world * max_capsules + i
    x = particle_q[tid]
    pose_a, pose_b, pose = body_pose_at(poses, world, frames_plus_one, frame, alpha)
    x_body = wp.transform_point(wp.transform_inverse(pose), x)
    a = wp.vec3(capsules[c, 0], capsules[c, 1], capsules[c, 2])
    b = wp.vec3(capsules[c, 3], capsules[c, 4], capsules[c, 5])
    dist, n_body = capsule_distance(x_body, a, b, capsules[c, 6])
    add_rigid_contact(
        particle_f,
        tid,
        radius - dist,
        n_body,
        x_body,
        particle_qd[tid],
        pose_a,
        pose_b,
        pose,
        frame_dt,
        contact[world],
    )


@wp.kernel
def box_contact(
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
    particle_radius: wp.array[float],
    poses: wp.array[wp.transform],
    boxes: wp.array2d[float],
    box_count: wp.array[int],
    max_boxes: int,
    particles_per_world: int,
    frames_plus_one: int,
    frame: int,
    alpha: float,
    frame_dt: float,
    contact: wp.array[wp.vec4],
    particle_f: wp.array[wp.vec3],
):
    """Penalty contact between particles and one box (edges along its x axis possibly rounded,
    :func:`rounded_box_distance`) of their world's kinematic body (per thread pair)."""
    tid, i = wp.tid()
    world = tid / particles_per_world
    radius = particle_radius[tid]
    if i >= box_count[world] or radius <= 0.0:
        return
    k = world * max_boxes + i
    x = particle_q[tid]
    pose_a, pose_b, pose = body_pose_at(poses, world, frames_plus_one, frame, alpha)
    x_body = wp.transform_point(wp.transform_inverse(pose), x)
    center = wp.vec3(boxes[k, 0], boxes[k, 1], boxes[k, 2])
    q = wp.quat(boxes[k, 3], boxes[k, 4], boxes[k, 5], boxes[k, 6])
    half = wp.vec3(boxes[k, 7], boxes[k, 8], boxes[k, 9])
    dist, n_body = rounded_box_distance(x_body, center, q, half, boxes[k, 10])
    add_rigid_contact(
        particle_f,
        tid,
        radius - dist,
        n_body,
        x_body,
        particle_qd[tid],
        pose_a,
        pose_b,
        pose,
        frame_dt,
        contact[world],
    )


@wp.kernel
def grasp_springs(
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
    grasp_index: wp.array[int],
    targets: wp.array[wp.vec4],
    grasps_per_world: int,
    particles_per_world: int,
    frames_plus_one: int,
    frame: int,
    alpha: float,
    grasp_gains: wp.array[wp.vec2],
    particle_f: wp.array[wp.vec3],
):
    """Robot A's grip: a spring-damper (scaled by the hold weight) from each held particle to its target.

    ``grasp_index[w * G + g]`` is the particle (within world ``w``) of grasp row ``g``, -1 for a padding
    row; ``grasp_gains[w]`` = ``(ke [N/m], kd [N s/m])``.
    """
    tid = wp.tid()
    world = tid / grasps_per_world
    g = tid - world * grasps_per_world
    local = grasp_index[tid]
    if local < 0:
        return
    p = world * particles_per_world + local
    ke = grasp_gains[world][0]
    kd = grasp_gains[world][1]
    ta = targets[(world * frames_plus_one + frame) * grasps_per_world + g]
    tb = targets[(world * frames_plus_one + frame + 1) * grasps_per_world + g]
    t = ta * (1.0 - alpha) + tb * alpha
    weight = wp.clamp(t[3], 0.0, 1.0)
    target = wp.vec3(t[0], t[1], t[2])
    f = (ke * (target - particle_q[p]) - kd * particle_qd[p]) * weight
    wp.atomic_add(particle_f, p, f)


@wp.kernel
def copy_frame(
    src: wp.array[wp.vec3],
    particles_per_world: int,
    frames_plus_one: int,
    frame: int,
    dst: wp.array[wp.vec3],
):
    """Write one frame of all worlds into a ``(B, F + 1, P)`` trajectory buffer (flattened)."""
    tid = wp.tid()
    world = tid / particles_per_world
    p = tid - world * particles_per_world
    dst[(world * frames_plus_one + frame) * particles_per_world + p] = src[tid]


# Newton's particle-particle contact (hash grid) does not know worlds: copies of one particle in two
# worlds sit at the same point (distance 0, normal 0/0 = NaN). This kernel pairs particles only within
# their world, on a 2D grid (particle, other particle of the world), each pair once; its force law is
# Newton's `particle_force` (spring on penetration, damping only while approaching, Coulomb friction),
# so a single world behaves as with Newton's grid. Used when a scene has loose particles.
@wp.func
def particle_pair_force(n: wp.vec3, v: wp.vec3, c: float, k_n: float, k_d: float, k_f: float, k_mu: float):
    """Force on the first particle; ``n`` points from the second to the first, ``c < 0`` penetrates."""
    vn = wp.dot(n, v)
    fn = c * k_n + wp.min(vn, 0.0) * k_d
    vt = v - n * vn
    vs = wp.length(vt)
    if vs > 0.0:
        vt = vt / vs
    ft = wp.min(vs * k_f, k_mu * wp.abs(fn))
    return -n * fn - vt * ft


@wp.kernel
def world_particle_contact(
    particle_q: wp.array[wp.vec3],
    particle_qd: wp.array[wp.vec3],
    particle_radius: wp.array[float],
    pair_contact: wp.array[int],
    particles_per_world: int,
    contact: wp.array[wp.vec4],
    particle_f: wp.array[wp.vec3],
):
    """Penalty contact between every pair of particles of one world (pair (i, k), i < k, once) whose
    ``pair_contact`` flags are both set (worlds without loose pieces and padding particles have 0)."""
    i, j = wp.tid()
    world = i // particles_per_world
    k = world * particles_per_world + j
    if k <= i or pair_contact[i] == 0 or pair_contact[k] == 0:
        return
    n = particle_q[i] - particle_q[k]
    d = wp.length(n)
    c = d - particle_radius[i] - particle_radius[k]
    if c <= 0.0 and d > 1.0e-9:
        p = contact[world]
        f = particle_pair_force(n / d, particle_qd[i] - particle_qd[k], c, p[0], p[1], p[3], p[2])
        wp.atomic_add(particle_f, i, f)
        wp.atomic_sub(particle_f, k, f)
