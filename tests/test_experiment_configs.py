"""Every command-line entry point's Hydra config accepts ``task=<name>`` for every registered task.

``task`` is a config group (experiments/conf/task/); a config that keeps a plain ``task:`` key
instead rejects ``task=peanuts`` ("Could not override 'task'"), which once broke
``experiments/count_demos.py``. Composition only: nothing runs.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from smdjax.tasks import registered_tasks

CONF = Path(__file__).resolve().parents[1] / "experiments" / "conf"
ENTRY_CONFIGS = ["config", "count_demos", "transfer_sweep", "eval_transfer", "evaluate"]


@pytest.mark.parametrize("config_name", ENTRY_CONFIGS)
def test_every_task_can_be_selected(config_name):
    assert (CONF / f"{config_name}.yaml").is_file()
    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        assert compose(config_name=config_name).task == "racket"  # the default
        for name in registered_tasks():
            assert compose(config_name=config_name, overrides=[f"task={name}"]).task == name
