"""Issue 19, item 4: one retry policy (plantfuse_station.acquisition.retry.RetryPolicy) behind the device
proxies, the safe-state code and the scheduler's capture retries."""

from __future__ import annotations

import pytest

from plantfuse_station.acquisition import safety
from plantfuse_station.acquisition.retry import DEFAULT_POLICY, RetryPolicy
from plantfuse_station.operation.scheduler import RetryPolicy as ScheduleRetry


def test_back_off_doubles_and_is_capped() -> None:
    p = RetryPolicy(attempts=6, first_backoff_s=0.5, factor=2.0, max_backoff_s=3.0)
    assert list(p.delays()) == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert p.delay_s(1) == 0.5 and p.delay_s(10) == 3.0
    with pytest.raises(ValueError, match="start at 1"):
        p.delay_s(0)
    assert list(DEFAULT_POLICY.delays()) == [0.25, 0.5]


def test_safe_state_uses_the_policy() -> None:
    assert isinstance(safety.SAFE_POLICY, RetryPolicy)
    assert safety.SAFE_POLICY.attempts == safety.ATTEMPTS
    assert list(safety.SAFE_POLICY.delays()) == [0.2, 0.4, 0.8, 1.6, 3.2]


def test_schedule_retries_are_the_same_policy() -> None:
    cfg = ScheduleRetry(attempts=3, backoff_s="1m", factor=3.0, max_backoff_s="5m")
    p = cfg.policy()
    assert isinstance(p, RetryPolicy) and p.attempts == 4
    assert [cfg.delay_s(k) for k in (1, 2, 3)] == list(p.delays()) == [60.0, 180.0, 300.0]
