"""The one place where MJX internals are adapted: a reverse-mode differentiable ``step``.

MJX's constraint solver (``mujoco.mjx._src.solver.solve``) iterates with ``jax.lax.while_loop``,
which ``jax.grad`` cannot differentiate. The usual workaround, ``opt.iterations = 1``, gives wrong
physics and exploding gradients (measured here: gradient norm ~6e7 after 50 steps). This module
re-assembles MJX's own pieces (the solver's line search, constraint and gradient updates, and the
forward/integrator stages of ``mujoco.mjx._src.forward``) with the outer solver loop replaced by a
fixed-length ``jax.lax.scan`` of ``m.opt.iterations`` iterations. With ``early_exit=True`` the
stock convergence test turns the remaining iterations into no-ops (``lax.cond``), as MJX's own
scan-based line search does, and the forward result equals ``mjx.step`` whenever that converges
within ``m.opt.iterations``; by default every iteration runs (smooth in the inputs, see
:func:`solve`).

Nothing is patched: :func:`step` and :func:`forward` are new functions; ``mjx.step`` is untouched.
The private names used are checked by :func:`check_supported`, which runs when a caller asks for
it (the MJX backend does, when it builds a rollout), never at import time.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

# mujoco-mjx versions whose private solver/forward layout this module was written against and
# tested with (tests/test_mjx_solver.py). Others are refused with a clear message.
SUPPORTED_MJX_VERSIONS = ("3.17.",)
SUPPORTED_MUJOCO_VERSIONS = ("4.0.",)

# Private MJX names this module relies on, per module.
_REQUIRED_PRIVATE = {
    "solver": ("Context", "_linesearch", "_update_constraint", "_update_gradient", "_rescale"),
    "forward": ("fwd_position", "fwd_velocity", "fwd_actuation", "fwd_acceleration", "euler", "implicit"),
    "sensor": ("sensor_pos", "sensor_vel", "sensor_acc"),
}


def _versions() -> tuple[str, str]:
    from importlib.metadata import version

    import mujoco

    return version("mujoco-mjx"), mujoco.__version__


@functools.cache
def check_supported() -> None:
    """Raise ``RuntimeError`` if the installed MJX is not one this adapter was written for.

    Checks the ``mujoco-mjx`` / ``mujoco`` versions against :data:`SUPPORTED_MJX_VERSIONS` /
    :data:`SUPPORTED_MUJOCO_VERSIONS` and that every private name used here exists.
    """
    mjx_version, mujoco_version = _versions()
    if not mjx_version.startswith(SUPPORTED_MJX_VERSIONS) or not mujoco_version.startswith(SUPPORTED_MUJOCO_VERSIONS):
        raise RuntimeError(
            f"smdjax.sim.mjx_solver was written against mujoco-mjx {SUPPORTED_MJX_VERSIONS} / mujoco "
            f"{SUPPORTED_MUJOCO_VERSIONS}; found mujoco-mjx {mjx_version}, mujoco {mujoco_version}. "
            "Check mujoco/mjx/_src/solver.py::solve against smdjax/sim/mjx_solver.py::solve, then "
            "extend the supported versions."
        )
    from mujoco.mjx._src import forward as mjx_forward
    from mujoco.mjx._src import sensor as mjx_sensor
    from mujoco.mjx._src import solver as mjx_solver

    modules = {"solver": mjx_solver, "forward": mjx_forward, "sensor": mjx_sensor}
    missing = [f"{k}.{n}" for k, names in _REQUIRED_PRIVATE.items() for n in names if not hasattr(modules[k], n)]
    if missing:
        raise RuntimeError(f"mujoco-mjx {mjx_version} lacks private names used by smdjax: {missing}")


def _fixed_while(cond_fun, body_fun, init_val, max_iter: int):
    """``while_loop`` as a ``scan`` of ``max_iter`` steps that become no-ops once ``cond`` fails."""

    def one(carry, _):
        val, running = carry
        val = jax.lax.cond(running, body_fun, lambda v: v, val)
        return (val, running & cond_fun(val)), None

    (val, _), _ = jax.lax.scan(one, (init_val, cond_fun(init_val)), None, length=max_iter)
    return val


def solve(m, d, early_exit: bool = False):
    """Constraint forces by MJX's Newton/CG solver with a fixed iteration budget.

    Same algorithm as ``mujoco.mjx._src.solver.solve`` (warm start, line search, Newton or
    Polak-Ribiere CG updates), but the outer loop is a ``lax.scan`` of ``m.opt.iterations`` steps
    so reverse-mode AD works. ``early_exit=True`` keeps MJX's tolerance test (later iterations
    become no-ops, the result equals ``mjx.step``); ``False`` (default) always runs every
    iteration, which keeps the result a smooth function of the inputs: with the tolerance test the
    iteration count jumps between nearby inputs and gradients disagree with finite differences
    by a few percent.
    """
    import mujoco
    from mujoco.mjx._src import math as mjx_math
    from mujoco.mjx._src import solver as S
    from mujoco.mjx._src.types import DisableBit, SolverType

    def gradient_converged(ctx):
        # MJX's own gradient test (rescaled gradient norm below the tolerance)
        return S._rescale(m, d, mjx_math.norm(ctx.grad)) < m.opt.tolerance

    def cond(ctx):
        if not early_exit:
            return jnp.asarray(True)
        improvement = S._rescale(m, d, ctx.prev_cost - ctx.cost)
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient_converged(ctx)
        return ~done

    def iteration(ctx):
        ctx = S._linesearch(m, d, ctx)
        prev_grad, prev_mgrad = ctx.grad, ctx.Mgrad
        ctx = S._update_constraint(m, d, ctx)
        ctx = S._update_gradient(m, d, ctx)
        if m.opt.solver == SolverType.NEWTON:
            search = -ctx.Mgrad
        else:
            beta = jnp.dot(ctx.grad, ctx.Mgrad - prev_mgrad)
            beta = beta / jnp.maximum(mujoco.mjMINVAL, jnp.dot(prev_grad, prev_mgrad))
            search = -ctx.Mgrad + jnp.maximum(0, beta) * ctx.search
        return ctx.replace(search=search, solver_niter=ctx.solver_niter + 1)

    def body(ctx):
        # An iteration from a converged iterate (gradient_converged) is skipped. Its search
        # direction is ~0, and in float32 the backward pass of MJX's line search then overflows
        # (Newton steps -deriv_0 / deriv_1 with deriv_1 = mjMINVAL) and returns NaN gradients,
        # e.g. for every substep after a warm start reached the solution. Double `where`: the
        # skipped branch runs on a harmless unit direction so its (discarded) backward is finite.
        converged = gradient_converged(ctx)
        safe = ctx.replace(search=jnp.where(converged, jnp.ones_like(ctx.search), ctx.search))
        stepped = iteration(safe)
        return jax.tree_util.tree_map(lambda kept, new: jnp.where(converged, kept, new), ctx, stepped)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = S.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = S.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)

    ctx = S.Context.create(m, d)
    ctx = _fixed_while(cond, body, ctx, int(m.opt.iterations))
    return d.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc, "_impl.efc_force": ctx.efc_force})


def forward(m, d, early_exit: bool = False):
    """``mjx.forward`` (JAX implementation) with :func:`solve` as its constraint solver."""
    from mujoco.mjx._src import forward as F
    from mujoco.mjx._src import sensor

    d = F.fwd_position(m, d)
    d = sensor.sensor_pos(m, d)
    d = F.fwd_velocity(m, d)
    d = sensor.sensor_vel(m, d)
    d = F.fwd_actuation(m, d)
    d = F.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        return d.replace(qacc=d.qacc_smooth)
    d = solve(m, d, early_exit)
    return sensor.sensor_acc(m, d)


def step(m, d, early_exit: bool = False):
    """``mjx.step`` (JAX implementation; Euler or implicitfast) with the fixed-iteration solver."""
    from mujoco.mjx._src import forward as F
    from mujoco.mjx._src.types import IntegratorType

    d = forward(m, d, early_exit)
    if m.opt.integrator == IntegratorType.EULER:
        return F.euler(m, d)
    if m.opt.integrator == IntegratorType.IMPLICITFAST:
        return F.implicit(m, d)
    raise NotImplementedError(f"integrator {m.opt.integrator} is not supported by smdjax.sim.mjx_solver")
