"""Evaluate the dense model stages against the xyz baseline; writes JSON and a markdown table.

    python experiments/eval_dense.py --config-name eval [key=value ...]

Thin entry point: parses the Hydra config and calls :func:`smdjax.dense.evaluate.evaluate_run`.
"""

import hydra
from omegaconf import DictConfig, OmegaConf

from smdjax.dense.evaluate import evaluate_run


@hydra.main(config_path="conf/dense", config_name="eval", version_base=None)
def main(cfg: DictConfig) -> None:
    evaluate_run(**OmegaConf.to_container(cfg, resolve=True))


if __name__ == "__main__":
    main()
