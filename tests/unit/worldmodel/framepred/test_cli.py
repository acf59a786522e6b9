"""The CI smoke configuration of ``robocritic worldmodel train / eval --backend framepred``: a tiny store of
synthetic branch episodes, a few steps (from scratch, through a critic, from an ``--init``), then the
evaluation's report."""

import json

import numpy as np

from services import cli
from services.episodes.episode import Episode
from services.episodes.store import EpisodeWriter
from services.worldmodel.framepred.checkpoint import load_model

from .tiny import SIZE, TASKS, tiny_critic

H, S = 32, 39


def _store(path):
    rng = np.random.default_rng(0)
    w = EpisodeWriter(path)
    for task in TASKS:
        for ic in range(10):
            start = rng.integers(0, 80, (SIZE, 2 * SIZE, 3)).astype(np.uint8)
            for j in range(3):
                end = start.copy()
                end[2 + 3 * j : 6 + 3 * j, 2:8] = 255
                w.append(
                    Episode(
                        task=task,
                        ic=ic,
                        seed=0,
                        kind="branch",
                        states=rng.normal(size=(H + 1, S)).astype(np.float32),
                        actions=rng.uniform(-1, 1, (H, 4)).astype(np.float32),
                        rewards=np.zeros(H, np.float32),
                        successes=np.zeros(H, bool) | (j == 0),
                        frames=np.stack([start, end]),
                        frame_steps=np.asarray([0, H], np.int32),
                        frame_stride=H,
                        meta={"group": f"{task}|{ic}|0|0", "progress": 0.5 * j, "candidate": j},
                    )
                )
    return path


def _train(data, out, *extra):
    args = ["worldmodel", "train", "--backend", "framepred", "--data", str(data), "--out", str(out)]
    args += ["--steps", "4", "--batch-size", "6", "--resolution", "16", "--widths", "8,16"]
    args += ["--cond-dim", "32", "--eval-every", "2", "--log-every", "2", "--save-every", "2"]
    return cli.main([*args, "--threads", "1", *extra])


def test_train_distil_fine_tune_and_evaluate(tmp_path, capsys):
    data, critic = _store(tmp_path / "data"), tiny_critic(tmp_path / "critic")
    assert _train(data, tmp_path / "plain") == 0
    assert _train(data, tmp_path / "distil", "--critic", str(critic), "--critic-feature-weight", "0.1") == 0
    log = [json.loads(line) for line in (tmp_path / "distil" / "train_log.jsonl").read_text().splitlines()]
    assert any("val_critic_agree" in r for r in log) and all("critic" in r for r in log if "loss" in r)
    assert "critic agreement" in capsys.readouterr().err
    distil = load_model(tmp_path / "distil")
    assert distil.cfg.critic_weight == 1.0 and distil.cfg.extra["critic"] == str(critic)

    marked = json.loads((tmp_path / "distil" / "config.json").read_text())
    (tmp_path / "distil" / "config.json").write_text(json.dumps({**marked, "steer_samples": 7}))
    # The initial model's IC split is kept (a moved IC proves it is read, not recomputed alike).
    split = json.loads((tmp_path / "distil" / "split.json").read_text())
    moved = [[t, ic, "val" if side != "val" else "train"] if i == 0 else [t, ic, side]
             for i, (t, ic, side) in enumerate(split)]  # fmt: skip
    (tmp_path / "distil" / "split.json").write_text(json.dumps(moved))
    assert _train(data, tmp_path / "tuned", "--init", str(tmp_path / "distil"), "--lr", "1e-4") == 0
    assert json.loads((tmp_path / "tuned" / "split.json").read_text()) == moved
    tuned = load_model(tmp_path / "tuned")
    assert tuned.cfg.critic_weight == 0.0 and tuned.cfg.extra["init"] == str(tmp_path / "distil")
    assert tuned.cfg.steer_samples == 0  # a new model's N is measured, not inherited
    # The normalisers come with the initial weights (not refitted to this data).
    assert tuned.state_mean.equal(distil.state_mean)

    rc = cli.main(
        [
            "worldmodel", "eval", "--set", "worldmodel.backend=framepred", "--set",
            f"worldmodel.path={tmp_path / 'tuned'}", "--data", str(data), "--split", "train",
            "--critic", f"tiny={critic}", "--out", str(tmp_path / "report"),
        ]
    )  # fmt: skip
    assert rc == 0
    report = json.loads((tmp_path / "report" / "worldmodel_eval.json").read_text())
    assert report["mse"]["copy_baseline"] > 0 and report["critic_on_predicted"]["pairs"] > 0


def test_bad_init_and_critic_are_one_line_errors(tmp_path, capsys):
    data = _store(tmp_path / "data")
    assert _train(data, tmp_path / "a", "--init", str(tmp_path / "nowhere")) == 2
    assert "--init" in capsys.readouterr().err
    assert _train(data, tmp_path / "b", "--critic", str(tmp_path / "nowhere")) == 2
    err = capsys.readouterr().err
    assert "--critic" in err and "Traceback" not in err
