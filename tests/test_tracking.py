"""The closed loop's observer: registration of a belief to observed clouds, sphere fits, visibility,
and the random initial deformations it has to recover from."""

import dataclasses

import numpy as np
import pytest
from conftest import tiny_scene

from smdjax import observe, tracking
from smdjax.sim import get_backend
from smdjax.tasks import get_task
from smdjax.tasks.initial_state import apply_initial_deformation, deformation_options

# The prior floats this much above the true cloth [m].
OUT_OF_PLANE_SHIFT = 0.015
# Registration must remove at least this share of an out-of-plane error on the seen particles.
# Measured with the defaults (w_prior 0.2, chosen so a flat cloth does not slide in-plane): 15 -> 8.9 mm
# on this coarse pocket; a weaker prior (0.02) reaches 2.5 mm but slides the racket bag by 2-4 cm.
MIN_ERROR_REDUCTION = 0.3
# An exact prediction seen through noisy cameras must pass the innovation gate unchanged.
SPHERE_TOLERANCE = 0.002  # [m], sphere centres from 1 mm-noise surface points
NOISE_STD = 0.001  # [m]


def _camera_cloud(scene, q, noise=0.0, seed=0):
    cams = observe.cameras_from_config({"depth_noise_std": noise, "width": 128, "height": 96})
    pose = np.array([5.0, 5.0, 5.0, 0, 0, 0, 1.0])  # the rigid body far out of view
    obs = observe.observe(cams, observe.scene_meshes(scene, q, pose), rng=np.random.default_rng(seed))
    return cams, obs.object_cloud(observe.DEFORMABLE_ID).points


def test_exact_prediction_is_kept_by_the_innovation_gate():
    scene = tiny_scene(grasp=False)
    q = scene.initial_positions()
    _, pts = _camera_cloud(scene, q, noise=0.002)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    c = tracking.correct(q, pts, model)
    assert c.prediction_accepted
    np.testing.assert_array_equal(c.positions, q)
    ungated = tracking.correct(q, pts, model, tracking.TrackerConfig(innovation_gate=0.0))
    assert not ungated.prediction_accepted
    # fitting noise moves particles by about the noise level, not more
    assert np.linalg.norm(ungated.positions - q, axis=1).mean() < 0.004


def test_registration_removes_out_of_plane_error():
    scene = tiny_scene(grasp=False)
    truth = scene.initial_positions()
    prior = truth.copy()
    prior[:, 2] += OUT_OF_PLANE_SHIFT  # the whole cloth floats above where the cameras see it
    cams, pts = _camera_cloud(scene, truth)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    vis = tracking.visible_faces(cams, prior, model.faces)
    # judged on the particles the cameras see (the hidden layer follows only through edges and the prior)
    top = np.zeros(truth.shape[0], bool)
    top[model.faces[tracking.visible_faces(cams, truth, model.faces)].ravel()] = True
    c = tracking.correct(prior, pts, model, visible_faces=vis)
    before = np.linalg.norm(prior[top] - truth[top], axis=1).mean()
    after = np.linalg.norm(c.positions[top] - truth[top], axis=1).mean()
    assert not c.prediction_accepted
    assert after < (1 - MIN_ERROR_REDUCTION) * before, (before, after)
    assert c.energy_after < c.energy_before


def test_anchors_pull_particles():
    scene = tiny_scene(grasp=False)
    q = scene.initial_positions()
    _, pts = _camera_cloud(scene, q)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    target = q[[0]] + np.array([[0.0, 0.0, 0.01]])
    cfg = tracking.TrackerConfig(innovation_gate=0.0, w_anchor=10.0)
    c = tracking.correct(q, pts, model, cfg, anchors=np.array([0]), anchor_targets=target, anchor_weights=np.ones(1))
    free = tracking.correct(q, pts, model, dataclasses.replace(cfg, w_anchor=0.0))
    assert np.linalg.norm(c.positions[0] - target[0]) < np.linalg.norm(free.positions[0] - target[0])


def test_errors_are_clear():
    scene = tiny_scene(grasp=False)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    with pytest.raises(tracking.TrackingError, match="only 3 deformable points observed"):
        tracking.correct(scene.initial_positions(), np.zeros((3, 3)), model)
    with pytest.raises(ValueError, match="visible_faces must have shape"):
        tracking.correct(scene.initial_positions(), np.random.default_rng(0).normal(size=(50, 3)), model,
                         visible_faces=np.ones(3, bool))  # fmt: skip


def test_visible_faces_respect_occluders():
    scene = tiny_scene(grasp=False)
    q = scene.initial_positions()
    cams, _ = _camera_cloud(scene, q)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    seen = tracking.visible_faces(cams, q, model.faces)
    assert 0.2 < seen.mean() < 0.9  # the top layer, not the bottom one
    lo, hi = q.min(0) - 0.4, q.max(0) + 0.4
    lid = observe.SceneMesh(
        np.array([[lo[0], lo[1], 0.04], [hi[0], lo[1], 0.04], [hi[0], hi[1], 0.04], [lo[0], hi[1], 0.04]]),
        np.array([[0, 1, 2], [0, 2, 3]]),
        observe.RIGID_ID,
    )
    hidden = tracking.visible_faces(cams, q, model.faces, occluders=[lid])
    assert hidden.sum() == 0


def test_fit_loose_particles_recovers_sphere_centres():
    rng = np.random.default_rng(3)
    radius = 0.01
    centres = rng.uniform(-0.2, 0.2, (6, 3))
    directions = rng.normal(size=(6, 40, 3))
    directions[..., 2] = np.abs(directions[..., 2])  # only the upper caps are seen
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    pts = (centres[:, None] + radius * directions).reshape(-1, 3) + rng.normal(0, NOISE_STD, (240, 3))
    prior = centres + rng.uniform(-0.006, 0.006, centres.shape)
    prior[5] += 1.0  # this one is nowhere near its points: keeps the prediction
    fit, seen = tracking.fit_loose_particles(prior, pts, radius)
    assert seen[:5].all() and not seen[5]
    assert np.abs(fit[:5] - centres[:5]).max() < SPHERE_TOLERANCE
    np.testing.assert_array_equal(fit[5], prior[5])


def test_initial_deformation_is_seeded_and_validated():
    task = get_task("racket")
    tiny = {"cell_size": 0.1}
    inst = task.build(tiny, 0)
    backend = get_backend("newton")
    cfg = {"initial_deformation": {"kind": "pinch_drag", "move_frames": 4, "settle_frames": 6}}
    a = apply_initial_deformation(inst, backend, cfg)
    b = apply_initial_deformation(inst, backend, cfg)
    np.testing.assert_array_equal(a.scene.initial_particle_q, b.scene.initial_particle_q)
    assert a.extras["initial_deformation"]["mean_displacement_m"] > 0.003
    assert inst.scene.initial_particle_q is None  # input unchanged
    assert apply_initial_deformation(inst, backend, {"initial_deformation": {"kind": "none"}}) is inst
    with pytest.raises(ValueError, match="initial_deformation.kind must be one of"):
        deformation_options({"initial_deformation": {"kind": "shake"}})
    rollout = backend.make_rollout(a.scene, 1, 1)
    np.testing.assert_array_equal(np.asarray(rollout.initial_state().particle_q[0]), a.scene.initial_particle_q)


def _registration_args(scene, model, prior, pts, anchors, targets, weights):
    """The arguments of the compiled registration as :func:`tracking.correct` builds them, but with
    neither the anchors nor the mesh padded (all edges and particles real)."""
    import jax.numpy as jnp

    cap = tracking.TrackerConfig().max_points
    padded = np.zeros((cap, 3), np.float32)
    padded[: len(pts)] = pts
    mask = np.zeros(cap, np.float32)
    mask[: len(pts)] = 1.0
    return (
        jnp.asarray(prior, jnp.float32),
        jnp.asarray(padded),
        jnp.asarray(mask),
        jnp.zeros(model.faces.shape[0], jnp.float32),
        jnp.asarray(anchors, jnp.int32),
        jnp.asarray(targets, jnp.float32),
        jnp.asarray(weights, jnp.float32),
        (
            jnp.asarray(model.faces), jnp.asarray(model.edges), jnp.asarray(model.rest_lengths),
            jnp.ones(model.edges.shape[0], jnp.float32), jnp.ones(prior.shape[0], jnp.float32),
        ),
    )  # fmt: skip


def test_padded_anchors_and_mesh_give_the_unpadded_registration_and_compile_once():
    scene = tiny_scene(grasp=False)
    truth = scene.initial_positions()
    prior = truth.copy()
    prior[:, 2] += OUT_OF_PLANE_SHIFT
    _, pts = _camera_cloud(scene, truth)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    anchors = np.array([0, 3, 5])
    targets = truth[anchors] + 0.004
    weights = np.array([1.0, 0.5, 0.25], np.float32)
    cfg = tracking.TrackerConfig()
    c = tracking.correct(prior, pts, model, cfg, anchors=anchors, anchor_targets=targets, anchor_weights=weights)
    assert not c.prediction_accepted
    # the same registration with the anchors as given (3 rows, not padded to 8 zero-weight rows) and
    # the mesh as it is (not padded to the next multiple of tracking.MESH_BUCKET)
    q, e0, e1, _ = tracking._correct(
        *_registration_args(scene, model, prior, pts, anchors, targets, weights), cfg
    )  # fmt: skip
    np.testing.assert_allclose(c.positions, np.asarray(q), atol=1e-6)
    np.testing.assert_allclose([c.energy_before, c.energy_after], [float(e0), float(e1)], rtol=1e-5)
    # no anchors, 3 or 7 anchors and any cloud size share one compiled program
    assert [tracking.anchor_capacity(k) for k in (0, 1, 3, 8, 9)] == [8, 8, 8, 8, 16]
    size = tracking._correct._cache_size()
    for k, n in ((0, len(pts)), (7, len(pts) // 2)):
        tracking.correct(prior, pts[:n], model, cfg, anchors=anchors[:k] if k <= 3 else np.arange(k),
                         anchor_targets=truth[:k], anchor_weights=np.ones(k))  # fmt: skip
    assert tracking._correct._cache_size() == size


def test_innovation_gate_needs_no_iterations_and_matches_the_full_registration():
    scene = tiny_scene(grasp=False)
    q = scene.initial_positions()
    _, pts = _camera_cloud(scene, q, noise=0.002)
    model = tracking.ClothModel.from_cloth(scene.cloth)
    gated = tracking.correct(q, pts, model)
    ungated = tracking.correct(q, pts, model, tracking.TrackerConfig(innovation_gate=0.0))
    assert gated.prediction_accepted and not ungated.prediction_accepted
    # the gate's energy of the prediction is the registration's first iterate
    np.testing.assert_allclose(gated.energy_before, ungated.energy_before, rtol=1e-5)
    np.testing.assert_allclose(gated.prior_surface_distance_m, ungated.prior_surface_distance_m, rtol=1e-5)
    assert gated.energy_after == gated.energy_before


def _see(scene, cameras, q, pose, seed=0) -> dict:
    """The clouds the world's cameras would give the agent of the scene at ``q``."""
    obs = observe.observe(cameras, observe.scene_meshes(scene, q, pose), rng=np.random.default_rng(seed))
    return {"deformable": obs.object_cloud(observe.DEFORMABLE_ID).points, "loose": np.zeros((0, 3))}


def test_observer_records_time_per_part():
    scene = tiny_scene(grasp=False)
    q = scene.initial_positions()
    cams = observe.cameras_from_config({"depth_noise_std": 0.002, "width": 128, "height": 96})
    observer = tracking.Observer(scene, cams, tracking.TrackerConfig(dense="off"))
    pose = np.array([5.0, 5.0, 5.0, 0, 0, 0, 1.0])
    est, info = observer.estimate(q, _see(scene, cams, q, pose), pose)
    assert info["prediction_accepted"]
    np.testing.assert_array_equal(est, q)
    report = observer.timing_report()
    assert report["calls"] == {"registration": 1}  # w_model = 0: no visibility ray casts
    assert report["total"] == pytest.approx(report["registration"], abs=2e-3)


def test_rigid_mesh_is_the_first_scene_mesh():
    scene = tiny_scene(grasp=False)
    pose = np.array([0.1, -0.2, 0.3, 0.0, 0.0, np.sin(0.4), np.cos(0.4)])
    first = observe.scene_meshes(scene, scene.initial_positions(), pose)[0]
    mesh = observe.rigid_mesh(scene, pose)
    np.testing.assert_array_equal(mesh.vertices, first.vertices)
    np.testing.assert_array_equal(mesh.faces, first.faces)
    assert mesh.object_id == observe.RIGID_ID


def test_dense_report_runs_in_the_background_and_equals_the_synchronous_tracker():
    from smdjax.dense import KeypointTracker, load_model

    scene = tiny_scene(grasp=False)
    q = scene.initial_positions()
    cams = observe.cameras_from_config({"depth_noise_std": 0.002, "width": 128, "height": 96})
    observer = tracking.Observer(scene, cams, tracking.TrackerConfig(dense="report"))
    pose = np.array([5.0, 5.0, 5.0, 0, 0, 0, 1.0])
    keypoints = np.arange(0, scene.cloth.num_particles, 7)[:4]
    first = _see(scene, cams, q, pose)
    observer.start_dense(first, keypoints, q)
    moved = q + np.array([0.01, 0.0, 0.0], np.float32)
    second = _see(scene, cams, moved, pose)
    _, info = observer.estimate(moved, second, pose)
    pending = info["dense_pending"]
    observer.finish()
    got = pending.result()
    ref = KeypointTracker(load_model(), first["deformable"], q[keypoints])(second["deformable"])
    np.testing.assert_allclose(got["dense_positions"], ref.positions, atol=1e-6)
    assert got["dense_low_confidence"] == int(ref.low_confidence.sum())
    report = observer.timing_report()
    assert set(report["background"]) == {"dense_load", "dense_embed"} and "dense_wait" in report
    assert report["total"] == pytest.approx(
        sum(v for k, v in report.items() if k not in ("total", "calls", "background")), abs=5e-3
    )
