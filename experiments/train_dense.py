"""Train the dense correspondence model: planar teacher -> distilled 3D student -> fine-tuned.

    python experiments/train_dense.py --config-name train [key=value ...]

Thin entry point: parses the Hydra config and calls :func:`smdjax.dense.train.train_from_config`.
"""

import hydra
from omegaconf import DictConfig, OmegaConf

from smdjax.dense.train import train_from_config


@hydra.main(config_path="conf/dense", config_name="train", version_base=None)
def main(cfg: DictConfig) -> None:
    train_from_config(OmegaConf.to_container(cfg, resolve=True))


if __name__ == "__main__":
    main()
