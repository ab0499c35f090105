"""Stage an experiment's runs for git, so a session on a new machine can go on with them.

    python tools/track_runs.py docs/results/pick-200 [docs/results/push-ablation ...] [--release-prefixes]

Long experiments outlive the machine that runs them, and a new machine gets only what was
committed. For each run directory under each ROOT this stages:
- its small files (config.yaml, metrics.csv, curve.png, branch.json, evaluation.json, policy.pt);
- for a run still in progress (no evaluation.json yet) and for a dense prefix (its branches start
  from it), its checkpoint.pt and episode logs (*.mcap), force-added since .gitignore keeps them
  out elsewhere: `d2sr experiment` resumes the run from them;
- for a finished run, the removal of those from the index (history keeps them; the files stay on
  disk). `--release-prefixes` does the same for the prefixes, once every branch of them is done.
Nothing is committed: review with `git status`, then commit.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

SMALL_FILES = ("config.yaml", "metrics.csv", "curve.png", "branch.json", "evaluation.json", "policy.pt")
RESUME_FILES = ("checkpoint.pt", "*.mcap")
FINISHED_MARK = "evaluation.json"
"""`d2sr experiment` evaluates each run as it finishes; a run without it may still be resumed."""
PREFIX = "prefix-"

log = logging.getLogger("track_runs")


def git(*args: str) -> None:
    subprocess.run(["git", *args], check=True)


def tracked(paths: list[Path]) -> list[Path]:
    """The paths of `paths` that the index holds."""
    if not paths:
        return []
    out = subprocess.run(["git", "ls-files", "--", *map(str, paths)], check=True, capture_output=True, text=True)
    held = set(out.stdout.split())
    return [p for p in paths if str(p) in held]


def stage_run(run: Path, release_prefixes: bool) -> str:
    """Stage one run directory as described above; what was done, for the summary line."""
    small = [run / name for name in SMALL_FILES if (run / name).is_file()]
    resume = sorted(p for pattern in RESUME_FILES for p in run.glob(pattern) if p.is_file())
    if small:
        git("add", "-f", "--", *map(str, small))
    prefix = run.name.startswith(PREFIX)
    keep = (prefix and not release_prefixes) or (not prefix and not (run / FINISHED_MARK).is_file())
    if keep:
        if resume:
            git("add", "-f", "--", *map(str, resume))
        mb = sum(p.stat().st_size for p in resume) / 1e6
        return f"{run.name}: {'prefix' if prefix else 'in progress'}, resume files tracked ({mb:.0f} MB)"
    if released := tracked(resume):
        git("rm", "--cached", "--quiet", "--", *map(str, released))
    return f"{run.name}: finished, small files only" + (f" ({len(released)} resume files released)" if released else "")


def main(roots: list[Path], release_prefixes: bool) -> int:
    for root in roots:
        if not root.is_dir():
            log.error("%s: no such experiment folder", root)
            return 2
    for root in roots:
        for run in sorted(p for p in root.iterdir() if p.is_dir() and (p / "config.yaml").is_file()):
            print(stage_run(run, release_prefixes))
    return 0


if __name__ == "__main__":
    logging.basicConfig(format="%(levelname)s %(message)s")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", nargs="+", type=Path, metavar="ROOT", help="an experiment's folder of runs")
    parser.add_argument(
        "--release-prefixes", action="store_true", help="untrack the prefixes' resume files too (all branches done)"
    )
    args = parser.parse_args()
    sys.exit(main(args.roots, args.release_prefixes))
