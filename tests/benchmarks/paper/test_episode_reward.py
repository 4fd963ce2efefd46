"""The episode-reward probe: what a constant set-point earns in the RL task's own episodes."""

from __future__ import annotations

import pytest

from capo_rl.benchmarks.paper.episode_reward import episode_rewards, main, parse_setpoints


def test_deterministic_under_a_seed_and_more_force_earns_more_in_the_lumbar_spine():
    first = episode_rewards("lumbar_2", [0.5, 8.0], episodes=2, episode_frames=8, exploration_std=1.0, seed=3)
    again = episode_rewards("lumbar_2", [0.5, 8.0], episodes=2, episode_frames=8, exploration_std=1.0, seed=3)
    assert first == again
    low, high = first
    # a lumbar tip is not visible at 0.5 N (Fig. 8: P_c 0.02) and clearly is on the way to 8 N
    assert low["p_c"] < 0.1 < high["p_c"] <= 1.0
    assert high["p_c_second_half"] > high["p_c"]  # the force is still rising in the first half
    assert low["p_c_se"] is not None and low["episodes"] == 2


def test_the_physics_visibility_of_the_episodes_rises_with_the_set_point():
    rows = episode_rewards("lumbar_2", [2.0, 4.0, 6.0, 8.0], episodes=1, episode_frames=20)
    seen = [r["visibility"] for r in rows]
    # more force, more coupling: the true tip's echo over its shadow grows at every step (not the detector's P_c)
    assert all(b > a + 0.02 for a, b in zip(seen, seen[1:], strict=False)), seen
    assert seen[0] > 0.2 and seen[-1] < 1.0


@pytest.mark.parametrize("text, match", [("2,x", "'x' is not a number"), ("2,-1", "must be a positive"),
                                         ("nan", "must be a positive")])
def test_bad_setpoints_are_named(text, match):
    with pytest.raises(ValueError, match=match):
        parse_setpoints(text)


@pytest.mark.parametrize("args", [["--episodes", "0"], ["--locations", "lumbar_9"], ["--exploration-std", "-1"],
                                  ["--setpoints", "0"], ["--checkpoint", "no_such_detector.pt"]])
def test_bad_command_lines_exit_2_and_write_nothing(tmp_path, args):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        main(["--out", str(out), *args])
    assert info.value.code == 2 and not out.exists()
