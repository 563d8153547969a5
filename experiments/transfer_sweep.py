"""One-shot transfer: one demonstration, executed on N novel instances of a task.

    python experiments/transfer_sweep.py task=racket instances=10
    python experiments/transfer_sweep.py task=hanger instances=10 first_seed=1 demo.seed=0

Each instance runs the main job's episode (``experiments/conf/config.yaml``; the same overrides
apply) with ``seed=<instance>`` and ``demo.seed`` fixed. Writes
``outputs/transfer-<task>-demo<demo seed>/instance-<seed>.json`` as soon as an instance finishes
(atomically; a rerun skips the instances already there and runs again any it cannot read) and
``summary.json`` (success count, failure modules, one row per instance);
``smdjax.tasks.transfer_sweep`` does the work (docs/results.md reports ``experiments/evaluate.py``).
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm


@hydra.main(config_path="conf", config_name="transfer_sweep", version_base=None)
def main(cfg: DictConfig) -> None:
    from smdjax.runner import validated_episode_config
    from smdjax.tasks import transfer_sweep

    base = OmegaConf.to_container(cfg, resolve=True)
    config = validated_episode_config(base)  # every option checked before the first instance
    seeds = range(int(cfg.first_seed), int(cfg.first_seed) + int(cfg.instances))
    out = Path(cfg.sweep_dir or Path(cfg.output_dir) / f"transfer-{config.task}-demo{config.demo_seed}")
    bar = tqdm(total=len(seeds), desc=f"{config.task} transfer (demo seed {config.demo_seed})")
    ok = 0

    def progress(row, resumed):
        nonlocal ok
        ok += bool(row["success"])
        bar.update(1)
        state = "ok" if row["success"] else f"FAIL ({row['failure_module']})"
        bar.set_postfix_str(f"seed {row['seed']}: {state}{' (stored)' if resumed else ''}; {ok} ok")

    t0 = time.perf_counter()
    result = transfer_sweep(config, seeds, out, progress)
    bar.close()
    print(
        f"{config.task}: {result['successes']}/{result['ran']} novel instances succeed "
        f"(demo seed {config.demo_seed}, {time.perf_counter() - t0:.0f} s this run); {out / 'summary.json'}"
    )
    for path in result["rerun_unreadable"]:
        print(f"  {path} could not be read and was run again")
    for r in result["rows"]:
        if not r["success"]:
            print(f"  seed {r['seed']}: {r['failure_module']}: {r['reason']}")
        if r.get("skipped_gradient_steps"):
            print(f"  seed {r['seed']}: {r['skipped_gradient_steps']} optimiser updates skipped (non-finite gradients)")


if __name__ == "__main__":
    main()
