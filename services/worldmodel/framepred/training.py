"""The training loop: AdamW with warm-up and a cosine schedule, an EMA of the weights (what is saved),
validation on held-out initial conditions, a JSONL loss log, and exact resume.

Exact resume: the batch order and the flow noise are functions of (seed, step), not of a running RNG, so
a run stopped and resumed from its ``train_state/`` takes the same batches and noise as one that never
stopped, and ends with the same weights. The schedule runs over ``steps``; ``max_minutes`` stops a run
early and, when set, compresses the schedule to end with the budget (progress is the larger of steps done
and time used), which makes a time-bounded run's result depend on the machine's speed.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from services.worldmodel.framepred.checkpoint import save_model
from services.worldmodel.framepred.critic_loss import (
    CriticTeacher,
    distillation,
    group_batch_indices,
    group_pairs,
)
from services.worldmodel.framepred.data import BranchSamples
from services.worldmodel.framepred.model import FramePredNet
from services.worldmodel.framepred.sampling import predict, to_model

STATE_DIR = "train_state"
LOG_FILE = "train_log.jsonl"


@dataclass(frozen=True)
class TrainOptions:
    steps: int = 20000
    max_minutes: float = 0.0  # 0: no time limit
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    ema: float = 0.995
    seed: int = 0
    eval_every: int = 250
    eval_samples: int = 512
    log_every: int = 25
    save_every: int = 250


def fit_normalisers(net: FramePredNet, train: BranchSamples) -> None:
    s = torch.from_numpy(train.state0)
    d = torch.from_numpy(train.future - train.state0[:, None, :])
    net.state_mean.copy_(s.mean(0))
    net.state_std.copy_(s.std(0).clamp_min(1e-3))
    net.delta_std.copy_(d.std(0).clamp_min(1e-3))


def _batch(data: BranchSamples, idx: np.ndarray) -> dict[str, torch.Tensor]:
    return {
        "x0": to_model(torch.from_numpy(data.frames0[idx])),
        "y": to_model(torch.from_numpy(data.frames1[idx])),
        "chunk": torch.from_numpy(data.actions[idx]),
        "state": torch.from_numpy(data.state0[idx]),
        "future": torch.from_numpy(data.future[idx]),
        "task": torch.from_numpy(data.task[idx]),
        "group": torch.from_numpy(data.group[idx]),
    }


def _image_grad(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return x[..., :, 1:] - x[..., :, :-1], x[..., 1:, :] - x[..., :-1, :]


def losses(
    net: FramePredNet,
    b: dict[str, torch.Tensor],
    gen: torch.Generator,
    teacher: CriticTeacher | None = None,
) -> dict[str, torch.Tensor]:
    cfg = net.cfg
    x0, y = b["x0"], b["y"]
    code = net.code(b["chunk"], b["state"], b["task"])
    weight = 1.0 + cfg.change_weight * (y - x0).abs().mean(dim=1, keepdim=True)
    out: dict[str, torch.Tensor] = {}
    if cfg.objective == "regression":
        pred = x0 + net(x0, code)
    else:  # the net predicts the clean change from a point of the noise-to-change path (x0-prediction)
        r = y - x0
        eps = torch.randn(r.shape, generator=gen)
        t = torch.sigmoid(torch.randn(len(r), generator=gen))  # logit-normal: most weight mid-path
        tb = t.view(-1, 1, 1, 1)
        pred = x0 + net(x0, net.encoder.with_time(code, t), tb * r + (1 - tb) * eps)
    out["image"] = (weight * (pred - y).abs()).mean()
    (pgx, pgy), (ygx, ygy) = _image_grad(pred), _image_grad(y)
    out["grad"] = cfg.grad_weight * 0.5 * ((pgx - ygx).abs().mean() + (pgy - ygy).abs().mean())
    target = (b["future"] - b["state"][:, None, :]) / net.delta_std
    out["state"] = cfg.state_weight * ((net.state_delta(code) - target) ** 2).mean()
    if teacher is not None and (cfg.critic_weight > 0 or cfg.critic_feature_weight > 0):
        pair, feat = distillation(teacher, pred, y, b["task"], b["group"], cfg.critic_feature_weight)
        out["critic"] = cfg.critic_weight * pair
        out["critic_feat"] = feat
    out["loss"] = sum(out.values())  # type: ignore[assignment]
    return out


@torch.no_grad()
def critic_agreement(
    net: FramePredNet, data: BranchSamples, teacher: CriticTeacher, n: int, seed: int = 0
) -> float:
    """How often the critic (members' mean logit) orders a pair of predicted frames as it orders the two
    real ones, over the pairs within groups of the first ``n`` samples' groups (whole groups)."""
    net.eval()
    groups = list(dict.fromkeys(data.group[: max(1, n)].tolist()))[: max(1, n // 5)]
    agree = total = 0
    gen = torch.Generator().manual_seed(seed)
    for g in groups:
        idx = np.flatnonzero(data.group == g)
        if len(idx) < 2:
            continue
        b = _batch(data, idx)
        pred, _ = predict(net, b["x0"], b["chunk"], b["state"], b["task"], generator=gen)
        ia, ib = group_pairs(b["group"])
        s, _ = teacher.pair_logits(pred, b["task"], ia, ib)
        t, _ = teacher.pair_logits(b["y"], b["task"], ia, ib)
        agree += int(((torch.stack(s).mean(0) > 0) == (torch.stack(t).mean(0) > 0)).sum())
        total += len(ia)
    net.train()
    return agree / max(total, 1)


@torch.no_grad()
def validate(
    net: FramePredNet,
    data: BranchSamples,
    n: int,
    seed: int = 0,
    batch: int = 64,
    teacher: CriticTeacher | None = None,
) -> dict[str, float]:
    """Image MSE (frames in [0, 1], the model's resolution) of the prediction and of copying the current
    frame, and the state MSE in normalised units, on the first ``n`` samples; with a critic, its
    agreement on predicted vs real frames (``critic_agreement``)."""
    net.eval()
    idx = np.arange(min(n, len(data)))
    se = copy = st = 0.0
    gen = torch.Generator().manual_seed(seed)
    for s in range(0, len(idx), batch):
        b = _batch(data, idx[s : s + batch])
        pred, states = predict(net, b["x0"], b["chunk"], b["state"], b["task"], generator=gen)
        se += float((((pred.clamp(-1, 1) - b["y"]) / 2) ** 2).mean(dim=(1, 2, 3)).sum())
        copy += float((((b["x0"] - b["y"]) / 2) ** 2).mean(dim=(1, 2, 3)).sum())
        st += float((((states - b["future"]) / net.delta_std) ** 2).mean(dim=(1, 2)).sum())
    net.train()
    m = max(len(idx), 1)
    out = {"val_mse": se / m, "val_copy_mse": copy / m, "val_state_mse": st / m}
    if teacher is not None:
        out["val_critic_agree"] = critic_agreement(net, data, teacher, n, seed)
    return out


def _lr(opt: TrainOptions, step: int, elapsed_s: float) -> float:
    if step < opt.warmup:
        return opt.lr * (step + 1) / opt.warmup
    p = (step - opt.warmup) / max(1, opt.steps - opt.warmup)
    if opt.max_minutes > 0:
        p = max(p, elapsed_s / (60.0 * opt.max_minutes))
    return opt.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, p)))


def _batch_indices(n: int, batch: int, seed: int, step: int) -> np.ndarray:
    per_epoch = max(1, n // batch)
    epoch, k = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    return perm[k * batch : (k + 1) * batch]


class Trainer:
    def __init__(
        self,
        net: FramePredNet,
        train: BranchSamples,
        val: BranchSamples,
        out: str | Path,
        opt: TrainOptions,
        teacher: CriticTeacher | None = None,
    ) -> None:
        self.net, self.train, self.val, self.opt, self.teacher = net, train, val, opt, teacher
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ema = FramePredNet(net.cfg)
        self.ema.load_state_dict(net.state_dict())
        self.ema.requires_grad_(False)
        self.optim = torch.optim.AdamW(net.parameters(), lr=opt.lr, weight_decay=opt.weight_decay)
        self.step, self.elapsed_s, self.best = 0, 0.0, math.inf

    # -- resume ---------------------------------------------------------------------------------------
    def save_state(self) -> None:
        d = self.out / STATE_DIR
        d.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.net.state_dict().items()}, str(d / "model.safetensors"))
        save_file({k: v.contiguous() for k, v in self.ema.state_dict().items()}, str(d / "ema.safetensors"))
        torch.save(self.optim.state_dict(), d / "optim.pt")
        (d / "state.json").write_text(
            json.dumps(
                {
                    "step": self.step,
                    "elapsed_s": self.elapsed_s,
                    "best": self.best,
                    "options": asdict(self.opt),
                }
            )
        )

    def load_state(self) -> bool:
        d = self.out / STATE_DIR
        if not (d / "state.json").is_file():
            return False
        self.net.load_state_dict(load_file(str(d / "model.safetensors")))
        self.ema.load_state_dict(load_file(str(d / "ema.safetensors")))
        self.optim.load_state_dict(torch.load(d / "optim.pt", weights_only=True))
        s = json.loads((d / "state.json").read_text())
        self.step, self.elapsed_s, self.best = int(s["step"]), float(s["elapsed_s"]), float(s["best"])
        return True

    # -- loop -----------------------------------------------------------------------------------------
    def _log(self, row: dict[str, Any]) -> None:
        with open(self.out / LOG_FILE, "a") as f:
            f.write(json.dumps(row) + "\n")

    def _evaluate_and_keep_best(self) -> dict[str, float]:
        v = (
            validate(self.ema, self.val, self.opt.eval_samples, seed=self.opt.seed, teacher=self.teacher)
            if len(self.val)
            else {}
        )
        # Distilling, the best weights are those whose frames the critic reads as it reads the real ones;
        # with no validation data, the latest.
        score = -v["val_critic_agree"] if "val_critic_agree" in v else v.get("val_mse", -self.step)
        if score < self.best or not (self.out / "model.safetensors").is_file():
            self.best = min(self.best, score)
            save_model(self.ema, self.out)
        return v

    def run(
        self,
        stop_after: int | None = None,
        progress: bool = True,
        on_log: Callable[[dict[str, Any]], None] | None = None,
    ) -> int:
        """Trains until ``opt.steps`` (or ``max_minutes``, or ``stop_after`` more steps, for tests)."""
        from tqdm import tqdm

        opt, net = self.opt, self.net
        net.train()
        bar = tqdm(
            total=opt.steps,
            initial=self.step,
            desc="worldmodel train",
            disable=not progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )
        start_step, t_start = self.step, time.monotonic() - self.elapsed_s
        run_loss: dict[str, float] = {}
        while self.step < opt.steps:
            if stop_after is not None and self.step - start_step >= stop_after:
                break
            if opt.max_minutes > 0 and self.elapsed_s >= 60.0 * opt.max_minutes:
                break
            lr = _lr(opt, self.step, self.elapsed_s)
            for g in self.optim.param_groups:
                g["lr"] = lr
            idx = (
                group_batch_indices(self.train.group, opt.batch_size, opt.seed, self.step)
                if self.teacher is not None
                else _batch_indices(len(self.train), opt.batch_size, opt.seed, self.step)
            )
            gen = torch.Generator().manual_seed(opt.seed * 1_000_003 + self.step)
            parts = losses(net, _batch(self.train, idx), gen, self.teacher)
            self.optim.zero_grad(set_to_none=True)
            parts["loss"].backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            self.optim.step()
            with torch.no_grad():
                for pe, p in zip(self.ema.parameters(), net.parameters(), strict=True):
                    pe.lerp_(p, 1.0 - opt.ema)
                for be, b in zip(self.ema.buffers(), net.buffers(), strict=True):
                    be.copy_(b)
            self.step += 1
            self.elapsed_s = time.monotonic() - t_start
            for k, v in parts.items():
                run_loss[k] = run_loss.get(k, 0.0) + float(v.detach())
            bar.update(1)
            if self.step % opt.log_every == 0 or self.step == opt.steps:
                row = {
                    "step": self.step,
                    "lr": lr,
                    "elapsed_s": round(self.elapsed_s, 1),
                    **{k: v / opt.log_every for k, v in run_loss.items()},
                }
                run_loss = {}
                if self.step % opt.eval_every == 0:
                    row.update(self._evaluate_and_keep_best())
                self._log(row)
                bar.set_postfix(
                    loss=f"{row['loss']:.4f}",
                    **({"val": f"{row['val_mse']:.5f}"} if "val_mse" in row else {}),
                )
                if on_log:
                    on_log(row)
            if self.step % opt.save_every == 0:
                self.save_state()
        bar.close()
        row = {
            "step": self.step,
            "final": True,
            "elapsed_s": round(self.elapsed_s, 1),
            **self._evaluate_and_keep_best(),
        }
        self._log(row)
        self.save_state()
        return self.step
