"""``robocritic worldmodel train --backend framepred``: train the frame predictor on branch episodes.

The IC split follows the critic's rules (``services/critic/splits.py``) and keeps the split named by
``--split-from`` (default: the ``--init`` model's, else the configured critic's), so the initial
conditions the critic is tested on are held out of the world model's training too, and its evaluation
(``robocritic worldmodel eval``) scores both on starts neither has seen; a fine-tune on a grown store
never moves an IC its initial model was tested on into training, nor the reverse. The steering
evaluation's ICs are never collected here.
Re-running with the same ``--out`` resumes from its ``train_state/`` (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
import time
from pathlib import Path
from typing import Any

SHARED_DEFAULTS = {"steps": 20000, "batch_size": 32, "log_every": 25, "save_every": 250}


def add_arguments(g: argparse._ArgumentGroup) -> None:
    g.add_argument(
        "--tasks", nargs="*", default=None, help="tasks to train on (default: every task in --data)"
    )
    g.add_argument(
        "--split-from",
        default=None,
        help="a folder (critic or world model) whose IC split is kept (default: --init's, else critic.path)",
    )
    g.add_argument("--objective", choices=("regression", "flow"), default="regression")
    g.add_argument("--flow-steps", type=int, default=4, help="Euler steps at inference (flow objective)")
    g.add_argument("--resolution", type=int, default=64, help="per-view size the model predicts at")
    g.add_argument("--widths", default="32,64,128", help="U-Net widths per level")
    g.add_argument("--cond-dim", type=int, default=256)
    g.add_argument("--change-weight", type=float, default=4.0, help="extra L1 weight where the frame changes")
    g.add_argument("--grad-weight", type=float, default=1.0, help="weight of the image-gradient L1")
    g.add_argument(
        "--critic",
        default=None,
        help="a compact critic (or ensemble) to distil through (critic_loss.py; default: none)",
    )
    g.add_argument("--critic-weight", type=float, default=1.0, help="with --critic: the pair term's weight")
    g.add_argument(
        "--critic-feature-weight", type=float, default=0.0, help="with --critic: the encoder-feature term's"
    )
    g.add_argument(
        "--init",
        default=None,
        help="a trained frame predictor to start from (its architecture, tasks and normalisers are kept)",
    )
    g.add_argument("--lr", type=float, default=1e-3)
    g.add_argument(
        "--max-minutes", type=float, default=0.0, help="stop (and end the schedule) after this long"
    )
    g.add_argument("--eval-every", type=int, default=250)
    g.add_argument("--threads", type=int, default=0, help="torch threads (0: leave as set)")
    g.add_argument("--fresh", action="store_true", help="discard --out's train_state/ and start over")


def _split(store: Any, episodes: list[int], split_from: str | None) -> Any:
    from services.critic.training.splits import read_split, split_ics

    keep = read_split(split_from) if split_from else None
    return split_ics(store, episodes, keep=keep)


def _split_source(args: argparse.Namespace, settings: Any) -> str | None:
    from services.critic.training.splits import SPLIT_FILE

    if args.split_from is not None:
        return str(args.split_from)
    if args.init and (Path(args.init) / SPLIT_FILE).is_file():
        return str(args.init)
    return str(settings.critic.path) if settings.critic.path else None


def run(args: argparse.Namespace, settings: Any) -> int:
    import torch

    from services.critic.training.splits import SPLIT_FILE
    from services.episodes.store import EpisodeStore
    from services.worldmodel.framepred.checkpoint import load_model
    from services.worldmodel.framepred.config import FramePredConfig
    from services.worldmodel.framepred.critic_loss import CriticTeacher
    from services.worldmodel.framepred.data import branch_episodes, load_samples
    from services.worldmodel.framepred.model import FramePredNet
    from services.worldmodel.framepred.training import STATE_DIR, Trainer, TrainOptions, fit_normalisers

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    if args.fresh and out.exists():
        shutil.rmtree(out)
    try:
        store = EpisodeStore(args.data)
    except (FileNotFoundError, ValueError) as exc:
        print(f"robocritic worldmodel train: {exc}", file=sys.stderr)
        return 2
    tasks = tuple(args.tasks or sorted({m.task for m in store if m.kind == "branch"}))
    eps = branch_episodes(store, tasks=tasks)
    if not eps:
        print(
            f"robocritic worldmodel train: no branch episodes of {list(tasks)} in {args.data} "
            "(robocritic collect --branch)",
            file=sys.stderr,
        )
        return 2
    split = _split(store, eps, _split_source(args, settings))
    init = None
    if args.init:
        try:
            init = load_model(args.init)
        except (FileNotFoundError, ValueError, RuntimeError) as exc:
            print(f"robocritic worldmodel train: --init {args.init}: {exc}", file=sys.stderr)
            return 2
        missing = sorted(set(tasks) - set(init.cfg.tasks))
        if missing:
            print(
                f"robocritic worldmodel train: --init {args.init} knows {list(init.cfg.tasks)}, not {missing}",
                file=sys.stderr,
            )
            return 2
        tasks = init.cfg.tasks
    arch = (
        init.cfg.to_dict()
        if init is not None
        else dict(
            tasks=tasks,
            camera=store[eps[0]].meta.get("camera", settings.worldmodel.camera),
            out_size=int(store.read_array(eps[0], "frames").shape[1]),
            resolution=args.resolution,
            widths=tuple(int(w) for w in args.widths.split(",")),
            cond_dim=args.cond_dim,
            objective=args.objective,
            flow_steps=args.flow_steps,
            horizon=int(store.read_array(eps[0], "actions").shape[0]),
        )
    )
    cfg = FramePredConfig.from_dict(
        {
            **arch,
            "change_weight": args.change_weight,
            "grad_weight": args.grad_weight,
            "critic_weight": args.critic_weight if args.critic else 0.0,
            "critic_feature_weight": args.critic_feature_weight if args.critic else 0.0,
            "steer_samples": 0,  # measured per model in the loop (docs/framepred.md), never inherited
            "extra": {
                "data": str(args.data),
                "init": args.init,
                "critic": args.critic,
                "command": "robocritic " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
            },
        }
    )
    teacher = None
    if args.critic:
        try:
            teacher = CriticTeacher(args.critic, cfg.tasks, cfg.views, cfg.out_size)
        except (FileNotFoundError, ValueError) as exc:
            print(f"robocritic worldmodel train: --critic {args.critic}: {exc}", file=sys.stderr)
            return 2
    side = {i: split.of(store[i].task, store[i].ic) for i in eps}
    load = dict(tasks=tasks, resolution=cfg.resolution, horizon=cfg.horizon, state_steps=cfg.state_steps)
    train, _ = load_samples(store, [i for i in eps if side[i] == "train"], **load)
    val, _ = load_samples(store, [i for i in eps if side[i] == "val"], **load)
    # Validation reads a fixed random subset, so its figure is comparable across evaluations and runs.
    val = val.subset(torch.randperm(len(val), generator=torch.Generator().manual_seed(0)).numpy())
    print(
        json.dumps(
            {
                "train_samples": len(train),
                "val_samples": len(val),
                "ics": {s: len(split.ics(s)) for s in ("train", "val", "test", "ood")},
            }
        ),
        file=sys.stderr,
    )
    torch.manual_seed(args.seed)
    net = FramePredNet(cfg)
    if init is not None:
        net.load_state_dict(init.state_dict())  # normalisers included: the weights were fit to them
    else:
        fit_normalisers(net, train)
    opt = TrainOptions(
        steps=args.steps,
        max_minutes=args.max_minutes,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        eval_every=args.eval_every,
        log_every=args.log_every,
        save_every=args.save_every,
    )
    trainer = Trainer(net, train, val, out, opt, teacher)
    out.mkdir(parents=True, exist_ok=True)
    if trainer.load_state():
        print(f"resuming {out / STATE_DIR} at step {trainer.step}", file=sys.stderr)
    (out / SPLIT_FILE).write_text(split.to_json() + "\n")
    t0 = time.monotonic()
    steps = trainer.run()
    # The folder's config records what training saw (the weights file was written with the bare config).
    final = FramePredConfig.from_dict(
        {
            **cfg.to_dict(),
            "extra": {
                **cfg.extra,
                "steps": steps,
                "train_samples": len(train),
                "val_samples": len(val),
                "wall_s": round(time.monotonic() - t0, 1),
                "parameters": sum(p.numel() for p in net.parameters()),
            },
        }
    )
    final.save(out)
    best = f"critic agreement {-trainer.best:.3f}" if teacher is not None else f"mse {trainer.best:.5f}"
    print(f"saved {out} after {steps} steps (best val {best})", file=sys.stderr)
    return 0
