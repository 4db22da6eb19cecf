"""The contract's magnitude caps and its check of a trial file (``schemas.magnitudes``, ``schemas.trial_file``)."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from robots.cards import default_card
from schemas.errors import SpecError
from schemas.magnitudes import MAX_PARAM, MAX_STEP_COST, MAX_TRIAL_COST
from schemas.messages import TrialResult
from schemas.policy_params import LinearPolicyParams
from schemas.records import CARD_NAME, MIN_WALL_START_NS, StepRecord
from schemas.specs import GaitPolicySpec, LinearPolicySpec, parse_spec
from schemas.trial_file import MAX_REASONS, check_trial_file
from tests.helpers.trial_files import legacy, poisoned, rewritten, rollout_file, sized_file


def _spec(kind: str, bounds: list[list[float]]) -> str:
    return json.dumps({"name": "x", "robot": {"name": "cartpole"}, "task": {"name": "balance"},
                       "algorithm": {"kind": kind, "bounds": bounds}})


@pytest.mark.parametrize("kind", ["random", "bo"])
@pytest.mark.parametrize("bounds", [[[-1e308, 1e308]] * 4, [[0.0, 1.0], [0.0, 1.0], [0.0, 2e6], [0.0, 1.0]]])
def test_search_bounds_beyond_the_cap_are_refused_at_submit_naming_the_bound(kind, bounds):
    with pytest.raises(SpecError) as info:
        parse_spec(_spec(kind, bounds))
    i = 0 if bounds[0][0] < -MAX_PARAM else 2
    assert f"bounds[{i}]" in str(info.value) and "1e+06" in str(info.value)
    parse_spec(_spec(kind, [[-MAX_PARAM, MAX_PARAM]] * 4))  # the cap itself is allowed


def test_gains_and_policy_params_beyond_the_cap_are_refused_naming_the_entry():
    with pytest.raises(ValidationError, match=r"weights\[0\]\[2\]"):
        LinearPolicySpec(weights=[[0.0, 1.0, 1e300, 0.0]])
    with pytest.raises(ValidationError, match=r"bias\[0\]"):
        LinearPolicySpec(weights=[[0.0, 1.0, 1.0, 0.0]], bias=[-2e6])
    with pytest.raises(ValidationError, match=r"params\[7\]"):
        GaitPolicySpec(params=[0.0] * 7 + [1e7])
    with pytest.raises(ValidationError, match=r"W\[0\]\[1\]"):
        LinearPolicyParams(state_dim=2, angle_idx=[], u_max=[1.0], W=[[0.0, 1e308]], b=[0.0])
    with pytest.raises(ValidationError, match=r"u_max\[0\]"):
        LinearPolicyParams(state_dim=2, angle_idx=[], u_max=[1e9], W=[[0.0, 1.0]], b=[0.0])
    LinearPolicySpec(weights=[[MAX_PARAM, -MAX_PARAM]])


def test_costs_beyond_the_cap_are_refused_naming_the_field():
    with pytest.raises(ValidationError, match="total_cost"):
        TrialResult(total_cost=-1e308, success=False, steps=1, interaction_s=0.1)
    TrialResult(total_cost=MAX_TRIAL_COST, success=False, steps=1, interaction_s=0.1)
    with pytest.raises(ValidationError, match="cost"):
        StepRecord(step=1, t=0.1, state=[0.0], cost=MAX_STEP_COST * 10)
    with pytest.raises(ValidationError, match=r"state\.1"):
        StepRecord(step=1, t=0.1, state=[0.0, 1e10])


def test_a_real_trial_file_passes_and_agrees_with_its_result():
    _, traj, data = rollout_file(seed=3)
    assert check_trial_file(data, traj.result) == []
    assert check_trial_file(data, None) == []  # against its own summary
    result, big = sized_file(200_000)
    assert len(big) >= 200_000 and check_trial_file(big, result) == []


@pytest.mark.parametrize(("step", "field", "raw", "entry", "named"), [
    (2, "cost", "Infinity", None, "/trial/step record 2 (step 2): cost"),
    (2, "cost", "NaN", None, "(step 2): cost"),
    (4, "cost", "1e308", None, "(step 4): cost: Input should be less than or equal to 1000000000"),
    (1, "state", "-1e309", 0, "(step 1): state[0]"),
    (3, "action", "1e300", 0, "(step 3): action[0]"),
    (0, "t", "-1", None, "(step 0): t"),
    (2, "cost", "null", None, "step 2: cost must be present"),
    (0, "cost", "0.0", None, "step 0: cost must be absent at step 0"),
])
def test_a_poisoned_record_is_named_with_its_field(step, field, raw, entry, named):
    job, traj, _ = rollout_file(seed=1)
    reasons = check_trial_file(poisoned(job, traj, step, field, raw, entry), traj.result)
    assert reasons and any(named in r for r in reasons), reasons


def test_records_that_disagree_with_the_result_are_refused():
    job, traj, data = rollout_file(seed=2)
    assert traj.result is not None
    more = traj.result.model_copy(update={"total_cost": traj.result.total_cost + 0.5})
    reasons = check_trial_file(data, more)
    assert any("differs from the completion's result" in r for r in reasons)
    assert any("the step costs sum to" in r for r in reasons)
    fewer = traj.result.model_copy(update={"steps": traj.result.steps - 1})
    assert any("result.steps is" in r for r in check_trial_file(data, fewer))
    bent = poisoned(job, traj, 5, "cost", "0.987654321")  # a finite cost the result's total does not hold
    assert any("the step costs sum to" in r for r in check_trial_file(bent, traj.result))


def test_unreadable_and_unfinished_files_are_refused_and_reasons_are_bounded():
    _, traj, data = rollout_file(seed=4)
    assert check_trial_file(b"", traj.result)[0].startswith("not a readable MCAP file")
    assert any("MCAP" in r for r in check_trial_file(data[: len(data) - 100], traj.result))
    job, traj, _ = rollout_file(seed=5)
    assert traj.steps > MAX_REASONS
    every = poisoned(job, traj, set(range(1, traj.steps + 1)), "cost", "Infinity")
    assert len(check_trial_file(every, traj.result)) == MAX_REASONS  # the first ones, not one per record


def test_log_times_must_be_one_wall_clock_start_plus_sim_time():
    """Each record's publish time is its sim time, its log time the file's one start plus it, a date in 2020-2100
    (or 0: a file from before wall-clock log times, which passes)."""
    _, traj, data = rollout_file(seed=6)
    assert check_trial_file(legacy(data), traj.result) == []
    assert check_trial_file(rewritten(data, log_time=lambda _, m: MIN_WALL_START_NS + m.publish_time),
                            traj.result) == []
    jumped = rewritten(data, log_time=lambda n, m: m.log_time + (10**9 if n == 4 else 0))  # one record 1 s late
    assert any("2 different wall-clock starts" in r for r in check_trial_file(jumped, traj.result))
    for start in (10**9, 157_766_400 * 10**9, 4_200_000_000 * 10**9):  # 1970, 1975, 2103
        old = rewritten(data, log_time=lambda _, m, s=start: s + m.publish_time)
        assert any(f"the wall-clock start {start} ns is not a date in 2020-2100" in r
                   for r in check_trial_file(old, traj.result)), start
    shifted = rewritten(data, publish_time=lambda n, m: m.publish_time + (1 if n == 3 else 0),
                        log_time=lambda n, m: m.log_time + (1 if n == 3 else 0))
    assert any("/trial/step record 3 (step 3): publish time 300000001 ns, its t is 0.30000000000000004 s" in r
               for r in check_trial_file(shifted, traj.result))
    early = rewritten(data, publish_time=lambda n, m: 0 if n == traj.steps + 1 else m.publish_time,
                      log_time=lambda n, m: m.log_time - (m.publish_time if n == traj.steps + 1 else 0))
    assert any("/trial/summary: publish time 0 ns, before the last record's" in r
               for r in check_trial_file(early, traj.result))


def test_a_card_record_must_describe_the_metadatas_robot():
    _, traj, data = rollout_file(seed=7)

    def with_card(card: dict[str, str]):
        return rewritten(data, metadata=lambda records: records | {CARD_NAME: card})

    assert check_trial_file(with_card({"card": default_card("cartpole").model_dump_json()}), traj.result) == []
    arm = check_trial_file(with_card({"card": default_card("arm").model_dump_json()}), traj.result)
    assert len(arm) == 1 and arm[0].startswith(f"metadata {CARD_NAME}: the card's states ['q1', "), arm
    fast = default_card("cartpole").model_copy(update={"dt": 0.01})
    assert check_trial_file(with_card({"card": fast.model_dump_json()}), traj.result) == [
        f"metadata {CARD_NAME}: the card's dt 0.01 is not the metadata's 0.1"]
    bad_hash = {"card": default_card("cartpole").model_dump_json(), "model_sha256": "not-hex"}
    assert "model_sha256" in check_trial_file(with_card(bad_hash), traj.result)[0]
    assert "cannot be read" in check_trial_file(with_card({"card": "{"}), traj.result)[0]
    assert "cannot be read (KeyError" in check_trial_file(with_card({}), traj.result)[0]
