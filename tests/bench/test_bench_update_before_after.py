"""The update's cost before and after a change of the code, in one run.

Two interpreters side by side: one imports today's d2sr, the other the d2sr of an earlier commit
(`D2SR_BENCH_BEFORE`, default 73cbf5f, the last commit before the layers' redesign), unpacked
from git into a folder of its own with the package layout its pyproject gave. Each builds the
same TD3 agent (FetchPush-v4 shapes, 3 x 256, one torch thread, the same seed) and, on a word from
here, times a block of updates as the learner makes them (normalisers, the batch, `TD3.update`);
the blocks alternate, the order reversed every other round, so load from elsewhere weighs on both
alike. Prints each side's median ms per update and the median of the rounds' after/before ratios;
asserts only that both were measured.
"""

from __future__ import annotations

import io
import os
import statistics
import subprocess
import sys
import tarfile
import tomllib
from pathlib import Path

import pytest
from support.processes import REPO
from timing import assert_measured

pytestmark = pytest.mark.bench

BEFORE = os.environ.get("D2SR_BENCH_BEFORE", "73cbf5f")
ROUNDS = 12
UPDATES = 40
BATCH = 256

TIMER = f"""
import sys, time
import numpy as np, torch
torch.set_num_threads(1)
import d2sr
from d2sr.core.config import LearnerConfig
from d2sr.core.envs import env_spec
from d2sr.core.methods import SPARSE
from d2sr.core.normalizer import Normalizer
from d2sr.core.target_clip import TargetClip
from d2sr.learner.td3 import TD3, TD3Params, make_batch
spec = env_spec("FetchPush-v4")
torch.manual_seed(0)
td3 = TD3(spec.obs_dim, spec.goal_dim, spec.act_dim, (256, 256, 256), TD3Params.of(LearnerConfig()), "cpu")
obs_norm, goal_norm = Normalizer(spec.obs_dim), Normalizer(spec.goal_dim)
rng = np.random.default_rng(0)
B = {BATCH}
low, high = TargetClip.of("reward", "r3", 0.98).bounds(np.full(B, SPARSE))
raw = dict(
    obs=rng.normal(size=(B, spec.obs_dim)).astype(np.float32),
    goal=rng.normal(size=(B, spec.goal_dim)).astype(np.float32),
    action=rng.uniform(-1, 1, size=(B, spec.act_dim)).astype(np.float32),
    reward=-(rng.random(B) < 0.9).astype(np.float32),
    next_obs=rng.normal(size=(B, spec.obs_dim)).astype(np.float32),
    target_low=low, target_high=high,
)
def block():
    for _ in range({UPDATES}):
        obs_norm.update(raw["obs"])
        goal_norm.update(raw["goal"])
        td3.update(make_batch(**raw, obs_norm=obs_norm, goal_norm=goal_norm))
block()  # warm-up
print("ready", d2sr.__file__, flush=True)
for line in sys.stdin:
    start = time.perf_counter()
    block()
    print((time.perf_counter() - start) / {UPDATES}, flush=True)
"""


def unpack(commit: str, into: Path) -> Path:
    """The d2sr of `commit` as an importable folder: its pyproject's package-dir, each package
    copied where its import name puts it."""
    try:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], capture_output=True, check=True).stdout
        pyproject = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{commit}:pyproject.toml"], capture_output=True, check=True, text=True
        ).stdout
    except subprocess.CalledProcessError as err:
        pytest.skip(f"commit {commit} is not in this clone's history ({err.stderr.strip()[:200]})")
    tree = into / "tree"
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(tree, filter="data")
    packages = into / "packages"
    for name, folder in tomllib.loads(pyproject)["tool"]["setuptools"]["package-dir"].items():
        target = packages.joinpath(*name.split("."))
        target.parent.mkdir(parents=True, exist_ok=True)
        (tree / folder).rename(target)
    return packages


class Timer:
    """One interpreter timing blocks of updates on request."""

    def __init__(self, pythonpath: Path | None) -> None:
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        if pythonpath is not None:
            env["PYTHONPATH"] = str(pythonpath)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", TIMER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        assert self.proc.stdout is not None and self.proc.stdin is not None
        ready = self.proc.stdout.readline().split()
        assert ready and ready[0] == "ready", f"the timer did not start: {ready}"
        self.module = ready[1]

    def block(self) -> float:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("go\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def test_the_update_costs_what_it_did_before(tmp_path: Path) -> None:
    packages = unpack(BEFORE, tmp_path)
    before, after = Timer(packages), Timer(None)
    try:
        assert before.module.startswith(str(packages)), f"the earlier d2sr was not the one imported: {before.module}"
        assert not after.module.startswith(str(tmp_path))
        times: dict[str, list[float]] = {"before": [], "after": []}
        for i in range(ROUNDS):
            order = (("before", before), ("after", after)) if i % 2 == 0 else (("after", after), ("before", before))
            for name, timer in order:
                times[name].append(timer.block())
    finally:
        before.close()
        after.close()
    ratios = [a / b for a, b in zip(times["after"], times["before"], strict=True)]
    ms = {name: 1000 * statistics.median(values) for name, values in times.items()}
    assert_measured(before_ms=ms["before"], after_ms=ms["after"], ratio=statistics.median(ratios))
    print(
        f"\nTD3 update, FetchPush-v4, batch {BATCH}, one thread, {ROUNDS} rounds of {UPDATES}: "
        f"before ({BEFORE}) {ms['before']:.2f} ms, after {ms['after']:.2f} ms; "
        f"after/before median {statistics.median(ratios):.3f} (rounds {min(ratios):.3f}-{max(ratios):.3f})"
    )
