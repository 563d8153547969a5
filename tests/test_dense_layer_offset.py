"""The layer-offset head: labels, network output, loss, and the placement of hidden keypoints."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from smdjax.scenes.cloth import make_pocket

from smdjax.dense import data, losses
from smdjax.dense import matching as M
from smdjax.dense import train as tr
from smdjax.dense.network import TINY_CONFIG, NetworkConfig, make_network

OFFSET_NET = dataclasses.replace(TINY_CONFIG, layer_offset=True, canonical_frame=False)


def test_labels_point_to_the_other_layer_at_the_same_template_uv():
    gap = 0.03
    mesh = make_pocket(0.30, 0.25, 7, 6, layer_gap=gap)
    off = data.other_layer_offsets(mesh, mesh.vertices)
    top = mesh.template[:, 2] > 0.75
    bottom = mesh.template[:, 2] < 0.25
    np.testing.assert_allclose(np.median(off[top, 2]), -gap, atol=1e-6)
    np.testing.assert_allclose(np.median(off[bottom, 2]), gap, atol=1e-6)
    lifted = mesh.vertices + np.where(top[:, None], [0.0, 0.0, 0.10], 0.0)  # top layer raised 10 cm
    np.testing.assert_allclose(np.median(data.other_layer_offsets(mesh, lifted)[top, 2]), -gap - 0.10, atol=1e-6)
    cfg = data.DataConfig(num_points=512, image_width=48, image_height=48)
    s = data.observe_state(mesh, mesh.vertices, np.random.default_rng(0), cfg, top_down=True)
    seen = s["mask"]
    assert s["layer_offset"].shape == (512, 3)
    assert np.median(s["layer_offset"][seen, 2]) == pytest.approx(-gap, abs=1e-4)  # seen from above: top layer
    assert np.all(s["layer_offset"][~seen] == 0)


def test_offsets_at_observed_points_are_the_labels_of_their_surface_points():
    gap = 0.03
    mesh = make_pocket(0.30, 0.25, 7, 6, layer_gap=gap)
    lifted = mesh.vertices + np.where((mesh.template[:, 2] > 0.75)[:, None], [0.02, 0.0, 0.10], 0.0)
    top = mesh.template[:, 2] > 0.75
    # points 1 mm above the raised top layer's vertices: their nearest surface points are those vertices
    off = data.other_layer_offsets_at(mesh, lifted, lifted[top] + [0.0, 0.0, 0.001])
    np.testing.assert_allclose(off, data.other_layer_offsets(mesh, lifted)[top], atol=1e-6)
    np.testing.assert_allclose(np.median(off, axis=0), [-0.02, 0.0, -gap - 0.10], atol=1e-6)


def test_network_returns_offsets_in_metres_only_with_the_head():
    points = jnp.asarray(np.random.default_rng(0).normal(size=(2, 64, 3)) * 0.1, jnp.float32)
    mask = jnp.ones((2, 64), bool).at[1, 40:].set(False)
    # Jitted: compiling the whole call costs a few seconds, eager op-by-op compilation about 20 s.
    emb, off = nnx.jit(lambda net, p, m: net(p, m, offsets=True))(make_network(OFFSET_NET), points, mask)
    assert emb.shape == (2, 64, OFFSET_NET.embed_dim) and off.shape == (2, 64, 3)
    assert float(jnp.abs(off[1, 40:]).max()) == 0.0
    plain = make_network(dataclasses.replace(TINY_CONFIG, canonical_frame=False))
    with pytest.raises(ValueError, match="layer_offset"):
        plain(points, mask, offsets=True)
    with pytest.raises(ValueError, match="canonical_frame"):
        NetworkConfig(layer_offset=True, canonical_frame=True)


def test_layer_offset_loss_hand_value():
    pred = jnp.zeros((1, 3, 3))
    true = jnp.asarray([[[0.0, 0.0, 0.02], [0.0, 0.04, 0.0], [9.0, 9.0, 9.0]]])
    mask = jnp.asarray([[True, True, False]])
    assert float(losses.layer_offset_loss(pred, true, mask, 0.02)) == pytest.approx(1.5, rel=1e-5)


def _two_layers(gap):
    """A seen top layer (a 9 x 9 grid at z = gap) and the keypoints of the bottom layer under it."""
    g = np.stack(np.meshgrid(np.linspace(0, 0.4, 9), np.linspace(0, 0.4, 9)), -1).reshape(-1, 2)
    top = np.concatenate([g, np.full((g.shape[0], 1), gap)], 1).astype(np.float32)
    return top, top[[10, 40, 70]] - np.float32([0, 0, gap])


def test_hidden_keypoints_follow_the_predicted_other_layer():
    top, kps = _two_layers(0.02)
    src_off = np.tile(np.float32([0, 0, -0.02]), (top.shape[0], 1))
    target = top + np.float32([0.1, 0.0, 0.3])  # the seen layer lifted 30 cm ...
    tgt_off = np.tile(np.float32([0, 0, -0.25]), (top.shape[0], 1))  # ... the other one 5 cm above the table
    identity = np.arange(top.shape[0])
    assert M.under_seen_layer(top, kps, src_off).all()
    assert not M.under_seen_layer(top, kps + np.float32([0, 0, 0.06]), src_off).any()  # above: a seen layer
    placed = M.place_hidden_by_layer_offset(top, kps, identity, np.ones(top.shape[0]), target, (src_off, tgt_off), 0.05)
    np.testing.assert_allclose(placed, kps + np.float32([0.1, 0.0, 0.3 + 0.02 - 0.25]), atol=1e-5)


def test_pooled_rule_follows_the_other_layer_and_outvotes_one_wrong_offset():
    top, kps = _two_layers(0.02)
    src_off = np.tile(np.float32([0, 0, -0.02]), (top.shape[0], 1))
    target = top + np.float32([0.1, 0.0, 0.3])
    tgt_off = np.tile(np.float32([0, 0, -0.25]), (top.shape[0], 1))
    identity, ones = np.arange(top.shape[0]), np.ones(top.shape[0])
    expected = kps + np.float32([0.1, 0.0, 0.3 + 0.02 - 0.25])
    pooled = M.place_hidden_by_pooled_layer_offset(top, kps, identity, ones, target, (src_off, tgt_off), 0.08)
    np.testing.assert_allclose(pooled, expected, atol=1e-5)
    # one target point predicts the other layer 20 cm off, under the first keypoint's anchor: the
    # single anchor interpolates it into the keypoint, the pooled median of the neighbourhood does not
    wrong = tgt_off.copy()
    wrong[10] = [0.0, 0.0, -0.45]
    pooled = M.place_hidden_by_pooled_layer_offset(top, kps, identity, ones, target, (src_off, wrong), 0.08)
    np.testing.assert_allclose(pooled, expected, atol=1e-5)
    single = M.place_hidden_by_layer_offset(top, kps, identity, ones, target, (src_off, wrong), 0.08)
    assert abs(single[0, 2] - expected[0, 2]) > 0.05
    none = M.place_hidden_by_pooled_layer_offset(top, kps[:0], identity, ones, target, (src_off, tgt_off), 0.08)
    assert none.shape == (0, 3)


def test_hidden_offset_rule_needs_the_head_and_runs_with_it():
    top, kps = _two_layers(0.02)
    plain = make_network(dataclasses.replace(TINY_CONFIG, canonical_frame=False))
    with pytest.raises(ValueError, match="layer-offset head"):
        M.transfer_keypoints(plain, top, kps, top, warn=False, hidden="offset")
    with pytest.raises(ValueError, match="hidden must be one of"):
        M.transfer_keypoints(plain, top, kps, top, warn=False, hidden="below")
    with pytest.raises(ValueError, match="hidden='offset_pooled' needs a model with a layer-offset head"):
        M.transfer_keypoints(plain, top, kps, top, warn=False, hidden="offset_pooled")
    for rule in ("offset", "offset_pooled"):
        res = M.transfer_keypoints(make_network(OFFSET_NET), top, kps, top, warn=False, hidden=rule)
        assert res.positions.shape == (3, 3) and np.all(np.isfinite(res.positions))


def test_known_hidden_keypoints_of_a_flat_bag_take_the_offset_rule():
    # the bottom layer 4 mm under the seen top: within the 1.5 cm distance test, so only a caller that
    # knows the source object (source_hidden) gets them placed on the other layer
    top, kps = _two_layers(0.004)
    net = make_network(OFFSET_NET)
    res = M.transfer_keypoints(net, top, kps, top, warn=False, hidden="offset")
    assert not res.hidden.any()
    res = M.transfer_keypoints(net, top, kps, top, warn=False, hidden="offset", source_hidden=[True, True, False])
    np.testing.assert_array_equal(res.hidden, [True, True, False])
    far = kps + np.float32([0, 0, -0.05])  # 5 cm under: hidden by the distance test whatever source_hidden says
    res = M.transfer_keypoints(net, top, far, top, warn=False, hidden="offset", source_hidden=[True, False, False])
    assert res.hidden.all()
    with pytest.raises(ValueError, match="source_hidden has 2 entries for 3 keypoints"):
        M.transfer_keypoints(net, top, kps, top, warn=False, hidden="offset", source_hidden=[True, False])


def test_offset_loss_enters_the_3d_stage_and_needs_labels():
    rng = np.random.default_rng(0)
    n = 48
    batch = {
        "points": rng.normal(size=(3, 2, n, 3)).astype(np.float32) * 0.1,
        "mask": np.ones((3, 2, n), bool),
        "template": rng.uniform(size=(3, 2, n, 3)).astype(np.float32),
        "skeleton_index": np.zeros((3, 2, data.MAX_SKELETON), np.int32),
        "skeleton_valid": np.zeros((3, 2, data.MAX_SKELETON), bool),
        "layer_offset": np.tile(np.float32([0, 0, -0.02]), (3, 2, n, 1)),
    }
    cfg = tr.LossConfig(num_queries=8, num_negatives=8, c2f_num_hard=4, offset_weight=1.0)
    model = make_network(OFFSET_NET)
    import jax

    # Jitted (the loss configuration static), as training calls it: eager op-by-op compilation is slow.
    loss = nnx.jit(tr.triplet_loss, static_argnames=("cfg", "planar", "with_c2f"))
    total, parts = loss(model, batch, jax.random.key(0), cfg=cfg, planar=False, with_c2f=True)
    assert float(parts["offset"]) > 0 and np.isfinite(float(total))
    off_cfg = dataclasses.replace(cfg, offset_weight=0.0)
    total0, _ = loss(model, batch, jax.random.key(0), cfg=off_cfg, planar=False, with_c2f=True)
    assert float(total) == pytest.approx(float(total0) + float(parts["offset"]), rel=1e-5)
    del batch["layer_offset"]
    with pytest.raises(ValueError, match="layer_offset labels"):
        loss(model, batch, jax.random.key(0), cfg=cfg, planar=False, with_c2f=True)


@pytest.mark.parametrize(("name", "rule", "hidden_from", "views"), [("sim_gpu_offset", "offset", "mesh", None),
                          ("sim_gpu_offset96", "offset_pooled", "layers", "episode")])  # fmt: skip
def test_shipped_offset_checkpoint_has_the_head_and_its_calibration_rule(name, rule, hidden_from, views):
    from smdjax.dense import checkpoint

    model = checkpoint.load_model(name)
    assert model.config.layer_offset
    cal = checkpoint.read_metadata(name)["metadata"]["calibration"]
    assert cal["hidden_rule"] == rule and cal["hidden_from"] == hidden_from and cal["yaw_views_deg"] == [-10, 0, 10]
    assert cal.get("views") == views  # recorded since the calibration has a views option
    cloud = np.random.default_rng(0).uniform(-0.2, 0.2, size=(300, 3)).astype(np.float32)
    (emb,), (off,) = M.embed_batch(model, [cloud], with_offsets=True)
    assert emb.shape == (300, model.config.embed_dim) and off.shape == (300, 3) and np.all(np.isfinite(off))


def test_yaw_views_average_turned_copies_and_turn_offsets_back():
    net = make_network(OFFSET_NET)
    cloud = np.random.default_rng(0).uniform(-0.2, 0.2, (300, 3)).astype(np.float32) * np.float32([1, 0.7, 0.1])
    plain_emb, plain_off = M.embed_batch(net, [cloud], with_offsets=True)
    one_emb, one_off = M.embed_batch(net, [cloud], with_offsets=True, yaw_views_deg=(0.0,))
    np.testing.assert_allclose(one_emb[0], plain_emb[0], atol=2e-3)
    np.testing.assert_allclose(one_off[0], plain_off[0], atol=2e-3)
    # (to float32 rounding: the copy is turned by 0 deg about its centroid)
    # a view turned by 10 deg is the turned cloud embedded as given; its offsets come back turned by -10 deg
    r = M._yaw_matrix(10.0)
    pivot = cloud.mean(0)
    turned = (cloud - pivot) @ r.T + pivot
    t_emb, t_off = M.embed_batch(net, [turned], with_offsets=True)
    v_emb, v_off = M.embed_batch(net, [cloud], with_offsets=True, yaw_views_deg=(10.0,))
    np.testing.assert_allclose(v_emb[0], t_emb[0], atol=2e-3)
    np.testing.assert_allclose(v_off[0], t_off[0] @ r, atol=2e-3)
    # several views: unit rows, one offset per point
    emb, off = M.embed_batch(net, [cloud, turned], with_offsets=True, yaw_views_deg=(-10.0, 0.0, 10.0))
    assert [e.shape for e in emb] == [(300, net.config.embed_dim)] * 2 and off[1].shape == (300, 3)
    np.testing.assert_allclose(np.linalg.norm(emb[0], axis=1), 1.0, atol=1e-5)
    normals = make_network(dataclasses.replace(TINY_CONFIG, canonical_frame=False, normal_features=True))
    with pytest.raises(ValueError, match="without normal_features"):
        M.embed_batch(normals, [cloud], yaw_views_deg=(0.0, 10.0))
