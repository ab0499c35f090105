from __future__ import annotations

import pytest
import zenoh

from d2sr.core.keys import KeyNameError, Keys


def test_design_key_expressions() -> None:
    k = Keys("exp1")
    assert k.episodes("host-0") == "d2sr/exp1/episodes/host-0"
    assert k.all_episodes == "d2sr/exp1/episodes/*"
    assert k.replay_sample == "d2sr/exp1/replay/sample"
    assert k.replay_stats == "d2sr/exp1/replay/stats"
    assert k.replay_phase == "d2sr/exp1/replay/phase"
    assert k.weights == "d2sr/exp1/weights"
    assert k.control == "d2sr/exp1/control"
    assert k.eval == "d2sr/exp1/eval"
    assert k.metrics == "d2sr/exp1/metrics"
    assert k.alive("actor", "host-0") == "d2sr/exp1/alive/actor/host-0"
    assert Keys().root == "d2sr/default"


def test_every_key_is_a_valid_zenoh_key_expression() -> None:
    k = Keys("r.un_1-x")
    for key in (
        k.episodes("a"), k.all_episodes, k.replay_sample, k.replay_stats, k.replay_phase, k.replay_flow,
        k.weights, k.control, k.eval, k.evaluate("a"), k.metrics, k.actor_status("a"), k.all_actor_status,
        k.alive("replay", "0"), k.all_alive,
    ):  # fmt: skip
        assert str(zenoh.KeyExpr(key)) == key


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a*", "$x", "a?b", "a#b", "a b", "é"])
def test_rejects_run_names_that_are_not_one_chunk(bad: str) -> None:
    with pytest.raises(KeyNameError, match="invalid run name"):
        Keys(bad)


def test_parsers_and_roles() -> None:
    k = Keys("r")
    assert k.actor_id_of("d2sr/r/episodes/h-1") == "h-1"
    assert k.actor_id_of("d2sr/other/episodes/h-1") is None
    assert k.parse_alive("d2sr/r/alive/learner/0") == ("learner", "0")
    with pytest.raises(KeyNameError, match="unknown role"):
        k.alive("robot", "0")
    with pytest.raises(KeyNameError, match="invalid actor id"):
        k.episodes("a/b")
