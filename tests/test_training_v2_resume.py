"""Checkpointed, resumable training (issue #16): a killed run ends with the uninterrupted run's weights."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import tiny_training

from training._pkg import load_checkpoint
from training.dataset import generate, load_spec
from training.train import main, train

ROOT = Path(__file__).resolve().parents[1]
TINY_V2 = ROOT / "data_specs" / "tiny_v2.yaml"
KW = tiny_training(batch=32, threads=1, schedule="cosine", warmup=3)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("v2data")
    generate(TINY_V2, root, jobs=1, progress=False)
    return root


def _same_weights(a: Path, b: Path) -> bool:
    x, y = load_checkpoint(a)[0].state_dict(), load_checkpoint(b)[0].state_dict()
    return all(torch.equal(x[k], y[k]) for k in x)


def test_stop_inside_an_epoch_and_resume_equals_uninterrupted(data, tmp_path):
    straight = train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "a"), epochs=2, save_every=4, **KW)
    # 512 samples / 32 = 16 steps an epoch: stop at step 11 (inside epoch 1, 3 steps after a save)
    assert (
        train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "b"), epochs=2, save_every=4, stop_after=11, **KW)
        is None
    )
    assert not (tmp_path / "b" / "model.pt").exists()
    resumed = train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "b"), epochs=2, save_every=4, **KW)
    assert _same_weights(straight, resumed)
    ha = json.loads((tmp_path / "a" / "history.json").read_text())
    hb = json.loads((tmp_path / "b" / "history.json").read_text())
    assert [h["train_data"] for h in ha] == [h["train_data"] for h in hb]
    meta = load_checkpoint(resumed)[1]
    assert meta["steps"] == 32 and meta["spec_sha256"] == load_spec(TINY_V2).digest


def test_resume_refuses_a_different_recipe(data, tmp_path):
    assert train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "r"), epochs=2, stop_after=3, **KW) is None
    other = dict(KW, channels=(4, 8, 8, 8))
    with pytest.raises(ValueError, match="different run"):
        train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "r"), epochs=2, **other)


def test_sigkill_then_resume_equals_uninterrupted(data, tmp_path):
    args = [
        "--spec",
        str(TINY_V2),
        "--data",
        str(data),
        "--epochs",
        "3",
        "--batch",
        "32",
        "--lr",
        "3e-3",
        "--schedule",
        "cosine",
        "--warmup",
        "3",
        "--channels",
        "16,32,32,64",
        "--hidden",
        "64,32",
        "--threads",
        "1",
        "--save-every",
        "2",
        "--no-generate",
        "--no-progress",
    ]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p), OMP_NUM_THREADS="1")
    run = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "training.train", *args, "--out", str(run)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    state = run / "state.pt"
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            if state.exists() and torch.load(state, weights_only=True)["step"] >= 5:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    step = int(torch.load(state, weights_only=True)["step"])
    assert proc.returncode == -signal.SIGKILL and not (run / "model.pt").exists() and 5 <= step < 48
    assert main([*args, "--out", str(run)]) == 0  # the same command resumes
    straight = tmp_path / "straight"
    assert main([*args, "--out", str(straight)]) == 0
    assert _same_weights(run / "model.pt", straight / "model.pt")


@pytest.mark.parametrize("channels,hidden", [("8,16,16,32", "32,16"), ("12,24,24,48", "48,24")])
def test_model_family_widths_from_the_cli(data, tmp_path, channels, hidden):
    out = tmp_path / "m"
    assert (
        main(
            [
                "--spec",
                str(TINY_V2),
                "--data",
                str(data),
                "--out",
                str(out),
                "--epochs",
                "1",
                "--max-steps",
                "2",
                "--channels",
                channels,
                "--hidden",
                hidden,
                "--threads",
                "1",
                "--no-generate",
                "--no-progress",
            ]
        )
        == 0
    )
    model, meta = load_checkpoint(out / "model.pt")
    assert model.channels == tuple(int(c) for c in channels.split(",")) and meta["hidden"] == [
        int(h) for h in hidden.split(",")
    ]
    assert meta["spec"] == "tiny_v2" and meta["spec_sha256"] == load_spec(TINY_V2).digest


def test_init_starts_from_a_checkpoint_and_checks_widths(data, tmp_path):
    first = train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "a"), epochs=1, **KW)
    # zero steps of fine-tuning (lr 0): the weights are exactly the starting checkpoint's
    still = train(
        str(TINY_V2),
        data_root=str(data),
        out=str(tmp_path / "b"),
        epochs=1,
        init=str(first),
        **dict(KW, lr=0.0, warmup=0),
    )
    assert _same_weights(first, still)
    meta = load_checkpoint(still)[1]
    assert meta["init"] == "model.pt" and len(meta["init_sha256"]) == 64
    # a real fine-tune moves away from it, and differs from a run from scratch
    tuned = train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "c"), epochs=1, init=str(first), **KW)
    assert not _same_weights(first, tuned)
    with pytest.raises(ValueError, match="widths"):
        train(
            str(TINY_V2),
            data_root=str(data),
            out=str(tmp_path / "d"),
            epochs=1,
            init=str(first),
            **dict(KW, hidden=(8, 8)),
        )


def test_oversample_repeats_tagged_samples(data, tmp_path):
    from training.dataset import load_tags

    spec = load_spec(TINY_V2)
    tags = load_tags(data, spec, "train")
    prefix = sorted({t.split("/")[0] for t in tags})[0]
    hits = int(sum(t.startswith(prefix) for t in tags))
    assert 0 < hits < len(tags)
    path = train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "o"), epochs=1, oversample={prefix: 3}, **KW)
    meta = load_checkpoint(path)[1]
    # one epoch covers every sample once and the tagged ones twice more
    assert meta["steps"] == (len(tags) + 2 * hits) // KW["batch"]
    assert meta["oversample"] == [f"{prefix}=3"]
    with pytest.raises(ValueError, match="no training sample"):
        train(str(TINY_V2), data_root=str(data), out=str(tmp_path / "p"), epochs=1, oversample={"no-such-tag": 2}, **KW)
