"""Rollouts: shapes, result bookkeeping, determinism, a balancing controller, failures, cancellation."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from robots.cartpole.robot import CartPole
from schemas.errors import SpecError
from schemas.messages import RolloutJob
from schemas.robots import CartPoleConfig
from schemas.specs import LinearPolicySpec, RandomPolicySpec, TaskConfig, TrialSpec
from workers.sim.policies import register_policy
from workers.sim.rollout import CANCELLED, run_rollout


def job(policy: object = None, *, seed: int = 0, task: str = "swingup", duration: float = 3.0,
        **robot: float) -> RolloutJob:
    return RolloutJob(
        experiment_id="exp-1",
        trial_index=2,
        robot=CartPoleConfig(**robot),
        task=TaskConfig(name=task, duration_s=duration),
        trial=TrialSpec(policy=policy or RandomPolicySpec(), seed=seed),
    )


def lqr_gain() -> np.ndarray:
    """Discrete LQR gain at the upright, from finite-difference linearisation of the robot itself."""
    robot = CartPole(CartPoleConfig(), TaskConfig(name="balance"))
    robot.reset(np.random.default_rng(0))
    up = robot.target
    eps = 1e-6

    def f(s: np.ndarray, u: float) -> np.ndarray:
        robot.set_state(s)
        return robot.step(np.array([u]))[0]

    a = np.column_stack([(f(up + eps * e, 0.0) - f(up - eps * e, 0.0)) / (2 * eps) for e in np.eye(4)])
    b = ((f(up, eps) - f(up, -eps)) / (2 * eps)).reshape(4, 1)
    q, r, p = np.diag([1.0, 0.1, 10.0, 0.1]), np.array([[0.01]]), np.eye(4)
    for _ in range(2000):  # Riccati recursion to the fixed point
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    return -k


def test_shapes_and_result() -> None:
    traj = run_rollout(job())
    assert traj.states.shape == (31, 4) and traj.actions.shape == (30, 1) and traj.costs.shape == (30,)
    np.testing.assert_allclose(traj.times, np.arange(31) * 0.1)
    res = traj.result
    assert res.steps == 30 and res.interaction_s == pytest.approx(3.0) and res.failure_reason is None
    assert res.total_cost == pytest.approx(traj.costs.sum())
    robot = CartPole(CartPoleConfig(), TaskConfig(name="swingup"))
    np.testing.assert_allclose(traj.costs, [robot.cost(s) for s in traj.states[1:]])
    assert np.all(np.abs(traj.actions) <= 10.0)
    assert not res.success  # random forces do not swing up and hold
    assert res.descriptor is None  # the cart-pole reports no behaviour descriptor


def test_same_seed_same_trajectory_different_seed_differs() -> None:
    a, b, c = run_rollout(job(seed=5)), run_rollout(job(seed=5)), run_rollout(job(seed=6))
    for name in ("states", "actions", "costs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.result == b.result
    assert not np.array_equal(a.states[0], c.states[0])


def test_initial_state_does_not_depend_on_the_policy() -> None:
    lin = LinearPolicySpec(weights=[[0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(run_rollout(job(seed=11)).states[0], run_rollout(job(lin, seed=11)).states[0])


def test_lqr_balances() -> None:
    spec = LinearPolicySpec(weights=lqr_gain().tolist(), reference="target")
    for seed in range(3):
        traj = run_rollout(job(spec, seed=seed, task="balance"))
        assert traj.result.success, traj.states[-1]
        assert traj.result.total_cost < 1.0
        assert abs(traj.states[-1, 2] - math.pi) < 0.05


def test_noise_is_seeded_and_applied() -> None:
    noisy = run_rollout(job(seed=1, noise_std=0.01))
    again = run_rollout(job(seed=1, noise_std=0.01))
    np.testing.assert_array_equal(noisy.states, again.states)
    clean = run_rollout(job(seed=1))
    assert not np.array_equal(noisy.states, clean.states)


def test_invalid_action_fails_the_trial() -> None:
    class NaNAfter:
        def act(self, state: np.ndarray, t: int) -> np.ndarray:
            return np.array([np.nan if t >= 4 else 1.0])

    register_policy("nan-test", lambda spec, robot, rng, context: NaNAfter(), replace=True)
    r = run_rollout(_job_with({"kind": "nan-test"}))
    assert r.result.failure_reason and "invalid action at step 4" in r.result.failure_reason
    assert r.result.steps == 4 and r.states.shape == (5, 4) and not r.result.success
    assert r.result.interaction_s == pytest.approx(0.4)


def test_diverging_simulation_fails_the_trial() -> None:
    class Poison:
        """Corrupts the physics at step 3 (as an unstable model would)."""

        def __init__(self, robot: CartPole) -> None:
            self.robot = robot

        def act(self, state: np.ndarray, t: int) -> np.ndarray:
            if t == 3:
                self.robot.data.qvel[:] = 1e300
            return np.zeros(1)

    register_policy("poison-test", lambda spec, robot, rng, context: Poison(robot), replace=True)
    r = run_rollout(_job_with({"kind": "poison-test"}))
    assert r.result.failure_reason and "diverged at step 3" in r.result.failure_reason
    assert r.result.steps == 3 and np.all(np.isfinite(r.states))


def test_should_stop_cancels() -> None:
    calls = []

    def stop() -> bool:
        calls.append(1)
        return len(calls) > 7

    seen: list[int] = []
    r = run_rollout(job(), stop, on_step=lambda robot, k, s, a, c: seen.append(k))
    assert r.cancelled and r.result.failure_reason == CANCELLED and r.result.steps == 7
    assert seen == list(range(7))


def test_spec_mismatch_raises() -> None:
    with pytest.raises(SpecError):
        run_rollout(job(LinearPolicySpec(weights=[[1.0, 2.0]])))


def _job_with(policy: dict, duration: float = 3.0) -> RolloutJob:
    """A job whose policy kind is not in the schema union (plug-in kinds are built by the registry)."""
    j = job(duration=duration)
    trial = TrialSpec.model_construct(policy=policy, seed=0, iteration=0)
    return RolloutJob.model_construct(**{**dict(j), "trial": trial})


def push_left() -> LinearPolicySpec:
    """A constant full force towards -x (zero gains, saturated bias)."""
    return LinearPolicySpec(weights=[[0.0, 0.0, 0.0, 0.0]], bias=[-10.0], reference="zero")


def test_the_wall_ends_the_trial_as_a_violation_and_charges_the_steps_it_cut_off() -> None:
    free = run_rollout(job(push_left(), seed=1))
    walled = job(push_left(), seed=1).model_copy(
        update={"task": TaskConfig(name="swingup", duration_s=3.0, wall_x=-0.7)})
    traj = run_rollout(walled)
    r = traj.result
    assert r is not None and r.violated and not r.success and r.failure_reason is None
    k = r.violation_step
    assert k is not None and r.steps == k < 30 and traj.states.shape == (k + 1, 4)
    # the true cart position crossed at step k and not before (noise-free run: observation = state)
    assert traj.states[k, 0] <= -0.7 < traj.states[k - 1, 0]
    np.testing.assert_allclose(traj.states, free.states[: k + 1])  # same physics until the wall
    np.testing.assert_allclose(traj.costs[: k - 1], free.costs[: k - 1])
    assert traj.costs[k - 1] == pytest.approx(free.costs[k - 1] + (30 - k) * 1.0)
    assert r.total_cost >= free.result.total_cost  # aborting never pays


def test_a_wall_on_the_right_and_no_wall() -> None:
    right = job(LinearPolicySpec(weights=[[0.0] * 4], bias=[10.0], reference="zero"), seed=1).model_copy(
        update={"task": TaskConfig(name="swingup", wall_x=0.5)})
    r = run_rollout(right).result
    assert r is not None and r.violated and r.violation_step is not None
    none = run_rollout(job(push_left(), seed=1)).result
    assert none is not None and not none.violated and none.violation_step is None and none.steps == 30


def test_the_wall_is_refused_off_the_cartpole_and_at_the_origin() -> None:
    from robots.cards import spec_from_data
    from tests.helpers.specs import make_spec

    with pytest.raises(SpecError, match=r"at least 0\.05 m"):
        make_spec(task={"name": "balance", "wall_x": 0.01})
    with pytest.raises(SpecError, match="no track"):
        spec_from_data({"name": "a", "robot": {"name": "arm"}, "task": {"name": "reach", "wall_x": -0.7},
                        "algorithm": {"kind": "random", "bounds": [[0, 1]] * 8}})


def test_random_exploration_keeps_off_a_known_wall() -> None:
    wall = TaskConfig(name="swingup", duration_s=3.0, wall_x=-0.7)
    guarded, free, moved = 0, 0, 0.0
    for seed in range(40):
        g = run_rollout(job(RandomPolicySpec(), seed=seed).model_copy(update={"task": wall})).result
        f = run_rollout(job(RandomPolicySpec(wall_guard=False), seed=seed).model_copy(update={"task": wall}))
        assert g is not None and f.result is not None
        guarded += g.violated
        free += f.result.violated
        moved = max(moved, float(np.abs(f.states[:, 0]).max()))
    assert guarded <= 1  # a hard-swinging pole can still push the cart over (1 in 200 in a longer check)
    assert free >= 3 and moved > 0.7  # without the guard, uniform pushes reach the wall now and then


class Preparing:
    """Acts with zero force and records every ``prepare(deadline)`` call with its time and the step before it."""

    def __init__(self, busy_s: float = 0.0) -> None:
        self.calls: list[tuple[int, float | None, float]] = []
        self.acts: list[float] = []
        self.steps_done, self.busy_s = -1, busy_s

    def act(self, state: np.ndarray, t: int) -> np.ndarray:
        self.acts.append(time.perf_counter())
        self.steps_done = t
        return np.zeros(1)

    def prepare(self, deadline: float | None) -> None:
        self.calls.append((self.steps_done, deadline, time.perf_counter()))
        if self.busy_s:
            time.sleep(self.busy_s)


@pytest.mark.parametrize("realtime", [0.0, 1.0])
def test_pacing_takes_dt_per_step_and_prepares_in_the_rest_of_the_period(realtime: float) -> None:
    pol = Preparing(busy_s=0.01)
    register_policy("prepare-test", lambda spec, robot, rng, context: pol, replace=True)
    steps, dt = 5, 0.1
    t0 = time.perf_counter()
    r = run_rollout(_job_with({"kind": "prepare-test"}, duration=steps * dt), realtime=realtime)
    wall = time.perf_counter() - t0
    assert r.result.steps == steps
    # once before the first step, then after every step but the last: once per step
    assert [c[0] for c in pol.calls] == [-1, 0, 1, 2, 3]
    assert pol.calls[0][1] is None  # before the trial: no clock yet
    if realtime == 0.0:
        assert all(c[1] is None for c in pol.calls) and wall < steps * dt  # the iteration budget only
    else:
        deadlines = [c[1] for c in pol.calls[1:]]
        assert all(d is not None for d in deadlines)
        np.testing.assert_allclose(np.diff(np.array(deadlines, dtype=float)), dt, atol=1e-9)
        gaps = np.diff(pol.acts)
        assert np.all(gaps > dt - 0.005) and np.all(gaps < dt + 0.05)  # each step starts a period after the last
        assert (steps - 1) * dt <= wall < steps * dt + 0.3  # the last period's rest is not waited for
        for (_, deadline, at), next_act in zip(pol.calls[1:], pol.acts[1:], strict=True):
            assert at < deadline <= next_act + 1e-3  # prepared within the period, the next step at its deadline
