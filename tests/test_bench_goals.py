"""`bench study` judges its goal only at the size the goal is set for."""

from diffmuscle.bench.study import GOAL_TRIALS, GOALS_S, goal_verdict


def test_goal_not_judged_below_a_million_trials():
    met, words = goal_verdict("discrete", 20_000, 0.01)
    assert met is None and "not judged at 20000 trials" in words and "NOT met" not in words


def test_goal_judged_per_million_at_its_size():
    goal = GOALS_S["continuous"]
    assert goal_verdict("continuous", GOAL_TRIALS, 0.9 * goal) == (True, f"goal {goal} s per million: met ({0.9 * goal:.2f} s)")
    met, words = goal_verdict("continuous", 2 * GOAL_TRIALS, 2.2 * goal)  # 1.1 goal per million
    assert met is False and "NOT met" in words
