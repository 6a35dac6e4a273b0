"""Campaigns that walk backward (issue 19): signed step frequencies, one direction per
trial, whole cycles either way, and the settings and `set` that accept them."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from piezo_ilc.service.api.models import SetParams
from piezo_ilc.service.axis.campaign import Campaign, FAlphaProfile, ProfileSegment
from piezo_ilc.service.axis.learning import LearningLink
from piezo_ilc.service.config import CampaignSettings, ProfileKind
from piezo_ilc.service.errors import ProfileError
from piezo_ilc.service.learning import Knot, RateAwareState
from piezo_ilc.service.learning_config import LearningSettings

ALTERNATING_HZ = [1.0, -1.0, 10.0, -10.0, 21.0, -21.0, 17.0, -17.0]


def test_an_alternating_campaign_walks_each_way_the_same_cycles() -> None:
    campaign = Campaign(CampaignSettings(trials=40, step_frequencies_hz=ALTERNATING_HZ))
    plans = [campaign.plan(i) for i in range(campaign.trial_count)]
    assert [p.profile.mean_hz for p in plans[:8]] == pytest.approx(ALTERNATING_HZ)
    assert [p.profile.direction for p in plans[:4]] == [1, -1, 1, -1]
    assert [p.cycles for p in plans[:8]] == [2, 2, 10, 10, 21, 21, 17, 17]
    for plan in plans:
        assert plan.profile.cycles == pytest.approx(plan.cycles, rel=1e-12)  # > 0 either way
        assert plan.profile.duration_s > 0.0
    # each direction's trials are the paper's campaign, so the mover ends where it began
    forward = [p.profile.mean_hz for p in plans if p.profile.direction > 0]
    assert forward == pytest.approx([1.0, 10.0, 21.0, 17.0] * 5)
    walked = sum(p.profile.direction * p.cycles for p in plans)
    assert walked == 0


def test_a_backward_ramp_is_whole_cycles_and_falls_in_alpha() -> None:
    settings = CampaignSettings(step_frequencies_hz=[-1.0, -10.0], profile=ProfileKind.RAMPS)
    plan = Campaign(settings).plan(0)
    assert plan.profile.direction == -1 and plan.profile.initial_hz == -1.0
    assert plan.profile.final_hz == -10.0
    assert plan.profile.cycles == pytest.approx(plan.cycles)
    assert plan.profile.mean_hz < 0.0


@pytest.mark.parametrize("values", [(1.0, 1.0, -1.0), (1.0, 0.0, -1.0), (1.0, -2.0, 0.0)])
def test_a_segment_never_changes_direction(values: tuple[float, float, float]) -> None:
    with pytest.raises(ProfileError, match="one sign"):
        ProfileSegment(*values)


def test_a_profile_walks_one_direction() -> None:
    with pytest.raises(ProfileError, match="one direction"):
        FAlphaProfile((ProfileSegment(1.0, 1.0, 1.0), ProfileSegment(1.0, -1.0, -1.0)))


def test_settings_refuse_what_would_walk_both_ways_in_one_trial() -> None:
    with pytest.raises(ValidationError, match="must share a sign"):
        CampaignSettings(step_frequencies_hz=[1.0, -1.0], profile=ProfileKind.SEGMENTS)
    with pytest.raises(ValidationError, match="ramp's ends must share a sign"):
        CampaignSettings(step_frequencies_hz=[1.0, 2.0, -2.0], profile=ProfileKind.RAMPS)
    with pytest.raises(ValidationError, match="sign is the walking direction"):
        CampaignSettings(step_frequencies_hz=[1.0, 0.0])


def test_set_takes_signed_frequencies() -> None:
    params = SetParams(step_frequencies_hz=ALTERNATING_HZ)
    assert params.step_frequencies_hz == ALTERNATING_HZ
    with pytest.raises(ValidationError):
        SetParams(step_frequencies_hz=[-1000.0])


def test_moves_get_the_tables_of_their_direction() -> None:
    """``LearningLink.board_pair(signed f)`` (what the table switcher uploads for a
    campaign trial or a move) holds the backward knots' tables walking backward once they
    exist, the forward ones mirrored before; the board blends by |f| either way."""
    link = LearningLink(LearningSettings(harmonics=4))
    learner = link.learner
    rng = np.random.default_rng(7)
    forward = Knot(10.0, rng.normal(0.0, 2.0, learner.size), 1)
    only_forward = RateAwareState(1, learner.basis, tuple(learner.forgetting), (forward,))
    link.adopt(only_forward, None)
    low, high = link.board_pair(-10.0)
    assert low is high and low.knot_hz == 10.0  # mirrored: the forward knot at |f|
    assert low.tables.crc32() == learner.knots(only_forward)[0].tables.crc32()
    backward = Knot(-10.0, rng.normal(0.0, 2.0, learner.size), 1)
    both = RateAwareState(2, learner.basis, tuple(learner.forgetting), (backward, forward))
    link.adopt(both, None)
    tables = {k.frequency_hz: k.tables.crc32() for k in learner.knots(both)}
    assert link.board_pair(-10.0)[0].tables.crc32() == tables[-10.0] != tables[10.0]
    assert link.board_pair(-10.0)[0].knot_hz == 10.0  # on the wire: |f|, unsigned
    assert link.board_pair(10.0)[0].tables.crc32() == tables[10.0]
    assert link.board_pair(-3.0)[0].tables.crc32() == tables[-10.0]  # beyond: the nearest
