"""experiments/eval_dense.py in a reduced form: the committed held-out states, the table, the last
line, and the committed checkpoint against the xyz baseline on held-out racket bags."""

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from smdjax.dense import keypoint_eval as K


def test_committed_eval_states_load_and_are_checksummed(tmp_path):
    st = K.load_eval_states("peanuts", 10000)
    assert st["q"].ndim == 3 and st["q"].shape[0] == st["rigid_pose"].shape[0] >= 8
    assert np.all(np.isfinite(st["q"]))
    copy = tmp_path / "eval_states"
    shutil.copytree(K.EVAL_STATES_DIR, copy)
    with open(copy / "peanuts-10000.npz", "r+b") as f:
        f.seek(100)
        f.write(b"corrupt")
    with pytest.raises(ValueError, match="corrupt"):
        K.load_eval_states("peanuts", 10000, copy, verify_only=True)


def test_reduced_eval_prints_the_table_and_the_last_line(capsys, tmp_path):
    rec = K.run(tasks=("racket",), seeds=(10000,), max_states=3, output=tmp_path / "e.json", progress=False)
    lines = capsys.readouterr().out.strip().splitlines()
    assert re.fullmatch(r"worst family within 5% of the diagonal: \d\.\d\d \(racket bag\)", lines[-1])
    row = rec["summary"]["racket"]
    assert row["deformable_keypoints"] == 3 * 40 and row["rigid_keypoints"] == K.RIGID_KEYPOINTS
    model5, xyz5 = row["deformable"]["model"][1], row["deformable"]["xyz"][1]
    assert model5 > xyz5 + 0.1, row  # the dense model beats nearest-neighbour xyz on held-out bags
    assert row["rigid"]["registration"][2] > 0.9, row  # tool keypoints within 10% of the diagonal
    assert (tmp_path / "e.json").is_file()
    lo, hi = row["deformable_interval_5"]
    assert lo <= model5 <= hi, row
    # the per-kind table: max_states=3 of 16 picks the first, a middle and the last state (3 kinds)
    kinds = rec["kinds"]["racket"]
    assert sum(v["keypoints"] for v in kinds.values()) == 3 * 40 and len(kinds) == 3
    assert all(0.0 <= v["model"] <= 1.0 for v in kinds.values())
    assert any(line.startswith("| racket bag | ") and line.count(" / ") == 2 * 3 for line in lines)


def test_keypoint_truth_is_the_template_point_on_meshes_of_any_resolution():
    """The truth of a demonstration keypoint on a target is the target's surface point at the
    keypoint's template coordinates (the target's own k-th skeleton vertex lies elsewhere when its
    mesh resolution differs); on a mesh of the same resolution it is that vertex."""
    from smdjax.scenes.cloth import make_pocket

    from smdjax.scoring import surface_positions, template_surface_points

    demo = make_pocket(0.30, 0.25, 7, 6, skeleton_shape=(5, 4))
    target = make_pocket(0.30, 0.265, 8, 7, skeleton_shape=(5, 4))
    coords = demo.template[demo.skeleton]
    tris, barys = template_surface_points(target.template, target.faces, coords, coords[:, 2])
    np.testing.assert_allclose(surface_positions(target.template, target.faces, tris, barys), coords, atol=1e-9)
    own = target.vertices[target.skeleton]
    assert np.linalg.norm(surface_positions(target.vertices, target.faces, tris, barys) - own, axis=1).max() > 0.02
    tris, barys = template_surface_points(demo.template, demo.faces, coords, coords[:, 2])
    np.testing.assert_allclose(surface_positions(demo.vertices, demo.faces, tris, barys), demo.vertices[demo.skeleton],
                               atol=1e-9)  # fmt: skip


def test_held_out_truth_uses_template_coordinates_for_the_peanuts_bag_of_another_resolution():
    """Peanuts seed 10001 is meshed 8 x 7 (seed 0: 7 x 6): the measured case of the fix."""
    from smdjax.tasks import get_task

    demo, novel = get_task("peanuts").build({}, 0), get_task("peanuts").build({}, 10001)
    assert novel.scene.cloth.num_particles != demo.scene.cloth.num_particles
    q_demo, q = demo.scene.initial_positions(), novel.scene.initial_positions()
    truth = K.skeleton_counterparts(demo, novel)(q[: novel.scene.cloth.num_particles])
    own = q[np.asarray(novel.deformable_skeleton)]
    assert np.median(np.linalg.norm(truth - own, axis=1)) > 0.015
    # the episode scoring's truth for points on the demonstration's skeleton vertices is the same
    from smdjax.scoring import surface_positions, template_counterparts

    skeleton = np.asarray(demo.deformable_skeleton)
    layers = np.asarray(demo.deformable_template)[skeleton, 2]
    tris, barys = template_counterparts(demo, q_demo[: demo.scene.cloth.num_particles], novel, q_demo[skeleton], layers)
    scored = surface_positions(q[: novel.scene.cloth.num_particles], novel.scene.cloth.faces, tris, barys)
    np.testing.assert_allclose(truth, scored, atol=1e-6)
    same = get_task("peanuts").build({}, 10000)
    q_same = same.scene.initial_positions()
    truth = K.skeleton_counterparts(demo, same)(q_same[: same.scene.cloth.num_particles])
    np.testing.assert_allclose(truth, q_same[np.asarray(same.deformable_skeleton)], atol=1e-6)


def test_state_bootstrap_interval_resamples_states_not_keypoints():
    # 10 states of 40 keypoints, each state all right or all wrong: the states are the evidence
    state = np.repeat(np.arange(10), 40)
    ok = np.repeat(np.arange(10) < 7, 40)
    lo, hi = K.state_bootstrap_interval(ok, state)
    assert lo < 0.7 < hi
    assert hi - lo > 0.35  # about +-0.28 for 7 of 10; a binomial over 400 keypoints would give +-0.045
    # every state at the same share: no spread from resampling states
    ok = np.tile(np.arange(40) < 30, 10)
    assert K.state_bootstrap_interval(ok, state) == pytest.approx([0.75, 0.75])
    # deterministic for the same inputs
    assert K.state_bootstrap_interval(ok, state) == K.state_bootstrap_interval(ok, state)


def test_eval_sees_the_episode_cameras_and_rejects_bad_options():
    from smdjax.pipeline import EpisodeConfig, camera_config
    from smdjax.tasks import get_task

    for task in ("racket", "peanuts", "hanger"):
        names = [c.name for c in K.eval_cameras(task, "episode")]
        assert names == ["front", "side", *get_task(task).extra_camera_views]
        assert names == [c.name for c in camera_config(EpisodeConfig(task=task))]
    assert [c.name for c in K.eval_cameras("racket", "default")] == ["front", "side"]
    with pytest.raises(ValueError, match="views must be one of"):
        K.eval_cameras("racket", "top")
    with pytest.raises(ValueError, match="views must be one of"):
        K.run(tasks=("racket",), seeds=(10000,), views="top", progress=False)
    with pytest.raises(ValueError, match="voxel must be 'auto' or an edge >= 0"):
        K.run(tasks=("racket",), seeds=(10000,), voxel=-0.01, progress=False)
    with pytest.raises(ValueError, match="hidden must be 'auto' or one of"):
        K.run(tasks=("racket",), seeds=(10000,), hidden="nearest", progress=False)


def test_auto_options_come_from_the_checkpoints_calibration(tmp_path):
    from smdjax.dense import checkpoint

    best = checkpoint.read_metadata(K.BEST_CHECKPOINT)["metadata"]["calibration"]
    auto = dict(hidden="auto", hidden_from="auto", yaw_views_deg="auto", voxel="auto")
    got = K.resolve_auto_options(K.BEST_CHECKPOINT, **auto)
    assert got == {"hidden": best["hidden_rule"], "hidden_from": best["hidden_from"],
                   "yaw_views_deg": best["yaw_views_deg"], "voxel": best["voxel"]}  # fmt: skip
    # given values pass through; a checkpoint without a calibration record falls back to the agent's rule
    assert K.resolve_auto_options(K.BEST_CHECKPOINT, hidden="surface", voxel="auto")["hidden"] == "surface"
    # the command's defaults are the function's
    conf = OmegaConf.load(Path(__file__).parents[1] / "experiments/conf/dense/eval.yaml")
    assert conf["checkpoint"] == K.BEST_CHECKPOINT
    assert all(conf[k] == "auto" for k in auto)
    plain = tmp_path / "plain"
    shutil.copytree(checkpoint.DEFAULT_CHECKPOINT, plain)
    meta = json.loads((plain / checkpoint.META_FILE).read_text())
    meta["metadata"].pop("calibration", None)
    (plain / checkpoint.META_FILE).write_text(json.dumps(meta))
    assert K.resolve_auto_options(plain, **auto) == {"hidden": "surface", "hidden_from": "cloud",
                                                     "yaw_views_deg": (), "voxel": 0.0}  # fmt: skip
    with pytest.raises(ValueError, match="cannot be 'auto'"):
        K.resolve_auto_options(plain, views="auto")


def test_checkpoints_resolve_by_folder_or_packaged_name(tmp_path):
    from smdjax.dense import checkpoint

    assert checkpoint.resolve_checkpoint(None) == checkpoint.DEFAULT_CHECKPOINT
    assert checkpoint.resolve_checkpoint("default") == checkpoint.DEFAULT_CHECKPOINT
    assert {"default", K.BEST_CHECKPOINT} <= set(checkpoint.packaged_checkpoints())
    assert checkpoint.resolve_checkpoint(K.BEST_CHECKPOINT) == checkpoint.PACKAGED_CHECKPOINTS / K.BEST_CHECKPOINT
    assert checkpoint.resolve_checkpoint(tmp_path) == tmp_path
    with pytest.raises(checkpoint.CheckpointError, match="packaged: .*" + K.BEST_CHECKPOINT):
        checkpoint.resolve_checkpoint("sim_gpu_offset1000")
    with pytest.raises(checkpoint.CheckpointError, match="packaged"):
        K.run(checkpoint="sim_gpu_offset1000", tasks=("racket",), seeds=(10000,), progress=False)


def test_the_demonstration_is_observed_once_for_every_evaluation():
    cfg = K.KeypointEvalConfig(tasks=("peanuts",), hidden_from="mesh", voxel=0.015)
    shown = K.observe_demonstration("peanuts", cfg, np.random.default_rng(0))
    assert shown.cloud.shape[1] == 3 and shown.tool.shape[1] == 3
    assert shown.keypoints.shape == (shown.under.shape[0], 3) and shown.under.any()
    assert shown.cloud_layers.shape == shown.cloud.shape[:1] and set(np.unique(shown.cloud_layers)) == {0.0, 1.0}
    np.testing.assert_array_equal(shown.source_hidden, shown.under)
    unfiltered = K.observe_demonstration("peanuts", dataclasses.replace(cfg, voxel=0.0), np.random.default_rng(0))
    assert unfiltered.source_hidden is not None and unfiltered.cloud.shape[0] > shown.cloud.shape[0]
    by_cloud = K.observe_demonstration(
        "peanuts", dataclasses.replace(cfg, hidden_from="cloud"), np.random.default_rng(0)
    )
    assert by_cloud.source_hidden is None
    np.testing.assert_array_equal(by_cloud.cloud, shown.cloud)  # same draws, same filter
    by_layers = K.observe_demonstration(
        "peanuts", dataclasses.replace(cfg, hidden_from="layers"), np.random.default_rng(0)
    )
    extra = by_layers.source_hidden & ~by_layers.under
    assert np.all(by_layers.source_hidden[by_layers.under]) and extra.any()
    # the bottom layer's keypoints at the open edge, where the cameras see the top layer's edge
    template = np.asarray(by_layers.instance.deformable_template)[np.asarray(by_layers.instance.deformable_skeleton)]
    assert np.all(template[extra, 2] == 0.0) and np.all(template[extra, 0] > 0.9)
