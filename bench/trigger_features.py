"""What each adaptive-trigger signal would skip, and at what cost, on ``bench/replan_value.py`` reports.

    python bench/trigger_features.py bench/results/replan_value.json --out bench/results/trigger_features.json

A re-plan the trigger skips executes candidate 0, an i.i.d. policy draw; steering with a perfect critic
would execute a candidate that succeeds if any does. So a skipped re-plan costs, in expectation,
``any(outcomes) - mean(outcomes)`` episodes (the K forced outcomes stand in for candidate 0's chance, less
noisy than candidate 0's own). For each signal and each share of re-plans skipped (the threshold at that
quantile of the signal, skipping the lowest), the report gives the expected episodes lost per 100 and
the share of decisive re-plans skipped (and a PNG beside the JSON); the *oracle* row skips the re-plans that cost least, the floor
no signal can beat, and *random* the cost of skipping blind. Given two or more reports, *learned* is a
logistic model of P(decisive) on the candidates' features and the re-plan index, each report scored by
the model fitted on the others; ``--features`` names its inputs (the server's default set, or others such as
``state[3]``, a value of the recorded proprio state, which a model file may name too).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's services, whichever is installed

from services.orchestrator.trigger import DRAW_FEATURES, TriggerModel, known_feature, state_index  # noqa: E402
from services.orchestrator.trigger import FEATURES as LEARNED_FEATURES  # noqa: E402

# Each signal: lower = more skippable. The spreads are what the candidates show; "early" is the re-plan's
# index (skipping the first re-plans), "gripper_open" the proprio gripper opening (Meta-World state[3]).
SIGNALS: dict[str, Any] = {
    "spread": lambda r: r["spread"],
    "spread_exec": lambda r: r["spread_exec"],
    "grip_spread": lambda r: r["grip_spread"],
    "spread_mean": lambda r: r["spread_mean"],  # the K's mean pairwise distance, not their largest
    "n_p50": lambda r: r["n_p50"],  # the median pairwise distance of all N draws (robust dispersion)
    "n_p90": lambda r: r["n_p90"],
    "spread_rel": lambda r: r["spread_rel"],  # the spread over how far the candidates move
    "motion": lambda r: r["motion"],
    "learned": lambda r: r["learned"],  # cross-fitted P(decisive) from LEARNED_FEATURES (>= 2 reports)
    "early": lambda r: r["replan"],
    "gripper_open": lambda r: -r["state"][3],
}
SHARES = (0.1, 0.2, 0.3, 0.4, 0.5)
# The learned signal sees by default what any robot's trigger could (no task-specific state): the
# candidates and the re-plan's index, LEARNED_FEATURES, the server's own (services/orchestrator/trigger.py).


def logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 50) -> np.ndarray:
    """L2-regularised logistic regression by Newton's method; ``x`` standardised, a bias column added.
    Returns the weights (bias last)."""
    a = np.hstack([x, np.ones((len(x), 1))])
    w = np.zeros(a.shape[1])
    reg = l2 * len(x) * np.eye(a.shape[1])
    reg[-1, -1] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(a @ w)))
        grad = a.T @ (p - y) + reg @ w
        hess = (a * (p * (1 - p))[:, None]).T @ a + reg
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def _value(r: dict[str, Any], name: str) -> float:
    i = state_index(name)
    return float(r[name] if i is None else r["state"][i])


def _xy(rs: list[dict[str, Any]], names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray([[_value(r, f) for f in names] for r in rs], dtype=np.float64)
    return x, np.asarray([r["cost"] > 0 for r in rs], dtype=np.float64)


def _fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standardised logistic fit: (mean, scale, weights with the bias last)."""
    mu, sd = x.mean(axis=0), x.std(axis=0) + 1e-9
    return mu, sd, logistic((x - mu) / sd, y)


def fit_model(
    rs: list[dict[str, Any]], share: float, sources: list[str], names: tuple[str, ...] = LEARNED_FEATURES
) -> TriggerModel:
    """The trigger model on all of ``rs``; its ``skip_score`` the P(decisive) below which ``share`` of
    these re-plans lie."""
    x, y = _xy(rs, names)
    mu, sd, w = _fit(x, y)
    p = 1.0 / (1.0 + np.exp(-(((x - mu) / sd) @ w[:-1] + w[-1])))
    return TriggerModel(
        mean=tuple(float(v) for v in mu),
        scale=tuple(float(v) for v in sd),
        weights=tuple(float(v) for v in w[:-1]),
        bias=float(w[-1]),
        skip_score=round(float(np.quantile(p, share)), 6),
        fit={"sources": sources, "replans": len(rs), "share": share, "decisive_share": float(y.mean())},
        features=names,
    )


def cross_fit(rs: list[dict[str, Any]], names: tuple[str, ...] = LEARNED_FEATURES) -> None:
    """Each report's re-plans get ``learned``, P(decisive) from a logistic model fitted on the *other*
    reports' re-plans (so no re-plan is scored by a model that saw it)."""
    sources = sorted({r["source"] for r in rs})
    if len(sources) < 2:
        return
    x, y = _xy(rs, names)
    src = np.asarray([r["source"] for r in rs])
    for s_ in sources:
        train = src != s_
        mu, sd, w = _fit(x[train], y[train])
        score = ((x[~train] - mu) / sd) @ w[:-1] + w[-1]
        for r, v in zip((r for r, t in zip(rs, train, strict=True) if not t), score, strict=True):
            r["learned"] = float(v)


def rows(reports: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    eps = [(j, e) for j, rep in enumerate(reports) for e in rep["episodes"]]
    for i, (j, ep) in enumerate(eps):
        for r in ep["replans"]:
            o = np.asarray(r["outcomes"], dtype=np.float64)
            out.append(
                {**r, "task": ep["task"], "source": j, "episode": i, "cost": float(o.max() - o.mean())}
            )
    return out


def skip_table(
    rs: list[dict[str, Any]], order: np.ndarray, episodes: int, boot: int = 200, seed: int = 0
) -> dict[str, dict[str, float]]:
    """Skipping the first ``share`` of re-plans in ``order`` (lowest signal first). ``lost_se``: the
    bootstrap SE over episodes (episodes resampled with replacement, the threshold kept where the full
    sample put it)."""
    cost = np.asarray([r["cost"] for r in rs])
    decisive = cost > 0
    ep_of = np.unique([r["episode"] for r in rs], return_inverse=True)[1]
    n_ep = int(ep_of.max()) + 1  # the episodes that re-planned (all of them, in replan_value reports)
    weight = np.random.default_rng(seed).multinomial(n_ep, [1.0 / n_ep] * n_ep, size=boot)[:, ep_of]
    table = {}
    for share in SHARES:
        m = int(round(share * len(rs)))
        skipped = order[:m]
        lost = 100.0 * (weight[:, skipped] * cost[skipped]).sum(axis=1) / episodes
        table[f"{share:.1f}"] = {
            "lost_per_100_episodes": round(100.0 * float(cost[skipped].sum()) / episodes, 2),
            "lost_se": round(float(lost.std()), 2),
            "decisive_skipped": round(float(decisive[skipped].mean()) if m else 0.0, 3),
        }
    return table


def analyse(rs: list[dict[str, Any]], episodes: int, seed: int = 0) -> dict[str, Any]:
    cost = np.asarray([r["cost"] for r in rs])
    out: dict[str, Any] = {
        "replans": len(rs),
        "episodes": episodes,
        "decisive_share": round(float((cost > 0).mean()), 3),
        "lost_if_all_skipped_per_100": round(100.0 * float(cost.sum()) / episodes, 2),
    }
    for name in SIGNALS:
        try:
            v = np.asarray([SIGNALS[name](r) for r in rs], dtype=np.float64)
        except KeyError:  # a report from before the feature was recorded
            continue
        out[name] = skip_table(rs, np.argsort(v, kind="stable"), episodes)
    out["oracle"] = skip_table(rs, np.argsort(cost, kind="stable"), episodes)
    out["random"] = skip_table(rs, np.random.default_rng(seed).permutation(len(rs)), episodes)
    return out


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = report["all"]
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    x = [100 * s for s in SHARES]
    colours = plt.get_cmap("tab20").colors  # more signals than tab10 has colours
    for i, name in enumerate([s for s in (*SIGNALS, "oracle", "random") if s in a]):
        ys = [a[name][f"{s:.1f}"] for s in SHARES]
        ax.errorbar(
            x,
            [y["lost_per_100_episodes"] for y in ys],
            yerr=[y["lost_se"] for y in ys],
            marker="osD^v<>pPX*h"[i % 12],
            color=colours[(2 * i) % 20 + (2 * i) // 20],
            capsize=3,
            label=f"learned, cross-fitted ({', '.join(report['learned_features'])})"
            if name == "learned"
            else name,
            linestyle="--" if name in ("oracle", "random") else "-",
        )
    ax.set_xlabel("re-plans skipped (%), the lowest of each signal first")
    ax.set_ylabel("expected episodes lost per 100")
    ax.set_title(
        f"What the adaptive trigger's signal costs: {a['episodes']} {report['prefix']} episodes, "
        f"{a['replans']} re-plans\n"
        "(error bars: bootstrap SE over episodes; n = all re-plans at every point)",
        fontsize=10,
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+")
    p.add_argument("--out", default="bench/results/trigger_features.json")
    p.add_argument("--fit-out", default="", help="also write the trigger model fitted on all the reports")
    p.add_argument("--fit-share", type=float, default=0.35, help="the share of re-plans its threshold skips")
    p.add_argument(
        "--features",
        default=",".join(LEARNED_FEATURES),
        help="the learned model's inputs, comma-separated: names of the server's set or state[i]",
    )
    args = p.parse_args(argv)
    if not 0.0 < args.fit_share < 1.0:
        p.error("--fit-share must lie in (0, 1)")
    names = tuple(f.strip() for f in args.features.split(","))
    if len(set(names)) != len(names) or not all(known_feature(f) for f in names):
        p.error(
            f"--features: distinct names of {', '.join(LEARNED_FEATURES + DRAW_FEATURES)} or state[i],"
            f" got {args.features!r}"
        )
    try:
        reports = [json.loads(Path(f).read_text()) for f in args.reports]
        rs = rows(reports)
        _xy(rs, names)  # every re-plan has every feature (a report may predate one, or lack state[i])
        cross_fit(rs, names)
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        print(f"trigger_features: cannot read the reports: {exc}", file=sys.stderr)
        return 2
    if not rs:
        print("trigger_features: the reports hold no re-plans", file=sys.stderr)
        return 2
    n_eps = sum(len(rep["episodes"]) for rep in reports)
    tasks = sorted({r["task"] for r in rs})
    report = {
        "command": "python " + " ".join(shlex.quote(a) for a in sys.argv),
        "sources": args.reports,
        "learned_features": list(names),
        # what chose before each forced re-plan (bench/replan_value.py --prefix): base, steered or both
        "prefix": "+".join(sorted({str(rep.get("prefix", "base")) for rep in reports})),
        "all": analyse(rs, n_eps),
        "tasks": {
            t: analyse(
                [r for r in rs if r["task"] == t],
                sum(1 for rep in reports for e in rep["episodes"] if e["task"] == t),
            )
            for t in tasks
        },
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    plot(report, Path(args.out).with_suffix(".png"))
    if args.fit_out:
        model = fit_model(rs, args.fit_share, args.reports, names).to_dict()
        model["fit"]["command"] = report["command"]
        Path(args.fit_out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.fit_out).write_text(json.dumps(model, indent=1) + "\n")
    a = report["all"]
    print(f"{a['replans']} re-plans, {a['episodes']} episodes, decisive {a['decisive_share']}")
    names = [s for s in (*SIGNALS, "oracle", "random") if s in a]
    print("share  " + "  ".join(f"{s:>12}" for s in names))
    for share in SHARES:
        k = f"{share:.1f}"
        print(f"{k:>5}  " + "  ".join(f"{a[s][k]['lost_per_100_episodes']:>12}" for s in names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
