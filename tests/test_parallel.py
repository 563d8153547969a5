"""smdjax.parallel: sharded and single-device results agree (CPU host devices), Newton worlds over processes.

JAX fixes the number of CPU devices at import, so the multi-device checks run in a subprocess
(tests/parallel_multidevice.py) with ``XLA_FLAGS=--xla_force_host_platform_device_count=4``; the
pytest process keeps its one device. Each check runs the same seeded work on one device and on a
4-device mesh and reports the largest differences, asserted here against named tolerances.

Default suite: the argument/environment handling; the data-parallel step and ``ShardedRollout``
on cheap stand-ins (a linear model, a pure-JAX "drag" rollout), 1 vs 4 devices; two Newton worker
processes vs one. Marked slow (each compiles a PointNet++ step, an MJX rollout or the optimiser's
loss twice: ~1-11 min each on the loaded 2-core machine): the dense step and ``run_stage`` vs
``run_stage_data_parallel``, sharded MJX rollouts, sharded optimiser restarts (drag and MJX), a
2-process ``jax.distributed`` job.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from smdjax import parallel

HELPER = Path(__file__).with_name("parallel_multidevice.py")
NUM_HOST_DEVICES = 4
#: Flags of the subprocess: 4 CPU devices; the scheduler flag avoids a CPU hang of vmapped MJX (DESIGN.md).
SUBPROCESS_XLA_FLAGS = (
    f"--xla_force_host_platform_device_count={NUM_HOST_DEVICES} --xla_cpu_enable_concurrency_optimized_scheduler=false"
)
SUBPROCESS_TIMEOUT = 1200  # [s]

#: Dense training, float32, 3 AdamW steps: the 4-device batch mean is summed in another order, so
#: parameters may differ by a few ulps of their O(0.1) values (measured 6e-8) and losses by ~1e-7 relative.
DENSE_PARAM_TOL = 1e-6
DENSE_LOSS_RTOL = 1e-6
#: MJX rollout, float32 [m] and [m/s]: same per-world program on 2 vs 8 worlds (measured 7e-10 m, 6e-8 m/s).
MJX_TRAJ_TOL = 1e-6
MJX_QD_TOL = 1e-5
#: Optimiser restarts (float32): waypoint offsets [m, rad] and losses after 3-4 Adam steps (measured
#: 2e-9 and 1e-8; components with a round-off-sized gradient would flip Adam's step, so the test
#: problems have a real gradient in all six components).
RESTART_DELTA_TOL = 1e-6
RESTART_LOSS_RTOL = 1e-5
#: Newton worlds never interact: a 2-process run equals the 1-process run to float32 round-off [m].
NEWTON_TRAJ_TOL = 1e-6
NEWTON_QD_TOL = 1e-5

HAVE_NEWTON = importlib.util.find_spec("newton") is not None and importlib.util.find_spec("warp") is not None


def run_multidevice(*checks: str) -> dict:
    """Run checks of tests/parallel_multidevice.py on 4 host devices; their results by name."""
    env = dict(os.environ, XLA_FLAGS=SUBPROCESS_XLA_FLAGS, JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, str(HELPER), *checks], env=env, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT
    )
    assert proc.returncode == 0, f"multi-device check failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------
# In-process: arguments, environment, partitioning
# ---------------------------------------------------------------------------------------------
def test_initialize_distributed_single_process_is_a_no_op():
    calls = []
    info = parallel.initialize_distributed(env={}, initialize=lambda **kw: calls.append(kw))
    assert info == parallel.DistributedInfo(0, 1, None, False) and calls == []
    info = parallel.initialize_distributed(env={"SMDJAX_NUM_PROCESSES": "1"}, initialize=lambda **kw: calls.append(kw))
    assert not info.initialized and calls == []


def test_initialize_distributed_reads_arguments_and_environment():
    calls = []
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "SMDJAX_NUM_PROCESSES": "4", "SMDJAX_PROCESS_ID": "2"}
    info = parallel.initialize_distributed(env=env, initialize=lambda **kw: calls.append(kw))
    assert info == parallel.DistributedInfo(2, 4, "10.0.0.1:1234", True)
    assert calls == [
        {"coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 2, "local_device_ids": None}
    ]
    # arguments win over the environment; local device ids from the environment
    env["SMDJAX_LOCAL_DEVICE_IDS"] = "0,1"
    info = parallel.initialize_distributed("h:1", 2, 1, env=env, initialize=lambda **kw: calls.append(kw))
    assert info.process_id == 1 and info.num_processes == 2
    assert calls[-1] == {"coordinator_address": "h:1", "num_processes": 2, "process_id": 1, "local_device_ids": [0, 1]}


def test_initialize_distributed_clear_errors():
    fake = lambda **kw: None  # noqa: E731
    with pytest.raises(ValueError, match="no coordinator address"):
        parallel.initialize_distributed(num_processes=2, process_id=0, env={}, initialize=fake)
    with pytest.raises(ValueError, match="no process id"):
        parallel.initialize_distributed("h:1", 2, env={}, initialize=fake)
    with pytest.raises(ValueError, match=r"outside \[0, 2\)"):
        parallel.initialize_distributed("h:1", 2, 2, env={}, initialize=fake)
    with pytest.raises(ValueError, match="must be an integer"):
        parallel.initialize_distributed(env={"SMDJAX_NUM_PROCESSES": "two"}, initialize=fake)


def test_mesh_shardings_and_divisibility_on_one_device():
    mesh = parallel.make_mesh()
    assert mesh.axis_names == (parallel.BATCH_AXIS,) and parallel.mesh_size(mesh) == 1
    with pytest.raises(ValueError, match="asked for 2 devices, 1 available"):
        parallel.make_mesh(2)
    assert parallel.batch_spec(3, 1) == parallel.PartitionSpec(None, "data")
    with pytest.raises(ValueError, match="batch axis 3 outside"):
        parallel.batch_spec(2, 3)
    x = parallel.shard_batch({"a": np.ones((3, 5, 2)), "b": np.zeros((3, 5))}, mesh, 1)
    assert x["a"].sharding.spec == parallel.PartitionSpec(None, "data")
    with pytest.raises(ValueError, match="disagree on the batch size"):
        parallel.shard_batch({"a": np.ones((4, 2)), "b": np.ones((3, 2))}, mesh)


def test_partition_worlds():
    groups = parallel.partition_worlds(7, 3)
    assert [g.tolist() for g in groups] == [[0, 1, 2], [3, 4], [5, 6]]
    assert np.array_equal(np.concatenate(parallel.partition_worlds(8, 4)), np.arange(8))
    with pytest.raises(ValueError, match="2 worlds cannot fill 3 device groups"):
        parallel.partition_worlds(2, 3)
    with pytest.raises(ValueError, match="Newton worker device"):
        parallel._newton_env("tpu:0")


# ---------------------------------------------------------------------------------------------
# Multi-device (subprocess with 4 host devices)
# ---------------------------------------------------------------------------------------------
def _assert_dense(result: dict) -> None:
    assert result["params_replicated_on"] == NUM_HOST_DEVICES
    assert result["param_max_abs_change"] > 100 * DENSE_PARAM_TOL  # training moved the parameters
    assert result["param_max_abs_diff"] < DENSE_PARAM_TOL
    np.testing.assert_allclose(result["loss_many"], result["loss_one"], rtol=DENSE_LOSS_RTOL)
    assert result["loss_one"][-1] < result["loss_one"][0]
    assert "not divisible by the 4 devices" in result["indivisible_error"]


def test_sharded_step_and_rollout_match_one_device():
    """Cheap stand-ins (a linear model; a pure-JAX drag rollout) through the same parallel code."""
    r = run_multidevice("toy")["toy"]
    assert r["devices"] == NUM_HOST_DEVICES
    # data-parallel step (train.make_optimizer, keyed loss): 5 steps, global batch 8 over 4 devices
    assert r["step_params_replicated_on"] == NUM_HOST_DEVICES
    assert r["step_param_max_abs_diff"] < DENSE_PARAM_TOL
    np.testing.assert_allclose(r["step_loss_many"], r["step_loss_one"], rtol=DENSE_LOSS_RTOL)
    # ShardedRollout: 8 worlds, 2 per device, equals the 8-world rollout
    assert r["rollout_num_worlds"] == 8 and r["rollout_shards"] == NUM_HOST_DEVICES
    assert r["rollout_motion"] > 1e-3 and r["rollout_max_abs_diff"] < MJX_TRAJ_TOL
    assert r["rollout_grad_scale"] > 0.0  # jax.grad through the sharded rollout equals the one-device gradient
    assert r["rollout_grad_max_abs_diff"] < RESTART_LOSS_RTOL * r["rollout_grad_scale"]


@pytest.mark.slow
def test_sharded_restarts_of_a_pure_jax_rollout_match_one_device():
    """4 restarts of smdjax.optim.gradient's step through the drag rollout on 4 devices vs 1."""
    r = run_multidevice("toy_restarts")["toy_restarts"]
    assert r["restart_delta_change"] > 100 * RESTART_DELTA_TOL and r["restart_loss_decrease"] > 0.0
    assert r["restart_delta_max_abs_diff"] < RESTART_DELTA_TOL
    assert r["restart_loss_max_abs_diff"] < RESTART_LOSS_RTOL * r["restart_loss_scale"]
    assert "restarts size 3 is not divisible by the 4 devices" in r["restart_indivisible_error"]


@pytest.mark.slow
def test_dense_data_parallel_step_matches_one_device():
    result = run_multidevice("dense_step")["dense_step"]
    assert result["devices"] == NUM_HOST_DEVICES
    _assert_dense(result)


@pytest.mark.slow
def test_run_stage_data_parallel_matches_run_stage():
    _assert_dense(run_multidevice("dense_stage")["dense_stage"])


@pytest.mark.slow
def test_sharded_mjx_rollout_matches_one_device():
    result = run_multidevice("mjx")["mjx"]
    assert result["per_device_worlds"] == 2 and result["traj_shards"] == NUM_HOST_DEVICES
    assert result["traj_motion"] > 1e-3 and result["worlds_differ"] > 1e-3  # the worlds really moved, differently
    assert result["traj_max_abs_diff"] < MJX_TRAJ_TOL
    assert result["qd_max_abs_diff"] < MJX_QD_TOL
    assert "num_worlds size 6 is not divisible" in result["indivisible_error"]


@pytest.mark.slow
def test_sharded_restarts_match_one_device():
    result = run_multidevice("restarts")["restarts"]
    assert result["delta_change"] > 100 * RESTART_DELTA_TOL and result["loss_decrease"] > 0.0  # the optimiser moved
    assert result["delta_max_abs_diff"] < RESTART_DELTA_TOL
    assert result["loss_max_abs_diff"] < RESTART_LOSS_RTOL * result["loss_scale"]
    # restart 0 follows optimize_stage from the same start (same step, same smoothing noise)
    assert result["restart0_history_diff"] < RESTART_LOSS_RTOL * result["loss_scale"]


@pytest.mark.slow
def test_jax_distributed_two_processes_match_one_process():
    """A real 2-process jax.distributed job on localhost (2 CPU devices each, gloo collectives)."""
    import socket

    script = Path(__file__).with_name("parallel_distributed.py")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    base = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    for key in ("SMDJAX_NUM_PROCESSES", "JAX_NUM_PROCESSES", "SMDJAX_PROCESS_ID", "JAX_PROCESS_ID"):
        base.pop(key, None)
    job = dict(base, SMDJAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", SMDJAX_NUM_PROCESSES="2")
    procs = [
        subprocess.Popen(
            [sys.executable, str(script)], env=dict(job, SMDJAX_PROCESS_ID=str(i)), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True,
        )
        for i in range(2)
    ]  # fmt: skip
    outs = [p.communicate(timeout=SUBPROCESS_TIMEOUT) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-4000:]
    results = [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]
    single = subprocess.run([sys.executable, str(script)], env=base, capture_output=True, text=True, timeout=600)
    assert single.returncode == 0, single.stderr[-4000:]
    ref = json.loads(single.stdout.strip().splitlines()[-1])
    assert not ref["initialized"] and ref["global_devices"] == 2
    assert sorted(r["process_id"] for r in results) == [0, 1]
    for r in results:
        assert r["initialized"] and r["num_processes"] == 2
        assert r["global_devices"] == 4 and r["local_devices"] == 2
        assert r["sum_squares"] == float(sum(i * i for i in range(8)))
        np.testing.assert_allclose(r["losses"], ref["losses"], rtol=DENSE_LOSS_RTOL)
        np.testing.assert_allclose(r["kernel"], ref["kernel"], atol=DENSE_PARAM_TOL)


# ---------------------------------------------------------------------------------------------
# Newton: one process per device (2 CPU processes here)
# ---------------------------------------------------------------------------------------------
NEWTON_WORLDS, NEWTON_FRAMES = 4, 4


def _newton_inputs():
    from smdjax.sim.mjx import patch_scene

    scene = patch_scene(resolution=3, size=0.06, height=0.012, substeps=8, frame_dt=1.0 / 60.0)
    q = np.broadcast_to(scene.cloth.vertices.astype(np.float32), (NEWTON_WORLDS, 9, 3)).copy()
    f = np.arange(NEWTON_FRAMES + 1)
    poses = np.zeros((NEWTON_WORLDS, NEWTON_FRAMES + 1, 7), np.float32)
    poses[..., 6] = 1.0
    poses[..., 2] = 0.04 - 0.015 * f / NEWTON_FRAMES + np.linspace(0.0, 0.01, NEWTON_WORLDS)[:, None]
    grasp = scene.grasp_indices
    t = np.concatenate([scene.cloth.vertices[grasp], np.ones((len(grasp), 1))], axis=-1).astype(np.float32)
    targets = np.broadcast_to(t, (NEWTON_WORLDS, NEWTON_FRAMES + 1, len(grasp), 4)).copy()
    return scene, q, np.zeros_like(q), poses, targets


@pytest.mark.skipif(not HAVE_NEWTON, reason="newton/warp-lang not installed")
def test_newton_worlds_over_two_processes_match_one_process():
    scene, q, qd, poses, targets = _newton_inputs()
    ref_traj, ref_qd = parallel.newton_group_rollout(scene, q, qd, poses, targets, device="cpu", capture=False)
    traj, final_qd = parallel.run_newton_worlds(scene, q, qd, poses, targets, devices=["cpu", "cpu"], capture=False)
    assert traj.shape == (NEWTON_WORLDS, NEWTON_FRAMES + 1, 9, 3) and final_qd.shape == (NEWTON_WORLDS, 9, 3)
    assert np.all(np.isfinite(traj))
    assert np.abs(ref_traj[:, -1] - ref_traj[:, 0]).max() > 1e-3  # the cloth moved
    assert np.abs(ref_traj[0, -1] - ref_traj[-1, -1]).max() > 0.0  # the worlds differ (tool heights)
    np.testing.assert_allclose(traj, ref_traj, atol=NEWTON_TRAJ_TOL)
    np.testing.assert_allclose(final_qd, ref_qd, atol=NEWTON_QD_TOL)


@pytest.mark.skipif(not HAVE_NEWTON, reason="newton/warp-lang not installed")
def test_newton_launcher_errors():
    scene, q, qd, poses, targets = _newton_inputs()
    with pytest.raises(ValueError, match=r"rigid_poses has shape \(4, 5, 6\), expected \(4, 5, 7\)"):
        parallel.run_newton_worlds(scene, q, qd, poses[..., :6], targets, devices=["cpu"])  # before any spawn
    # a GPU this machine does not have: the worker fails in wp.set_device, the parent reports its traceback
    with pytest.raises(parallel.ParallelError, match="(?s)worker on cuda:99 failed:.*Traceback"):
        parallel.run_newton_worlds(scene, q[:1], qd[:1], poses[:1], targets[:1], devices=["cuda:99"], capture=False)
