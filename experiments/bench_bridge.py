"""Benchmark: native Newton (wp.Tape + captured graphs) vs the JAX-wrapped rollout (custom_vjp over
wp.jax_callable), forward and forward+backward, per substep, at 16x16 and 32x32 cloth.

    python experiments/bench_bridge.py [--frames 10] [--repeats 5]

Both sides run in this process, interleaved, on the same model sizes; the last line is the
overhead ratio (JAX-wrapped / native) of forward+backward at the largest size.
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np


def cloth_scene(n: int):
    from smdjax.scenes.cloth import grid_faces

    from smdjax.sim.base import ClothSpec, RigidSpec, SceneSpec

    size = 0.5
    xs = np.linspace(0.0, size, n)
    verts = np.stack(np.meshgrid(xs, xs - size / 2, indexing="ij"), -1).reshape(-1, 2)
    verts = np.concatenate([verts, np.full((len(verts), 1), 0.0062)], 1)
    faces = grid_faces(np.arange(n * n).reshape(n, n))
    rigid = RigidSpec(
        capsules=np.array([[-0.1, 0, 0, 0.1, 0, 0, 0.02]]),
        boxes=np.zeros((0, 10)),
        surface_points=np.zeros((1, 3)),
        mesh_vertices=np.zeros((0, 3)),
        mesh_faces=np.zeros((0, 3), np.int32),
    )
    return SceneSpec(
        ClothSpec(verts, faces), rigid, np.zeros(0, np.int32), contact_damping=1.0, contact_stiffness=200.0
    )


def timeit(fn, repeats):
    fn()  # warm up (compilation, graph capture)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def bench_size(n: int, frames: int, repeats: int):
    """Median wall times [s] of the four variants on an n x n cloth."""
    import warp as wp

    from smdjax.sim.newton import NewtonBackend

    scene = cloth_scene(n)
    backend = NewtonBackend()
    native = backend.native(scene, 1, frames)
    rollout = backend.make_rollout(scene, 1, frames)
    poses = np.zeros((1, frames + 1, 7), np.float32)
    poses[..., 6] = 1.0
    poses[..., 0] = np.linspace(0.6, 0.1, frames + 1)
    poses[..., 2] = 0.025
    targets = np.zeros((1, frames + 1, 0, 4), np.float32)
    state = rollout.initial_state()
    q0 = wp.array(np.asarray(state.particle_q).reshape(-1, 3), dtype=wp.vec3)
    qd0 = wp.zeros_like(q0)
    wp_poses = wp.array(poses.reshape(-1, 7), dtype=wp.transform)
    wp_targets = wp.zeros(1, dtype=wp.vec4)
    seed = wp.array(np.ones(((frames + 1) * scene.num_particles, 3), np.float32), dtype=wp.vec3)
    zero_qd = wp.zeros_like(q0)

    def native_forward():
        native.run_forward(q0, qd0, wp_poses, wp_targets)
        wp.synchronize()

    def native_forward_backward():
        native.run_forward(q0, qd0, wp_poses, wp_targets)
        native.run_backward(seed, zero_qd)
        wp.synchronize()

    jposes, jtargets = jnp.asarray(poses), jnp.asarray(targets)
    fwd = jax.jit(lambda p: rollout(state, p, jtargets)[1])
    loss = jax.jit(jax.value_and_grad(lambda p: jnp.sum(rollout(state, p, jtargets)[1])))

    def jax_forward():
        fwd(jposes).block_until_ready()

    def jax_forward_backward():
        jax.block_until_ready(loss(jposes))

    rows = {}
    for name, fn in [
        ("native forward", native_forward),
        ("jax forward", jax_forward),
        ("native forward+backward", native_forward_backward),
        ("jax forward+backward", jax_forward_backward),
    ]:
        rows[name] = timeit(fn, repeats)
    return scene, rows


def main():
    import warp as wp

    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0]}, warp {wp.__version__}")
    ratio = None
    for n in (16, 32):
        scene, rows = bench_size(n, args.frames, args.repeats)
        substeps = args.frames * scene.substeps
        print(f"\n{n}x{n} cloth ({scene.num_particles} particles), {substeps} substeps:")
        for name, t in rows.items():
            print(f"  {name:26s} {1e6 * t / substeps:9.1f} us/substep   ({t * 1e3:8.1f} ms total)")
        fwd_ratio = rows["jax forward"] / rows["native forward"]
        ratio = rows["jax forward+backward"] / rows["native forward+backward"]
        print(f"  overhead ratio forward: {fwd_ratio:.3f}x, forward+backward: {ratio:.3f}x")
    print(f"bridge overhead (JAX-wrapped / native, forward+backward, 32x32): {ratio:.3f}x")


if __name__ == "__main__":
    main()
