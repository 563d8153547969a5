"""Demonstration success over many seeds: ``python experiments/count_demos.py task=racket seeds=20``.

Writes ``outputs/demos-<task>.json`` (one record per seed: success, reason, metrics, the initial
deformation drawn) and prints the count; docs/tasks.md reports these counts.
"""

import time
from pathlib import Path

import hydra
from omegaconf import OmegaConf
from tqdm import tqdm


@hydra.main(config_path="conf", config_name="count_demos", version_base=None)
def main(cfg) -> None:
    from smdjax.io import write_json_atomic
    from smdjax.sim import get_backend
    from smdjax.tasks import demonstration_sweep
    from smdjax.validation import validate_task_config

    task_config = OmegaConf.to_container(cfg.task_config, resolve=True)
    validate_task_config(cfg.task, task_config)  # a bad option fails now, not after the first seed
    bar = tqdm(total=int(cfg.seeds), desc=f"{cfg.task} demonstrations")

    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"demos-{cfg.task}.json"
    done: list = []

    def progress(row):
        # written after every seed, so an interrupted sweep keeps what it measured
        done.append(row)
        write_json_atomic(path.with_suffix(".partial.json"), done)
        bar.update(1)
        bar.set_postfix_str(f"seed {row['seed']}: {'ok' if row['success'] else 'FAIL'}")

    t0 = time.perf_counter()
    rows = demonstration_sweep(
        cfg.task, range(int(cfg.first_seed), int(cfg.first_seed) + int(cfg.seeds)), get_backend(cfg.backend),
        task_config, progress,
    )  # fmt: skip
    bar.close()
    ok = sum(r["success"] for r in rows)
    record = {"task": cfg.task, "task_config": task_config, "successes": ok, "seeds": len(rows), "rows": rows}
    record["wall_time_s"] = time.perf_counter() - t0
    write_json_atomic(path, record)
    print(f"{cfg.task}: {ok}/{len(rows)} demonstrations succeed ({record['wall_time_s']:.0f} s); {path}")
    for r in rows:
        if not r["success"]:
            print(f"  seed {r['seed']}: {r['reason']}")


if __name__ == "__main__":
    main()
