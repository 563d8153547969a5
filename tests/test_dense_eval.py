"""experiments/eval_dense.py in a reduced form: the committed held-out states, the table, the last
line, and the committed checkpoint against the xyz baseline on held-out racket bags."""

import re
import shutil

import numpy as np
import pytest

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
