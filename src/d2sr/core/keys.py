"""Every Zenoh key expression of d2sr (docs/design.md §6), built here and nowhere else."""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "d2sr"
_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")
ROLES = ("actor", "replay", "learner", "operator")


class KeyNameError(ValueError):
    pass


def check_chunk(value: str, what: str) -> str:
    """`value` if it is one key chunk made of letters, digits, '_', '.', '-'; else an error.

    Zenoh forbids '/', '*', '$', '?', '#' and empty chunks; the stricter alphabet also keeps
    run names usable as directory names.
    """
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        raise KeyNameError(
            f"invalid {what} {value!r}: use one key chunk of letters, digits, '_', '.' or '-' (no '/', '*', '$', '?', '#')"
        )
    return value


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    run: str = "default"

    def __post_init__(self) -> None:
        check_chunk(self.run, "run name")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run}"

    def episodes(self, actor_id: str) -> str:
        return f"{self.root}/episodes/{check_chunk(actor_id, 'actor id')}"

    @property
    def all_episodes(self) -> str:
        return f"{self.root}/episodes/*"

    @property
    def replay_sample(self) -> str:
        return f"{self.root}/replay/sample"

    @property
    def replay_stats(self) -> str:
        return f"{self.root}/replay/stats"

    @property
    def replay_phase(self) -> str:
        return f"{self.root}/replay/phase"

    @property
    def replay_warmup(self) -> str:
        """Where a learner that reset asks for warm-up updates beyond the ratio (Warmup)."""
        return f"{self.root}/replay/warmup"

    @property
    def replay_flow(self) -> str:
        """The rate limiter's pause signal to actors (FlowControl)."""
        return f"{self.root}/replay/flow"

    @property
    def weights(self) -> str:
        return f"{self.root}/weights"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    @property
    def eval(self) -> str:
        return f"{self.root}/eval"

    def evaluate(self, actor_id: str) -> str:
        """Where the learner asks one actor worker for test episodes (EvalRequest)."""
        return f"{self.root}/evaluate/{check_chunk(actor_id, 'actor id')}"

    @property
    def metrics(self) -> str:
        return f"{self.root}/metrics"

    def actor_status(self, actor_id: str) -> str:
        return f"{self.root}/actor_status/{check_chunk(actor_id, 'actor id')}"

    @property
    def all_actor_status(self) -> str:
        return f"{self.root}/actor_status/*"

    def alive(self, role: str, ident: str) -> str:
        if role not in ROLES:
            raise KeyNameError(f"unknown role {role!r}; one of {ROLES}")
        return f"{self.root}/alive/{role}/{check_chunk(ident, 'id')}"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/**"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(role, id) of a liveliness key of this run, else None."""
        parts = key.split("/")
        if len(parts) == 5 and parts[:3] == [PREFIX, self.run, "alive"]:
            return parts[3], parts[4]
        return None

    def actor_id_of(self, episode_key: str) -> str | None:
        """The actor id of an episodes key of this run, else None."""
        parts = episode_key.split("/")
        if len(parts) == 4 and parts[:3] == [PREFIX, self.run, "episodes"]:
            return parts[3]
        return None

    def as_own_episode_key(self, logged_key: str) -> str:
        """An episodes key logged by any run (a branch loads its prefix's log) as this run's key;
        anything else is returned unchanged, for the replay to reject."""
        parts = logged_key.split("/")
        if len(parts) == 4 and parts[0] == PREFIX and parts[2] == "episodes":
            return self.episodes(parts[3])
        return logged_key
