"""The reward of paper eq. 27-32 as small pure functions (tested on constructed numbers).

r = R_speed - C_comfort - C_distance - C_collision - C_merge. The paper's C_fuel (eq. 27) is never defined
in the paper, so it is left out.
"""

from __future__ import annotations

from typing import Any


def speed_reward(v: float, v_min: float, v_max: float, alpha1: float) -> float:
    """Eq. 28, clipped so the term stays in [0, alpha1] outside the desired speed interval."""
    scaled = (v - v_min) / (v_max - v_min)
    return alpha1 * min(max(scaled, 0.0), 1.0)


def comfort_cost(acc: float, lane_changed: bool, alpha2: float, alpha3: float) -> float:
    """Eq. 29: alpha2 |acc| + alpha3 delta_lc."""
    return alpha2 * abs(acc) + alpha3 * float(lane_changed)


def safe_distance_cost(d: float | None, alpha5: float) -> float:
    """Eq. 30 on the gap d [m] to the leader in the ego's lane; None = no leader.

    A gap <= 0 (touching) is charged like 0 < d < 5: eq. 30's "otherwise" is meant for large gaps.
    """
    if d is None or d >= 10.0:
        return 0.0
    if d < 5.0:
        return alpha5
    return alpha5 * (1.0 - (d - 5.0) / 5.0)


def collision_cost(crashed: bool, alpha4: float = 1.0) -> float:
    """Eq. 31 (weight 1 in the paper); the environments also charge it when the task fails (merging)."""
    return alpha4 * float(crashed)


def merge_speed_cost(v_merge: float | None, v_max: float, alpha6: float) -> float:
    """Eq. 32 on the merging vehicle's speed; None = no vehicle is merging. Clipped to [0, alpha6]."""
    if v_merge is None:
        return 0.0
    return alpha6 * min(max((v_max - v_merge) / v_max, 0.0), 1.0)


def step_reward(
    weights: dict[str, Any],
    speed: float,
    acc: float,
    lane_changed: bool,
    gap: float | None,
    crashed: bool,
    v_merge: float | None,
) -> tuple[float, dict[str, float]]:
    """Eq. 27 and its terms (the terms go to the step info)."""
    w = weights
    terms = {
        "speed_reward": speed_reward(speed, w["v_min"], w["v_max"], w["alpha1"]),
        "comfort_cost": comfort_cost(acc, lane_changed, w["alpha2"], w["alpha3"]),
        "safety_cost": safe_distance_cost(gap, w["alpha5"]),
        "collision_cost": collision_cost(crashed, w["alpha4"]),
        "merge_cost": merge_speed_cost(v_merge, w["v_max"], w["alpha6"]),
    }
    reward = terms["speed_reward"] - sum(v for k, v in terms.items() if k != "speed_reward")
    return reward, terms
