"""Main job: one episode of a task (demonstration -> C_sparse -> plan -> execute -> success).

    python experiments/optimize.py task=racket
    python experiments/optimize.py task=racket optim.steps=30 seed=3

Writes outputs/<task>-<time>/summary.json, keypoints_and_loss.png and rollout.gif.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from smdjax.runner import run_from_config


@hydra.main(config_path="conf", config_name="config", version_base=None)
def main(cfg: DictConfig) -> None:
    run_from_config(cfg)


if __name__ == "__main__":
    main()
