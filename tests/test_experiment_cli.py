"""`d2sr experiment`: the paper's tables as plans (--dry-run), branching at the switch, parallel
runs here and through submitit's local executor, kept finished runs, the figure and report."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml
from support.processes import run_d2sr as d2sr
from support.processes import tiny_experiment_args as tiny_args

from d2sr.core.codec import parse
from d2sr.core.config import parse_args
from d2sr.core.episode_log import read_episodes
from d2sr.core.run_dir import episode_logs
from d2sr.experiments import EXPERIMENTS, ExperimentConfig, plan
from d2sr.v1.episode_pb2 import Episode

LINE = re.compile(
    r"^run=(?P<run>\S+) method=(?P<method>\S+) dense_reward=(?P<dense_reward>r[1-4]) noise=(?P<noise>\S+) "
    r"seed=(?P<seed>\d+) epochs=(?P<epochs>\d+)( branch_from=(?P<branch_from>\S+))?$"
)


def dry_run(*args: str) -> list[dict[str, str]]:
    out = d2sr("experiment", *args, "--dry-run")
    assert out.returncode == 0, out.stderr
    settings, *lines = out.stdout.strip().splitlines()
    assert settings.startswith("# ") and " on " in settings, settings  # what the runs train with
    parsed = [LINE.match(line) for line in lines if not line.startswith("grid: ")]
    assert all(parsed), lines
    return [m.groupdict() for m in parsed if m]


def test_noise_dry_run_is_fig5_with_five_seeds_and_branches() -> None:
    runs = dry_run("noise")
    assert len(runs) == 5 * 5  # per seed: one prefix, Dense, D2S, D2SR with noise, Dense without
    assert {r["seed"] for r in runs} == {"0", "1", "2", "3", "4"}
    for seed in range(5):
        mine = {Path(r["run"]).name: r for r in runs if r["seed"] == str(seed)}
        prefix = f"runs/noise/prefix-s{seed}"
        assert mine[f"prefix-s{seed}"] == {
            "run": prefix, "method": "dense", "dense_reward": "r2", "noise": "0.01", "seed": str(seed),
            "epochs": "150", "branch_from": None,
        }  # fmt: skip
        for label, m in (("dense", "dense"), ("d2s", "d2s"), ("d2sr", "d2sr")):
            run = mine[f"{label}-s{seed}"]
            assert (run["method"], run["noise"], run["epochs"], run["branch_from"]) == (m, "0.01", "300", prefix)
        alone = mine[f"no-noise-s{seed}"]  # nothing to share: trained from scratch
        assert (alone["method"], alone["noise"], alone["dense_reward"], alone["branch_from"]) == (
            "dense",
            "0",
            "r2",
            None,
        )


@pytest.mark.parametrize(
    ("name", "methods"),
    [
        ("baselines", {"dense", "sparse", "d2s", "d2sr"}),
        ("ablation", {"d2s", "d2s-recompute", "d2s-reset", "d2sr"}),
        ("dense-rewards", {"d2sr", "sparse"}),
    ],
)
def test_each_table_is_the_papers(name: str, methods: set[str]) -> None:
    runs = dry_run(name, "--seeds", "1")
    own = [r for r in runs if not Path(r["run"]).name.startswith("prefix")]
    assert {r["method"] for r in own} == methods
    assert all(r["branch_from"] is None for r in own if r["method"] == "sparse")
    if name == "dense-rewards":  # each dense reward has one D2SR: no prefix to share, all from scratch
        assert len(own) == len(runs) == 5 and not any(r["branch_from"] for r in runs)
        assert {r["dense_reward"] for r in own if r["method"] == "d2sr"} == {"r1", "r2", "r3", "r4"}
    else:
        assert all(Path(r["branch_from"]).name == "prefix-s0" for r in own if r["method"] != "sparse")


def test_push_120_runs_seed_after_seed_with_dense_and_d2s_on_three() -> None:
    runs = dry_run("push-120")  # its protocol: 120 epochs, the switch after 40
    names = [Path(r["run"]).name for r in runs]
    per_seed = ["prefix", "d2sr", "sparse", "dense", "d2s"]
    expected = [f"{label}-s{s}" for s in range(3) for label in per_seed]
    expected += [f"{label}-s{s}" for s in (3, 4) for label in per_seed[:3]]
    assert names == expected  # a seed's runs together: its prefix's checkpoint is needed only for a while
    for r in runs:
        name = Path(r["run"]).name
        prefix = f"prefix-s{r['seed']}"
        assert r["epochs"] == ("40" if name == prefix else "120")
        assert (r["branch_from"] and Path(r["branch_from"]).name) == (
            None if name in (prefix, f"sparse-s{r['seed']}") else prefix
        )


def test_no_branch_trains_every_run_from_scratch() -> None:
    runs = dry_run("baselines", "--seeds", "2", "--no-branch")
    assert len(runs) == 8 and not any(r["branch_from"] for r in runs)
    assert not any(Path(r["run"]).name.startswith("prefix") for r in runs)
    assert dry_run("baselines", "--seeds", "2", "--no-branch", "--branch") == dry_run("baselines", "--seeds", "2")
    for pair in ("--no-dry-run", "--no-status", "--no-no-branch"):  # one flag where one is meant
        out = d2sr("experiment", "baselines", pair)
        assert out.returncode == 2 and f"Unrecognized options: {pair}" in out.stderr, out.stderr


def test_plan_covers_every_variant_of_every_table() -> None:
    for name, experiment in EXPERIMENTS.items():
        cfg = parse_args(ExperimentConfig, [name, "--seeds", "2", "--seed", "3"], prog="t")
        names = {r.name for r in plan(cfg)}
        assert {f"{v.label}-s{s}" for v in experiment.variants for s in (3, 4)} <= names


def test_adaptive_gains_the_samples_and_warmup_variants_and_variants_picks_some() -> None:
    """The two variants of the sample-quality trigger and the reset warm-up, on 3 seeds; a subset
    branches from the prefixes the whole experiment would (here shared by D2SR and D2SR-warmup)."""
    from d2sr.experiments.reuse import planned_settings

    args = ["adaptive", "--seeds", "4", "--epochs", "120", "--switch-epoch", "40"]
    cfg = parse_args(ExperimentConfig, [*args, "--variants", "d2sr-samples", "d2sr-warmup"], prog="t")
    runs = {r.name: r for r in plan(cfg)}
    assert list(runs) == ["prefix-s0", "prefix-s1", "prefix-s2"] + [
        f"{label}-s{s}" for s in range(3) for label in ("d2sr-samples", "d2sr-warmup")
    ]
    samples, warmup, prefix = runs["d2sr-samples-s1"], runs["d2sr-warmup-s1"], runs["prefix-s1"]
    assert (samples.switch_trigger, samples.branch_from, warmup.branch_from) == ("samples", None, "prefix-s1")
    train = {name: planned_settings(cfg, runs[name])["train"] for name in ("d2sr-samples-s1", "d2sr-warmup-s1")}
    assert train["d2sr-samples-s1"]["switch_epoch"] == 80  # the backstop: twice the switch epoch
    assert train["d2sr-warmup-s1"]["reset_warmup_updates"] == 20_000 and train["d2sr-warmup-s1"]["switch_epoch"] == 40
    assert planned_settings(cfg, prefix)["train"]["reset_warmup_updates"] == 0  # the shared prefix is plain
    # Without --variants the same prefixes, and every other variant too.
    whole = {r.name: r for r in plan(parse_args(ExperimentConfig, args, prog="t"))}
    assert whole["d2sr-warmup-s1"] == warmup and "d2sr-plateau-s3" in whole and "d2sr-warmup-s3" not in whole
    # FetchReach has no object to move: its samples trigger counts goal-reaching episodes, and says so.
    reach = plan(parse_args(ExperimentConfig, [*args, "--env", "FetchReach-v4"], prog="t"))
    assert next(r for r in reach if r.name == "d2sr-samples-s0").variant_settings == (
        "train.switch_samples_kind=reached",
    )
    # A variant's own settings go over --set and --sweep instead of clashing with them; the
    # backstop doubles the switch epoch --set gives.
    given = ["--set", "train.switch_epoch=50", "--sweep", "train.reset_warmup_updates=0,500"]
    swept = parse_args(ExperimentConfig, [*args, *given], prog="t")
    runs = {r.name: r for r in plan(swept)}
    samples, warmup = runs["d2sr-samples-reset_warmup_updates500-s0"], runs["d2sr-warmup-reset_warmup_updates500-s0"]
    assert planned_settings(swept, samples)["train"]["switch_epoch"] == 100
    assert planned_settings(swept, warmup)["train"]["reset_warmup_updates"] == 20_000


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--variants", "d2sr", "nope"], "--variants nope: baselines has dense, sparse, d2s, d2sr"),
        (["--parallel", "0"], "parallel must be > 0"),
        (["--resume", "runs/x"], "resumes and branches its runs itself"),
        (["--switch-epoch", "300"], "branching needs 0 < switch_epoch < epochs"),
        (["--seeds", "0"], "seeds must be > 0"),
        (["--status", "--dry-run"], "--dry-run and --status: give one of them"),
    ],
)
def test_bad_arguments_fail_before_anything_starts(tmp_path: Path, args: list[str], message: str) -> None:
    out = d2sr("experiment", "baselines", "--runs-dir", str(tmp_path), *args)
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert not any(tmp_path.iterdir())


def first_row(run_dir: Path) -> dict[str, str]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return next(csv.DictReader(f))


@pytest.mark.slow
def test_baselines_two_seeds_in_parallel_branch_from_one_prefix_and_report(tmp_path: Path) -> None:
    # D2SR and Sparse only (and their prefixes): the branches' shared start is checked on the
    # ablation's four, below; six runs here instead of ten keep the parallel path in reach of CI.
    args = ["baselines", "--seeds", "2", "--parallel", "2", "--evaluate-episodes", "2", "--variants", "d2sr", "sparse",
            *tiny_args(tmp_path)]  # fmt: skip
    first = d2sr("experiment", *args)
    assert first.returncode == 0, first.stdout + first.stderr
    root = tmp_path / "baselines"
    for seed in (0, 1):
        prefix, branch = root / f"prefix-s{seed}", root / f"d2sr-s{seed}"
        start = json.loads((branch / "branch.json").read_text())
        assert start["replay_episodes"] > 0 and start["epoch"] == 1 and Path(start["branch_from"]) == prefix
        # Its first own epoch is the one after the switch, already sparse.
        assert first_row(branch)["epoch"] == "2" and first_row(branch)["phase"] == "sparse"
        assert first_row(branch)["trigger"] == "switch: switch epoch 1 reached"  # at its start, recorded
        assert yaml.safe_load((root / f"sparse-s{seed}" / "config.yaml").read_text())["train"]["branch_from"] is None
        assert first_row(root / f"sparse-s{seed}")["epoch"] == "1"
    assert not any((root / f"{m}-s0").exists() for m in ("dense", "d2s"))  # not among --variants

    # Independent streams: a branch draws no episode of its prefix, and seed 0 none of seed 1.
    def env_seeds(run: str) -> list[int]:
        return [parse(Episode, e.data).seed for log in episode_logs(root / run) for e in read_episodes(log)]

    for seed in (0, 1):
        prefix, branch = env_seeds(f"prefix-s{seed}"), env_seeds(f"d2sr-s{seed}")
        assert prefix and branch and len(set(prefix + branch)) == len(prefix + branch)
    seeds = {seed: {s for r in ("prefix", "d2sr", "sparse") for s in env_seeds(f"{r}-s{seed}")} for seed in (0, 1)}
    assert not seeds[0] & seeds[1]
    assert (root / "baselines.png").read_bytes()[:4] == b"\x89PNG"
    report = (root / "report.md").read_text()
    assert "D2SR" in report and "Sparse" in report

    # --evaluate-episodes: every finished run but the prefixes is evaluated and ships its policy.
    for name in (f"{m}-s{seed}" for m in ("d2sr", "sparse") for seed in (0, 1)):
        evaluation = json.loads((root / name / "evaluation.json").read_text())
        assert evaluation["episodes"] == 2 and evaluation["policy"] == "checkpoint", evaluation
        assert (root / name / "policy.pt").is_file()
    assert not any((root / f"prefix-s{seed}" / "evaluation.json").exists() for seed in (0, 1))

    again = d2sr("experiment", *args)
    assert again.returncode == 0, again.stderr
    assert again.stdout.count("finished, kept") == 6  # 2 prefixes + 4 runs


@pytest.mark.slow
def test_submitit_local_executor_runs_the_slurm_path(tmp_path: Path) -> None:
    args = ["ablation", "--seeds", "1", "--launcher", "submitit-local", *tiny_args(tmp_path)]
    out = d2sr("experiment", *args)
    assert out.returncode == 0, out.stdout + out.stderr
    root = tmp_path / "ablation"
    assert out.stdout.count("submitted as job") == 5  # the prefix, then its four branches
    branches = {label: root / f"{label}-s0" for label in ("d2s", "d2s-recompute", "d2s-reset", "d2sr")}
    starts = {label: json.loads((d / "branch.json").read_text()) for label, d in branches.items()}
    # Every branch starts from the identical buffer, networks and normaliser of its prefix.
    assert len({(s["replay_episodes"], s["weights_sha256"], s["normalizer_sha256"]) for s in starts.values()}) == 1
    assert {Path(s["branch_from"]) for s in starts.values()} == {root / "prefix-s0"}
    # Their first own epoch is the one after the switch, and their settings differ only by method.
    configs = {label: yaml.safe_load((d / "config.yaml").read_text())["train"] for label, d in branches.items()}
    own = ("run", "method", "hub")  # what differs by design: the name, the method, a free port
    for label, d in branches.items():
        assert first_row(d)["epoch"] == "2"
        assert {k: v for k, v in configs[label].items() if k not in own} == {
            k: v for k, v in configs["d2sr"].items() if k not in own
        }
    assert (root / "report.md").is_file() and (root / "submitit").is_dir()


FAKE_SBATCH = """#!/bin/sh
# sbatch as a cluster's would answer: keeps each submission script, prints increasing job ids.
n=$(( $(cat "$FAKE_SLURM/next" 2>/dev/null || echo 100) + 1 ))
echo "$n" > "$FAKE_SLURM/next"
cp "$1" "$FAKE_SLURM/$n.sh"
echo "Submitted batch job $n"
"""


def fake_slurm(tmp_path: Path) -> tuple[dict[str, str], Path]:
    """A PATH with a fake sbatch, squeue (the jobs listed in <dir>/queue) and srun (never run:
    submitit only looks for it), and the folder the submissions land in."""
    bin_dir, jobs = tmp_path / "fake-bin", tmp_path / "fake-slurm"
    bin_dir.mkdir()
    jobs.mkdir()
    scripts = {
        "sbatch": FAKE_SBATCH,
        "squeue": '#!/bin/sh\ncat "$FAKE_SLURM/queue" 2>/dev/null\n',
        "srun": "#!/bin/sh\nexit 1\n",
    }
    for name, text in scripts.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "FAKE_SLURM": str(jobs)}
    return env, jobs


def dependencies(script: Path) -> list[str]:
    return re.findall(r"^#SBATCH --dependency=(\S+)$", script.read_text(), re.MULTILINE)


def test_slurm_submits_branches_after_their_prefix_and_returns_without_waiting(tmp_path: Path) -> None:
    env, jobs = fake_slurm(tmp_path)
    args = ["ablation", "--seeds", "1", "--launcher", "slurm", *tiny_args(tmp_path)]
    started = time.monotonic()
    out = d2sr("experiment", *args, env=env, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert time.monotonic() - started < 60  # nothing trained: the jobs are Slurm's now
    root = tmp_path / "ablation"
    submitted = dict(re.findall(r"^(\S+): submitted as job (\d+)", out.stdout, re.MULTILINE))
    assert list(submitted) == ["prefix-s0", "d2s-s0", "d2s-recompute-s0", "d2s-reset-s0", "d2sr-s0"]
    prefix = submitted["prefix-s0"]
    assert sorted(p.name for p in jobs.glob("*.sh")) == sorted(f"{job}.sh" for job in submitted.values())
    assert dependencies(jobs / f"{prefix}.sh") == []  # the prefix starts at once
    for name, job in submitted.items():
        script = (jobs / f"{job}.sh").read_text()
        assert "d2sr-ablation" in script and "#SBATCH --cpus-per-task=8" in script
        if name != "prefix-s0":  # each branch once the prefix's job has succeeded, cancelled if it fails
            assert dependencies(jobs / f"{job}.sh") == [f"afterok:{prefix}"]
            assert "#SBATCH --kill-on-invalid-dep=yes" in script
        assert (root / ".plan" / f"{name}.job").read_text().strip() == job
    assert not any((root / name).exists() for name in submitted)  # no run trained here
    assert not (root / "report.md").exists() and "d2sr report" in out.stdout

    # Again while Slurm still lists them: nothing is submitted twice.
    (jobs / "queue").write_text("\n".join(submitted.values()) + "\n")
    again = d2sr("experiment", *args, env=env, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "submitted as job" not in again.stdout and again.stdout.count("still queued as job") == 5
    # Only the prefix still queued (its branches cancelled): they go again, after the same prefix job.
    (jobs / "queue").write_text(f"{prefix}\n")
    third = d2sr("experiment", *args, env=env, timeout=120)
    assert third.returncode == 0, third.stdout + third.stderr
    resubmitted = dict(re.findall(r"^(\S+): submitted as job (\d+)", third.stdout, re.MULTILINE))
    assert sorted(resubmitted) == sorted(set(submitted) - {"prefix-s0"})
    assert all(dependencies(jobs / f"{job}.sh") == [f"afterok:{prefix}"] for job in resubmitted.values())

    # What --status shows on the login node meanwhile: every run pending, with its job.
    status = d2sr("experiment", *args, "--status", env=env, timeout=120)
    assert status.returncode == 0, status.stderr
    for name, job in {**submitted, **resubmitted}.items():
        line = next(line for line in status.stdout.splitlines() if line.startswith(f"{name} "))
        assert line.split()[1] == "pending" and line.endswith(f"slurm job {job}"), line


def test_slurm_without_srun_is_refused_before_anything_is_submitted(tmp_path: Path) -> None:
    env, jobs = fake_slurm(tmp_path)
    (tmp_path / "fake-bin" / "srun").unlink()
    env["PATH"] = str(tmp_path / "fake-bin")  # sbatch and squeue, no srun: not a Slurm node
    out = d2sr("experiment", "ablation", "--seeds", "1", "--launcher", "slurm", *tiny_args(tmp_path), env=env)
    assert out.returncode == 2 and 'error: --launcher slurm: Could not detect "srun"' in out.stderr, out.stderr
    assert not list(jobs.iterdir()) and not (tmp_path / "ablation").exists()


def test_an_existing_run_with_other_settings_is_refused_before_anything_starts(tmp_path: Path) -> None:
    from d2sr.experiments import resolved_settings

    args = ["adaptive", "--seeds", "1", *tiny_args(tmp_path)]
    cfg = parse_args(ExperimentConfig, [*args], prog="t")
    run = next(r for r in plan(cfg) if r.name == "sparse-s0")
    run_dir = tmp_path / "adaptive" / "sparse-s0"
    run_dir.mkdir(parents=True)

    def store(edit: Callable[[dict], None]) -> subprocess.CompletedProcess:
        settings = resolved_settings(cfg, run)  # the tables `d2sr train` writes to config.yaml
        settings["train"].update(hub="tcp/127.0.0.1:1", epochs=1, torch_threads=2)  # where and how long: free to differ
        edit(settings)
        (run_dir / "config.yaml").write_text(yaml.safe_dump(settings))
        return d2sr("experiment", *args, "--dry-run")

    assert store(lambda s: None).returncode == 0
    # A run from before a setting existed ran at its default, which is what is planned.
    assert store(lambda s: s["train"].pop("resets")).returncode == 0

    out = store(lambda s: s["train"].update(updates_per_episode=40.0))
    assert out.returncode == 2 and "train.updates_per_episode: has 40.0, planned 6.25" in out.stderr, out.stderr
    assert "sparse-s0" in out.stderr and "another --root" in out.stderr
    # A service setting the --config file sets (TINY's learner batch 32) is compared as resolved.
    out = store(lambda s: s["learner"].update(batch_size=256))
    assert out.returncode == 2 and "learner.batch_size: has 256, planned 32" in out.stderr, out.stderr
    out = store(lambda s: s["train"].update(method="d2sr"))
    assert out.returncode == 2 and "train.method: has 'd2sr', planned 'sparse'" in out.stderr
    assert sorted(p.name for p in (tmp_path / "adaptive").iterdir()) == ["sparse-s0"]  # nothing planned or started


def test_a_config_file_setting_no_service_has_fails_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[replay]\nsample_ratio = 100.0\n")
    out = d2sr("experiment", "baselines", "--runs-dir", str(tmp_path), "--config", str(bad))
    assert out.returncode == 2 and f"error: {bad}: unknown replay setting 'sample_ratio'" in out.stderr, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def _stored_run(cfg: ExperimentConfig, name: str, epochs: int, *large: str) -> Path:
    """A run directory as a fresh clone of a results folder holds it: the planned settings and
    `epochs` rows of metrics.csv, plus only the large files named (checkpoint.pt, episodes.mcap)."""
    from d2sr.experiments import resolved_settings

    run = next(r for r in plan(cfg) if r.name == name)
    run_dir = cfg.experiment_dir / name
    run_dir.mkdir(parents=True)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(resolved_settings(cfg, run)))
    rows = [f"{e},{e * 100},0.0,0,dense" for e in range(1, epochs + 1)]
    (run_dir / "metrics.csv").write_text("\n".join(["epoch,env_steps,test_success,switched,phase", *rows]) + "\n")
    for name_ in large:
        (run_dir / name_).write_bytes(b"")
    return run_dir


def test_a_stopped_run_without_its_large_files_is_set_aside_and_starts_again(tmp_path: Path) -> None:
    from d2sr.core.run_dir import missing_to_resume
    from d2sr.experiments import train_argv

    cfg = parse_args(ExperimentConfig, ["baselines", "--seeds", "1", *tiny_args(tmp_path)], prog="t")
    runs = {r.name: r for r in plan(cfg)}
    root = cfg.experiment_dir
    whole = _stored_run(cfg, "sparse-s0", 1, "checkpoint.pt", "episodes.mcap")
    assert missing_to_resume(whole) is None
    assert "--resume" in train_argv(cfg, runs["sparse-s0"], None)  # it goes on where it stopped

    # On a new machine: its small files committed, its checkpoint and episodes left behind.
    (whole / "checkpoint.pt").unlink()
    assert missing_to_resume(whole) == "no checkpoint.pt there after 1 epochs"
    argv = train_argv(cfg, runs["sparse-s0"], None)
    assert "--resume" not in argv and not whole.exists()  # a fresh start, under its own name
    aside = root / ".plan" / "sparse-s0.set-aside-1"
    assert sorted(p.name for p in aside.iterdir()) == ["config.yaml", "episodes.mcap", "metrics.csv"]  # kept, not lost

    # A checkpoint without the episodes would go on from an empty buffer: not the run it was.
    _stored_run(cfg, "sparse-s0", 2, "checkpoint.pt")
    assert missing_to_resume(whole) == "no episodes*.mcap there after 2 epochs (its replay's contents)"
    assert "--resume" not in train_argv(cfg, runs["sparse-s0"], None)
    assert (root / ".plan" / "sparse-s0.set-aside-2").is_dir()

    # Nor is a run in training moved from under its `d2sr train` (no checkpoint before its first epoch).
    import fcntl

    _stored_run(cfg, "sparse-s0", 1)
    with open(whole / ".lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert "--resume" in train_argv(cfg, runs["sparse-s0"], None) and whole.is_dir()

    # A branch stopped before its first epoch starts from its prefix's checkpoint: it resumes,
    # unless its replay had stored episodes of its own already (no fresh branch has those).
    _stored_run(cfg, "prefix-s0", 1, "checkpoint.pt", "episodes.mcap")
    branch = root / "d2sr-s0"
    branch.mkdir()
    settings = yaml.safe_load((root / "prefix-s0" / "config.yaml").read_text())
    settings["train"]["branch_from"] = str(root / "prefix-s0")
    (branch / "config.yaml").write_text(yaml.safe_dump(settings))
    (branch / "metrics.csv").write_text("epoch,env_steps,test_success,switched,phase\n")  # a header, no epoch
    assert missing_to_resume(branch) is None
    (branch / "episodes.mcap").write_bytes(b"")
    assert missing_to_resume(branch) == "episodes of its own but no checkpoint.pt (stopped in its first epoch)"
    (branch / "metrics.csv").write_text("epoch,env_steps\n1,x\n")
    assert missing_to_resume(branch).startswith("its metrics.csv cannot be read")


def test_what_a_run_has_trained_is_its_last_rows_epoch_and_env_steps(tmp_path: Path) -> None:
    from d2sr.core.run_dir import trained, trained_epochs

    run_dir = tmp_path / "r"
    assert trained(run_dir) == (0, 0)  # no folder: nothing trained, a fresh start
    run_dir.mkdir()
    header = "epoch,env_steps,test_success,switched\n"
    (run_dir / "metrics.csv").write_text(header)
    assert trained(run_dir) == (0, 0)  # stopped before its first epoch
    (run_dir / "metrics.csv").write_text(header + "1,2500,0.1,0\n2,5000,0.2,1\n")
    assert trained(run_dir) == (2, 5000) and trained_epochs(run_dir) == 2  # where a resume's progress starts
    (run_dir / "metrics.csv").write_text("epoch,test_success\n3,0.5\n")
    assert trained(run_dir) == (0, 0)  # no env_steps column: unreadable, not half read


def test_d2sr_train_refuses_a_resume_that_would_not_be_the_run_it_was(tmp_path: Path) -> None:
    cfg = parse_args(ExperimentConfig, ["baselines", "--seeds", "1", *tiny_args(tmp_path)], prog="t")
    run_dir = _stored_run(cfg, "sparse-s0", 3, "episodes.mcap")
    out = d2sr("train", "--resume", str(run_dir))
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"--resume {run_dir}: no checkpoint.pt there after 3 epochs, so it cannot go on" in out.stderr
    assert not (run_dir / "logs").exists()  # refused before anything started


def test_branches_of_a_finished_prefix_without_its_large_files_say_so_and_train_nothing(tmp_path: Path) -> None:
    args = ["ablation", "--seeds", "1", *tiny_args(tmp_path)]
    cfg = parse_args(ExperimentConfig, args, prog="t")
    _stored_run(cfg, "prefix-s0", 1, "episodes.mcap")  # finished (switch after epoch 1), no checkpoint
    out = d2sr("experiment", *args, timeout=120)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "prefix-s0: finished, kept" in out.stdout
    missing = "its prefix prefix-s0 has no checkpoint.pt there; a branch starts from its checkpoint and episode logs"
    for label in ("d2s", "d2s-recompute", "d2s-reset", "d2sr"):
        assert f"{label}-s0: cannot start: {missing}" in out.stdout + out.stderr
        assert not (cfg.experiment_dir / f"{label}-s0").exists()


def test_the_experiments_report_covers_its_own_finished_runs_and_leaves_a_shared_root_alone(tmp_path: Path) -> None:
    args = ["ablation", "--seeds", "1", *tiny_args(tmp_path)]
    cfg = parse_args(ExperimentConfig, args, prog="t")
    root = cfg.experiment_dir
    for run in plan(cfg):  # every planned run finished already: kept, nothing trains
        run_dir = _stored_run(cfg, run.name, run.epochs)
        if run.branch_from:
            settings = yaml.safe_load((run_dir / "config.yaml").read_text())
            settings["train"]["branch_from"] = str(root / run.branch_from)
            (run_dir / "config.yaml").write_text(yaml.safe_dump(settings))
    foreign = root / "d2sr-warmup-s0"  # another experiment's run in the same root
    shutil.copytree(root / "d2sr-s0", foreign)
    out = d2sr("experiment", *args, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"wrote {root / 'ablation' / 'ablation.png'}" in out.stdout
    assert not (root / "report.md").exists()  # the root's own report is not overwritten
    runs = {line.split(" | ")[0].lstrip("| ") for line in (root / "ablation" / "report.md").read_text().splitlines()}
    assert {"d2sr-s0", "d2s-s0", "prefix-s0 (prefix)"} <= runs and "d2sr-warmup-s0" not in runs

    shutil.rmtree(foreign)
    again = d2sr("experiment", *args, timeout=180)
    assert again.returncode == 0 and f"wrote {root / 'ablation.png'}" in again.stdout, again.stdout + again.stderr


@pytest.mark.parametrize(
    ("name", "env", "epochs", "seeds"),
    [
        ("push-120", "FetchPush-v4", 120, 5),
        ("pick-200", "FetchPickAndPlace-v4", 200, 5),
        ("push-ablation", "FetchPush-v4", 120, 3),
    ],
)
def test_a_named_plan_brings_its_protocol_and_options_override_it(
    tmp_path: Path, name: str, env: str, epochs: int, seeds: int
) -> None:
    """`d2sr experiment pick-200` alone trains what docs/results.md specifies (batch 256, the
    switch after 40, 30 test episodes, 100-episode evaluations); a flag, the --config file and
    --set each win over the plan."""
    from d2sr.experiments import planned_settings, resolved_settings

    cfg = parse_args(ExperimentConfig, [name, "--runs-dir", str(tmp_path)], prog="t")
    assert (cfg.env, cfg.seeds, cfg.profile) == (env, seeds, "cpu")
    assert (cfg.switch.epochs, cfg.switch.switch_epoch) == (epochs, 40)
    assert cfg.evaluate_episodes == 100 and cfg.rate.updates_per_episode == 40 and cfg.switch.target_clip == "reward"
    runs = plan(cfg)
    assert {r.epochs for r in runs} == {40, epochs} and len({r.seed for r in runs}) == seeds
    resolved = resolved_settings(cfg, runs[-1])
    assert resolved["learner"]["eval_episodes"] == 30 and resolved["learner"]["batch_size"] == 256
    assert planned_settings(cfg, runs[-1])["learner"]["eval_episodes"] == 30  # in the run's own settings file

    given = tmp_path / "mine.toml"
    given.write_text("[learner]\neval_episodes = 5\n[train]\nseeds = 2\n")
    mine = parse_args(
        ExperimentConfig,
        [name, "--runs-dir", str(tmp_path), "--epochs", "60", "--profile", "paper", "--config", str(given)],
        prog="t",
    )
    assert (mine.switch.epochs, mine.profile, mine.seeds, mine.switch.switch_epoch) == (60, "paper", 2, 40)
    assert resolved_settings(mine, plan(mine)[-1])["learner"]["eval_episodes"] == 5
    assert resolved_settings(mine, plan(mine)[-1])["learner"]["batch_size"] == 2048
    set_ = parse_args(
        ExperimentConfig, [name, "--runs-dir", str(tmp_path), "--set", "learner.eval_episodes=7"], prog="t"
    )
    assert resolved_settings(set_, plan(set_)[-1])["learner"]["eval_episodes"] == 7


def test_the_dry_run_names_what_the_plan_trains_with() -> None:
    out = d2sr("experiment", "pick-200", "--seeds", "1", "--epochs", "150", "--dry-run")
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[0] == (
        "# pick-200 on FetchPickAndPlace-v4, profile cpu: 150 epochs, switch after epoch 40, 1 seed; "
        "each finished run evaluated on 100 episodes; learner.eval_episodes=30"
    )
