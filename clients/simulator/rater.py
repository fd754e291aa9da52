"""The simulated participant's answers: Likert ratings driven by what the robot just did, plus a
per-person bias and noise, and how long the person takes to answer.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from protocol.study import RATING_MAX, RATING_MIN

# Mean rating per question for a window showing only that behaviour (before the person's bias).
BEHAVIOUR_MEANS: dict[str, dict[str, float]] = {
    "nav_stack": {"competence": 4.4, "surprise": 1.7, "intention": 4.3},
    "spinning": {"competence": 1.6, "surprise": 4.3, "intention": 1.7},
    "wrong_way": {"competence": 2.0, "surprise": 3.8, "intention": 2.2},
}
NEUTRAL = 3.0
# The shared mood of one answer moves these questions together (surprise the other way).
MOOD_SIGN = {"competence": 1.0, "surprise": -1.0, "intention": 1.0}
RECENCY_S = 4.0  # older seconds of the window count less: what the person saw last weighs most
AFTER_SWITCH_SURPRISE = 0.3  # asked right after a change, the change itself is a little surprising


class Rater:
    """One simulated participant. Same seed, same calls: same answers."""

    def __init__(self, seed: int = 0):
        self._rng = np.random.default_rng([seed % (2**63), 0x5A7E])
        rng = self._rng
        self.bias = {q: float(rng.normal(0.0, 0.35)) for q in BEHAVIOUR_MEANS["nav_stack"]}
        self.gain = float(rng.uniform(0.75, 1.1))  # how much of the scale this person uses
        self.noise_sd = float(rng.uniform(0.45, 0.65))
        self.think_median_s = float(rng.uniform(2.5, 4.5))

    def expected(
        self, question_id: str, recent: Iterable[tuple[str, float]], phase: str | None = None
    ) -> float:
        """The mean rating (before noise and rounding) for what the person saw.

        `recent` lists (behaviour, active seconds) oldest first, e.g. World.recent_behaviours(12).
        """
        segments = list(recent)
        total_w = 0.0
        mix = 0.0
        age = 0.0
        for name, seconds in reversed(segments):
            # Integral of exp(-a / RECENCY_S) over this segment's ages.
            w = RECENCY_S * (math.exp(-age / RECENCY_S) - math.exp(-(age + seconds) / RECENCY_S))
            mix += w * BEHAVIOUR_MEANS.get(name, {}).get(question_id, NEUTRAL)
            total_w += w
            age += seconds
        mean = mix / total_w if total_w > 0 else NEUTRAL
        mean = NEUTRAL + self.gain * (mean - NEUTRAL) + self.bias.get(question_id, 0.0)
        if phase == "after" and question_id == "surprise":
            mean += AFTER_SWITCH_SURPRISE
        return mean

    def rate(
        self,
        question_ids: Sequence[str],
        recent: Iterable[tuple[str, float]],
        phase: str | None = None,
    ) -> dict[str, int]:
        """An integer rating 1-5 for every question id."""
        segments = list(recent)
        mood = float(self._rng.normal(0.0, 0.3))
        ratings = {}
        for qid in question_ids:
            value = self.expected(qid, segments, phase) + MOOD_SIGN.get(qid, 0.0) * mood
            value += float(self._rng.normal(0.0, self.noise_sd))
            ratings[qid] = int(min(RATING_MAX, max(RATING_MIN, round(value))))
        return ratings

    def think_time(self) -> float:
        """Seconds (participant time) from the prompt appearing to the tap on 'submit'."""
        s = self.think_median_s * math.exp(float(self._rng.normal(0.0, 0.35)))
        return min(12.0, max(1.0, s))
