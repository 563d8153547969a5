"""One process of a 2-process ``jax.distributed`` job on CPU, run by tests/test_parallel.py (slow).

    SMDJAX_COORDINATOR_ADDRESS=127.0.0.1:PORT SMDJAX_NUM_PROCESSES=2 SMDJAX_PROCESS_ID=0 \
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tests/parallel_distributed.py

Each process owns 2 CPU devices (4 global). :func:`smdjax.parallel.initialize_distributed` reads
the job from the environment; the global mesh spans both processes; a seeded batch is sharded over
it and 5 data-parallel steps of a linear model (``make_data_parallel_step``, ``train.make_optimizer``)
run across the processes (gloo collectives). Prints one JSON line: the process id, the device
counts, the global sum of squares and the final parameters, which the test compares with a
single-process run of the same steps.
"""

from __future__ import annotations

import json
import sys

import jax

from smdjax import parallel


def _local(x):
    """The value of a replicated global array, read from this process's first shard."""
    import numpy as np

    return np.asarray(x.addressable_shards[0].data)


def main() -> dict:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    info = parallel.initialize_distributed()
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from smdjax.dense import train

    mesh = parallel.make_mesh()
    rng = np.random.default_rng(0)
    batches = [
        {"x": rng.normal(size=(8, 3)).astype(np.float32), "y": rng.normal(size=(8, 2)).astype(np.float32)}
        for _ in range(5)
    ]

    def loss_fn(model, batch, key, extra):
        loss = jnp.mean((model(batch["x"]) - batch["y"]) ** 2)
        return loss, {"mse": loss}

    stage = train.StageConfig(steps=5, batch_size=8, learning_rate=0.05, warmup_steps=1)
    graphdef, params = nnx.split(nnx.Linear(3, 2, rngs=nnx.Rngs(0)))
    tx = train.make_optimizer(stage)
    step = parallel.make_data_parallel_step(loss_fn, graphdef, tx, mesh, batches[0], batch_axis=0)
    params = parallel.replicate(params, mesh)
    opt_state = parallel.replicate(tx.init(params), mesh)
    losses = []
    for b in batches:
        params, opt_state, loss, _ = step(params, opt_state, parallel.shard_batch(b, mesh), jax.random.key(0))
        losses.append(float(_local(loss)))
    x = parallel.shard_batch(np.arange(8, dtype=np.float32), mesh)
    total = jax.jit(lambda a: jnp.sum(a * a), out_shardings=parallel.replicated_sharding(mesh))(x)
    kernel = _local(nnx.state(nnx.merge(graphdef, params), nnx.Param)["kernel"].value)
    return {
        "process_id": info.process_id,
        "num_processes": info.num_processes,
        "initialized": info.initialized,
        "global_devices": len(jax.devices()),
        "local_devices": len(jax.local_devices()),
        "sum_squares": float(_local(total)),
        "losses": losses,
        "kernel": kernel.tolist(),
    }


if __name__ == "__main__":
    print(json.dumps(main()))
    sys.stdout.flush()
