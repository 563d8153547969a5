"""Dense keypoint transfer to held-out shapes in simulated deformed states (the dense model's figure).

    python experiments/eval_dense.py [checkpoint=DIR] [seeds=[10000,10001]] [max_states=4]

Prints a per-family table (share of the skeleton keypoints and of the tool keypoints within
2.5 / 5 / 10% of the diagonal, the xyz baseline beside each), the confidence reliability table,
and as its last line ``worst family within 5% of the diagonal: 0.NN (<family>)``. Thin entry
point: :func:`smdjax.dense.keypoint_eval.run`. The evaluation of a training run's own test sets
is ``python experiments/eval_dense.py --config-name eval_run``.
"""

import hydra
from omegaconf import DictConfig, OmegaConf


@hydra.main(config_path="conf/dense", config_name="eval", version_base=None)
def main(cfg: DictConfig) -> None:
    cfg = OmegaConf.to_container(cfg, resolve=True)
    if cfg.pop("mode", "keypoints") == "run":
        from smdjax.dense.evaluate import evaluate_run

        evaluate_run(**cfg)
    else:
        from smdjax.dense.keypoint_eval import run

        run(**cfg)


if __name__ == "__main__":
    main()
