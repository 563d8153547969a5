"""Every registered task honours the task contract (smdjax.tasks.base.Task) and has a typed config."""

import dataclasses

import pytest

from smdjax.errors import ConfigError
from smdjax.tasks import get_task, registered_tasks
from smdjax.tasks.base import Task


@pytest.mark.parametrize("name", registered_tasks())
def test_task_implements_every_hook(name):
    task = get_task(name)
    assert isinstance(task, Task) and task.name == name
    assert not getattr(type(task), "__abstractmethods__", set())
    for hook in (
        "build",
        "sample",
        "assemble",
        "demonstrate",
        "success",
        "deformable_frame",
        "agent_model",
        "grasp_particles",
        "lift_offset",
        "lift_targets",
        "default_lift_height",
        "rigid_primitive",
    ):
        assert callable(getattr(task, hook)), hook  # fmt: skip
    assert isinstance(task.extra_camera_views, dict) and isinstance(task.tool_starts_in_hand, bool)


@pytest.mark.parametrize("name", registered_tasks())
def test_typed_config_follows_the_defaults(name):
    task = get_task(name)
    cfg = task.typed_config({"cell_size": 0.07})
    assert dataclasses.is_dataclass(cfg) and cfg.cell_size == 0.07
    assert cfg.physics.friction == task.default_config()["physics"]["friction"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.cell_size = 1.0
    with pytest.raises(ConfigError, match="cell_sise"):
        task.typed_config({"cell_sise": 0.07})
