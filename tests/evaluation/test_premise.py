"""DIAL's premise P1 on a constructed pool, against cases worked out by hand."""

import torch

from dial_trl.evaluation.premise import another_maneuver_preferred

T = torch.arange(1, 21) * 0.25


def straight(v: float) -> torch.Tensor:
    return torch.stack([v * T, torch.zeros(20)], -1)


def lane_change(v: float, side: float) -> torch.Tensor:
    y = side * 4.0 * torch.clamp(T / 3.0, max=1.0)
    return torch.stack([v * T, y], -1)


def test_another_maneuver_preferred_by_hand():
    v = 10.0
    cruise, left, right, brake = straight(v), lane_change(v, 1), lane_change(v, -1), straight(4.0)
    # the 'brake' rater (score 1) is a slower straight path: whatever its intent, it never beats anything
    # frame 0: logged cruise (RFS 5); raters cruise 6, left 9 -> left beats every cruise reference by >= 2 and is
    #          4 m away: True
    # frame 1: logged cruise (RFS 8); left 9 beats it by only 1: False
    # frame 2: logged cruise (RFS 4); the left rater is 9 but a cruise rater scores 8 (9 - 8 < 2): False
    # frame 3: logged left (RFS 3); right rater 10 is 8 m from the logged end and beats it by 7; no rater shares the
    #          logged intent, so the logged trajectory is the only reference: True
    raters = torch.stack(
        [
            torch.stack([cruise, left, brake]),
            torch.stack([cruise, left, brake]),
            torch.stack([cruise, left, brake]),
            torch.stack([right, brake, brake]),
        ]
    )
    scores = torch.tensor([[6.0, 9.0, 1.0], [6.0, 9.0, 1.0], [8.0, 9.0, 1.0], [10.0, 1.0, 1.0]])
    logged = torch.stack([cruise, cruise, cruise, left])
    logged_score = torch.tensor([5.0, 8.0, 4.0, 3.0])
    from dial_trl.intents import label_intents

    speed = torch.full((4, 1), v)
    logged_intent = label_intents(logged, speed)
    got = another_maneuver_preferred(raters, scores, logged, logged_score, logged_intent, init_speed=speed)
    assert got.tolist() == [True, False, False, True]


def test_a_nearby_better_rater_of_another_intent_does_not_count_and_padding_raters_are_ignored():
    v = 10.0
    cruise = straight(v)
    nudge = cruise.clone()
    nudge[:, 1] = 1.5 * torch.clamp(T / 3.0, max=1.0)  # ends 1.5 m to the side: under the 2 m threshold
    raters = torch.stack([torch.stack([cruise, nudge, lane_change(v, 1)])])
    speed = torch.full((1, 1), v)
    from dial_trl.intents import label_intents

    li = label_intents(cruise[None], speed)
    # the far lane change scores 9 but is padding (-1 score): only the near rater could count, and it is < 2 m away
    scores = torch.tensor([[5.0, 9.0, -1.0]])
    assert not another_maneuver_preferred(raters, scores, cruise[None], torch.tensor([5.0]), li, init_speed=speed).any()
    # the lane change beats the logged cruise and the near rater by >= 2 (the near one is of the logged maneuver, or
    # too near to count either way)
    scores = torch.tensor([[5.0, 6.0, 9.0]])
    assert another_maneuver_preferred(raters, scores, cruise[None], torch.tensor([5.0]), li, init_speed=speed).all()


def test_within_group_spread_and_the_multi_intent_group_by_hand():
    from dial_trl.evaluation.premise import multi_intent_group, within_group_spread

    assert within_group_spread(torch.tensor([[4.0, 4.0, 4.0, 4.0], [2.0, 4.0, 6.0, 8.0]])).tolist() == [
        0.0,
        (5.0**0.5),  # population std of 2, 4, 6, 8
    ]
    pooled = torch.arange(8 * 3, dtype=torch.float64).reshape(1, 8, 3)  # intent c's samples: 3c, 3c+1, 3c+2
    assert multi_intent_group(pooled, 2).tolist() == [[3.0 * c + s for c in range(8) for s in range(2)]]


def test_other_maneuver_beats_ordinary_by_hand():
    from dial_trl.evaluation.premise import other_maneuver_beats_ordinary

    pooled = torch.zeros(3, 8, 4)
    pooled[0, 2, 0] = 9.0  # scene 0: intent 2 (feasible, not logged) reaches 9 within the first S = 2 samples
    pooled[1, 2, 3] = 9.0  # scene 1: only beyond the first S samples: not in the group
    pooled[2, 0, 0] = 9.0  # scene 2: intent 0 is the logged one: not another maneuver
    ordinary = torch.full((3, 20), 7.0)
    ordinary[:, 16:] = 10.0  # beyond the equal budget of 8·S = 16: never compared
    feasible = torch.zeros(3, 8, dtype=torch.bool)
    feasible[:, [0, 2]] = True
    logged = torch.tensor([0, 0, 0])
    assert other_maneuver_beats_ordinary(pooled, ordinary, feasible, logged, 2).tolist() == [True, False, False]
