"""``robocritic critic pairs``: build the paper's pair sets from labelled rollouts and print the counts
table per task (#succ, #fail, #S-S, #S-F before balancing, as the paper's appendix) and the set sizes."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.common.settings import Settings


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", default="data/rollouts", help="EpisodeStore folder of labelled rollouts")
    p.add_argument("--tasks", nargs="*", default=None, help="training tasks (others become unseen-task sets)")
    p.add_argument("--ratio", type=float, default=1.0, help="#S-S : #S-F after balancing (<=0: off)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="also write the table and set sizes as JSON here")


def run(args: argparse.Namespace, settings: Settings | None = None) -> int:
    from services.critic.training.pairs import format_counts
    from services.critic.training.splits import PairConfig, build_critic_data
    from services.episodes.store import EpisodeStore

    try:
        store = EpisodeStore(args.episodes)
    except FileNotFoundError:
        print(f"critic pairs: no episode folder at {args.episodes} (--episodes)", file=sys.stderr)
        return 2
    if len(store) == 0:
        print(f"critic pairs: no episodes in {args.episodes} (--episodes)", file=sys.stderr)
        return 2
    cfg = PairConfig(
        tasks=tuple(args.tasks) if args.tasks else None,
        seed=args.seed,
        ss_sf_ratio=args.ratio if args.ratio > 0 else None,
    )
    data = build_critic_data(store, cfg)
    sizes = {k: len(v) for k, v in data.sets.items()}
    print(format_counts(data.counts))
    print(json.dumps(sizes))
    if args.out:
        Path(args.out).write_text(
            json.dumps({"counts": data.counts, "sets": sizes, "config": cfg.to_dict()}, indent=1) + "\n"
        )
    return 0
