"""The paper's experiments: methods x tasks x instances (smdjax.evaluation).

    python experiments/evaluate.py task=racket episodes=1 quick=true output_dir=outputs/eval-quick
    python experiments/evaluate.py task=hanger eval.methods=[ours,sampling] episodes=20 eval.workers=2
    python experiments/evaluate.py suite=paper          # rewrites the generated tables in docs/results.md

Writes <output_dir>/episodes/<task>/<method>/seed-<seed>.json as each episode finishes (a rerun resumes),
results.json, tables.md, success_rates.png and gifs/. Each task's episodes use that task's defaults
(conf/task/<task>.yaml), so the config is composed once per task of the suite.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf


@hydra.main(config_path="conf", config_name="evaluate", version_base=None)
def main(cfg: DictConfig) -> None:
    from smdjax.evaluation import evaluate_from_config, parse_methods, suite_cells

    config = OmegaConf.to_container(cfg, resolve=True)
    overrides = [o for o in HydraConfig.get().overrides.task if not o.lstrip("+~").startswith("task=")]
    tasks = suite_cells(config, parse_methods(config["methods"]))
    task_configs = {
        t: OmegaConf.to_container(hydra.compose("evaluate", overrides=[*overrides, f"task={t}"]), resolve=True)
        for t in tasks
    }
    results = evaluate_from_config(config, task_configs)
    for m in results["methods"].values():
        lo, hi = m["ci95"]
        print(f"{m['label']:>24}: {m['successes']}/{m['episodes']} (95% {lo:.2f}-{hi:.2f}) {m['failure_modules']}")
    print(f"results: {cfg.output_dir}/results.json, tables: {cfg.output_dir}/tables.md")


if __name__ == "__main__":
    main()
