"""Episodes per hour: the same instances run one by one and as one batched episode, in one process.

    python experiments/bench_episodes.py --quick                       # tiny racket, B=2, CPU: a few minutes
    python experiments/bench_episodes.py --batch 4 task=hanger         # the main job's config, 4 instances
    python experiments/bench_episodes.py --batch 16 optim.steps=10 --out outputs/bench_episodes/b16.json

The instances are task seeds ``--first-seed .. --first-seed + B - 1`` with the demonstration on
``demo.seed``; every other option is the main job's (``experiments/conf/config.yaml``, the same
dotted overrides). ``--quick`` applies the evaluation's quick settings (``quick_overrides`` and
``quick_task_config`` of ``experiments/conf/evaluate.yaml``) and a short initial deformation.
An untimed warm-up episode on another seed runs first (``--no-warmup`` skips it), then the
sequential episodes, then the batch (:func:`smdjax.batched.compare_with_sequential`). Outcomes are
the same when success, failure module and the final keypoint costs agree within
:data:`smdjax.batched.OUTCOME_TOLERANCE`. The last line reads::

    batched B=<n>: <x> episodes/h vs sequential <y> episodes/h (<r>x); same outcomes: True|False
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

CONF = Path(__file__).resolve().parent / "conf"
#: ``--quick``: an initial deformation of a few frames (the test suite's).
QUICK_TASK_CONFIG = {"initial_deformation": {"kind": "pinch_drag", "move_frames": 3, "settle_frames": 6}}


def parse_args(argv=None) -> tuple[argparse.Namespace, list[str]]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny settings on the CPU (a few minutes)")
    p.add_argument("--batch", type=int, default=None, help="instances B (default: 2 with --quick, else 4)")
    p.add_argument("--first-seed", type=int, default=1, help="first execution seed (development seeds < 1000)")
    p.add_argument("--no-warmup", action="store_true", help="skip the untimed warm-up episode")
    p.add_argument("--out", default=None, help="write the result as JSON here")
    args, overrides = p.parse_known_args(argv)
    if args.batch is None:
        args.batch = 2 if args.quick else 4
    if args.batch < 2:
        p.error(f"--batch must be >= 2 (a batch of one is the sequential episode), got {args.batch}")
    return args, overrides


def episode_configs(args, overrides: list[str]):
    """The B episode configs: the main job's config with ``overrides`` (and the quick settings)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from smdjax.evaluation import episode_base
    from smdjax.evaluation.methods import merge
    from smdjax.runner import validated_episode_config

    with initialize_config_dir(config_dir=str(CONF), version_base=None):
        cfg = compose("evaluate", overrides=[*overrides, f"quick={str(args.quick).lower()}"])
    base = episode_base(OmegaConf.to_container(cfg, resolve=True))
    if args.quick:
        base = merge(base, {"task_config": QUICK_TASK_CONFIG})
    seeds = range(args.first_seed, args.first_seed + args.batch)
    return [validated_episode_config(dict(base, seed=seed)) for seed in seeds]


def main(argv=None) -> dict:
    from smdjax.batched import compare_with_sequential

    args, overrides = parse_args(argv)
    configs = episode_configs(args, overrides)
    result = compare_with_sequential(configs, warmup=not args.no_warmup, progress=lambda s: print(f"... {s}"))
    result.update(machine=platform.node(), processor=platform.processor(), quick=args.quick, overrides=overrides)
    for row in result["rows"]:
        a, b = row["sequential"], row["batched"]
        print(
            f"seed {row['seed']}: sequential {a['success']}/{a['failure_module']}/c_pos {a['final_c_pos_m']}"
            f" | batched {b['success']}/{b['failure_module']}/c_pos {b['final_c_pos_m']}"
        )
    for line in result["differences"]:
        print(f"  differs: {line}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1, default=str))
    print(f"sequential {result['sequential_s']:.1f} s, batched {result['batched_s']:.1f} s for {args.batch} episodes")
    print(
        f"batched B={args.batch}: {result['batched_episodes_per_hour']:.1f} episodes/h vs sequential "
        f"{result['sequential_episodes_per_hour']:.1f} episodes/h ({result['speedup']:.2f}x); "
        f"same outcomes: {result['same_outcomes']}"
    )
    return result


if __name__ == "__main__":
    main()
