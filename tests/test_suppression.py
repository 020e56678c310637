"""The merge of duplicate detections after the apex shift."""

from __future__ import annotations

import numpy as np
from merge_reference import merge_mask, merge_positions


def test_keeps_the_best_of_a_cluster_and_isolated_points():
    xy = np.array([[10.0, 10.0], [11.0, 10.5], [30.0, 30.0], [10.2, 12.9], [50.0, 5.0]])
    keep = merge_mask(xy, 3.0, (64, 64))
    np.testing.assert_array_equal(keep, [True, False, True, False, True])


def test_radius_is_inclusive_and_zero_radius_keeps_all():
    xy = np.array([[10.0, 10.0], [13.0, 10.0], [17.0, 10.0]])
    np.testing.assert_array_equal(merge_mask(xy, 3.0, (20, 20)), [True, False, True])
    assert merge_mask(xy, 0.0, (20, 20)).all()
    assert merge_mask(np.zeros((0, 2)), 3.0, (20, 20)).shape == (0,)


def test_same_pixel_keeps_the_better_and_the_rule_is_not_greedy():
    xy = np.array([[10.0, 10.0], [10.3, 10.2]])
    np.testing.assert_array_equal(merge_mask(xy, 3.0, (20, 20)), [True, False])
    # C is 3 px from B but 6 px from A: "no better detection within r" suppresses it
    # even though B is itself suppressed (a greedy pass would keep C)
    xy = np.array([[10.0, 10.0], [13.0, 10.0], [16.0, 10.0]])
    np.testing.assert_array_equal(merge_mask(xy, 3.0, (20, 20)), [True, False, False])


def test_agrees_with_brute_force_on_random_points():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 99, size=(400, 2))
    keep = merge_mask(xy, 4.0, (100, 100))
    r = np.rint(xy)
    d = np.linalg.norm(r[:, None] - r[None], axis=2)
    better = np.tril(np.ones((400, 400), bool), -1)  # j < i is better than i
    expected = ~((d <= 4.0) & better).any(axis=1)
    np.testing.assert_array_equal(keep, expected)


def test_survivors_move_to_the_mean_of_their_duplicates():
    xy = np.array([[10.0, 10.0], [12.0, 10.0], [11.0, 12.0], [30.0, 30.0]])
    keep, moved = merge_positions(xy, 3.0, (64, 64))
    np.testing.assert_array_equal(keep, [True, False, False, True])
    np.testing.assert_allclose(moved[0], [11.0, 32.0 / 3.0])
    np.testing.assert_allclose(moved[3], [30.0, 30.0])


def test_merge_positions_agree_with_brute_force():
    rng = np.random.default_rng(5)
    xy = rng.uniform(0, 99, size=(300, 2))
    keep, moved = merge_positions(xy, 4.0, (100, 100))
    r = np.rint(xy)
    close = np.linalg.norm(r[:, None] - r[None], axis=2) <= 4.0
    worse = np.triu(np.ones((300, 300), bool), 1)  # j > i: worse than i
    np.testing.assert_array_equal(keep, ~(close & worse.T).any(axis=1))
    for i in np.flatnonzero(keep):
        members = np.flatnonzero(close[i] & worse[i])
        np.testing.assert_allclose(moved[i], xy[np.r_[i, members]].mean(axis=0))
