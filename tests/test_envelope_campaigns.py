"""The estimator across the sensor-tolerance envelope: the shipped flagship campaign, all its 200 runs
(slow). Its targets are not met yet (campaigns/rolling_dive_envelope.toml's header: 5 of 200 pass,
docs/findings.md says why), so the test is a strict expected failure that turns into a failure of its
own the day they are."""

from __future__ import annotations

import pytest

from fastrot.campaign import load_campaign, run_campaign, summarise
from fastrot.catalog import resolve


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="across the MPU-6000 envelope the flagship passes 2.5 % of its runs, "
                                       "not 95 % (turbulence in the roll, the power-up tilt, cross-axis terms)")
def test_the_flagship_holds_its_targets_across_the_envelope(tmp_path):
    campaign = load_campaign(resolve("rolling_dive_envelope", "campaigns"))
    outcome = run_campaign(campaign, tmp_path / "campaign", campaign.runs, keep="none", dashboard=":0",
                           log=lambda text: None)
    assert outcome.status == "completed" and len(outcome.rows) == campaign.runs == 200
    summary = summarise(outcome.rows.values(), campaign)
    failed = [verdict["threshold"] for verdict in summary["verdicts"] if not verdict["passed"]]
    assert not failed, failed
