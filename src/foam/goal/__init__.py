"""Goal images for evaluation: providers behind one protocol (see ``foam.goal.providers``)."""

from foam.goal.providers import (
    GOAL_PROVIDERS,
    GeneratedGoal,
    GoalProvider,
    GoalUnavailableError,
    NoGoal,
    OracleGoal,
    RecordedGoal,
    make_goal_provider,
)

__all__ = [
    "GOAL_PROVIDERS",
    "GeneratedGoal",
    "GoalProvider",
    "GoalUnavailableError",
    "NoGoal",
    "OracleGoal",
    "RecordedGoal",
    "make_goal_provider",
]
