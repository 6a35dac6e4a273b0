"""Campaign plans: whole cycles, default schedule, segments and ramps."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from piezo_ilc.service.axis.campaign import Campaign, FAlphaProfile, ProfileSegment
from piezo_ilc.service.config import CampaignSettings, ProfileKind
from piezo_ilc.service.errors import ProfileError


def test_default_campaign_cycles_the_paper_schedule() -> None:
    campaign = Campaign(CampaignSettings())
    plans = [campaign.plan(i) for i in range(campaign.trial_count)]
    assert campaign.trial_count == 20
    assert [p.profile.mean_hz for p in plans[:4]] == pytest.approx([1.0, 10.0, 21.0, 17.0])
    # whole cycles covering >= 1 s, at least 2: 2, 10, 21, 17 cycles
    assert [p.cycles for p in plans[:4]] == [2, 10, 21, 17]
    for plan in plans:
        assert plan.profile.cycles == pytest.approx(plan.cycles, rel=1e-12)
    total_s = sum(p.profile.duration_s for p in plans)
    assert total_s == pytest.approx(5 * (2.0 + 1.0 + 1.0 + 1.0), rel=1e-9)


def test_cycles_per_trial_overrides_duration() -> None:
    campaign = Campaign(CampaignSettings(cycles_per_trial=5))
    assert campaign.plan(1).cycles == 5
    assert campaign.plan(1).profile.duration_s == pytest.approx(0.5)


@pytest.mark.parametrize("kind", [ProfileKind.SEGMENTS, ProfileKind.RAMPS])
def test_varying_profiles_integrate_to_whole_cycles(kind: ProfileKind) -> None:
    campaign = Campaign(CampaignSettings(profile=kind, min_duration_s=2.0))
    for index in range(4):
        plan = campaign.plan(index)
        profile = plan.profile
        knots = np.cumsum([s.duration_s for s in profile.segments])
        integral, _ = quad(profile.frequency_at, 0.0, profile.duration_s, limit=200, points=knots)
        assert integral == pytest.approx(plan.cycles, rel=1e-6)
        assert math.isclose(plan.cycles, round(plan.cycles))
    ramp = Campaign(CampaignSettings(profile=ProfileKind.RAMPS)).plan(0).profile
    assert ramp.initial_hz == 1.0 and ramp.final_hz == 10.0
    values = ramp.frequency_at(np.linspace(0.0, ramp.duration_s, 11))
    assert np.all(np.diff(values) > 0)


def test_profile_json_round_trip_and_description() -> None:
    profile = FAlphaProfile((ProfileSegment(0.5, 1.0, 10.0), ProfileSegment(1.0, 10.0, 10.0)))
    again = FAlphaProfile.from_json(profile.to_json())
    assert again == profile
    assert "ramp" in profile.describe()
    with pytest.raises(ProfileError):
        FAlphaProfile.from_json("not json")


@pytest.mark.parametrize("values", [(0.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, 1.0, math.nan)])
def test_bad_segments_refused(values: tuple[float, float, float]) -> None:
    with pytest.raises(ProfileError):
        ProfileSegment(*values)


def test_plan_index_checked() -> None:
    with pytest.raises(IndexError):
        Campaign(CampaignSettings(trials=3)).plan(3)
