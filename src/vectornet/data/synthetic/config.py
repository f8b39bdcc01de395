"""Knobs of the synthetic scene generator."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Final


@dataclass(frozen=True)
class SyntheticConfig:
    """How synthetic scenes are drawn.

    Every scene is one 3-way (T) or 4-way intersection with straight multi-lane arms, rotated and
    translated at random, with one focal vehicle and context agents. Ranges are inclusive ``(low, high)``.

    Attributes:
        hz: sampling rate of the tracks.
        history_steps: observed steps, the current one included.
        future_steps: ground-truth steps after the current one.
        history_noise_m: standard deviation of the Gaussian position noise on observed history steps.
        future_noise_m: standard deviation of the position noise on future steps (0: noise-free).
        heading_noise_rad: standard deviation of the noise on reported headings of history steps.
        lane_width_m: range of the (per-scene) lane width.
        lanes_per_direction: range of the number of lanes per direction (drawn per road axis).
        four_way_prob: probability of a 4-way intersection; otherwise a 3-way T.
        arm_length_m: distance from the intersection centre to the end of every mapped arm.
        max_speed: cap on every desired speed, m/s.
        speed_limits: posted speed limits (m/s) to draw a per-axis limit from.
        other_agents: range of the number of context agents drawn (vehicles, parked cars, pedestrians)
            before vehicles that would overlap are removed.
        max_pedestrians: most pedestrians on crosswalks.
        max_parked: most parked vehicles (only on arms with a parking strip).
        parking_prob: probability that a road axis has a parking strip.
        crosswalk_prob: probability that an arm has a crosswalk.
        stop_control: probabilities of (no stop signs, stop signs on the minor road, all-way stop).
        lane_change_prob: probability that a vehicle on a multi-lane approach changes into its route's lane.
        lead_vehicle_prob: probability of a vehicle placed just ahead of the focal in its lane.
        stopped_lead_prob: probability that this lead vehicle stands still.
        focal_past_junction_prob: probability that the focal is on its exit lane rather than approaching.
        lateral_accel: comfortable lateral acceleration deciding turning speeds, m/s^2.
        sensor_range_m: context agents farther than this from the focal are not observed at that step.
        translation_m: the scene is translated uniformly within ``±translation_m`` in x and y.
    """

    hz: float = 10.0
    history_steps: int = 20
    future_steps: int = 30
    history_noise_m: float = 0.07
    future_noise_m: float = 0.0
    heading_noise_rad: float = 0.02
    lane_width_m: tuple[float, float] = (3.0, 3.8)
    lanes_per_direction: tuple[int, int] = (1, 3)
    four_way_prob: float = 0.6
    arm_length_m: float = 100.0
    max_speed: float = 15.0
    speed_limits: tuple[float, ...] = (8.9, 11.2, 13.4, 15.0)
    other_agents: tuple[int, int] = (5, 40)
    max_pedestrians: int = 4
    max_parked: int = 6
    parking_prob: float = 0.35
    crosswalk_prob: float = 0.7
    stop_control: tuple[float, float, float] = (0.5, 0.35, 0.15)
    lane_change_prob: float = 0.25
    lead_vehicle_prob: float = 0.5
    stopped_lead_prob: float = 0.25
    focal_past_junction_prob: float = 0.1
    lateral_accel: float = 3.0
    sensor_range_m: float = 70.0
    translation_m: float = 1000.0

    def __post_init__(self) -> None:
        problems = []
        if self.hz <= 0:
            problems.append("hz must be positive")
        if self.history_steps < 2 or self.future_steps < 1:
            problems.append("need history_steps >= 2 and future_steps >= 1")
        if min(self.history_noise_m, self.future_noise_m, self.heading_noise_rad) < 0:
            problems.append("noise levels must be non-negative")
        if not 2.5 <= self.lane_width_m[0] <= self.lane_width_m[1] <= 5.0:
            problems.append("lane_width_m must be an ordered range within [2.5, 5]")
        if not 1 <= self.lanes_per_direction[0] <= self.lanes_per_direction[1] <= 3:
            problems.append("lanes_per_direction must be an ordered range within [1, 3]")
        if not 0 <= self.other_agents[0] <= self.other_agents[1]:
            problems.append("other_agents must be an ordered non-negative range")
        if self.arm_length_m < 60:
            problems.append("arm_length_m must be at least 60")
        if self.max_speed <= 0 or not self.speed_limits or min(self.speed_limits) <= 0:
            problems.append("max_speed and speed_limits must be positive")
        if len(self.stop_control) != 3 or min(self.stop_control) < 0 or sum(self.stop_control) <= 0:
            problems.append("stop_control must be three non-negative weights")
        probs = (
            self.four_way_prob,
            self.parking_prob,
            self.crosswalk_prob,
            self.lane_change_prob,
            self.lead_vehicle_prob,
            self.stopped_lead_prob,
            self.focal_past_junction_prob,
        )
        if not all(0.0 <= p <= 1.0 for p in probs):
            problems.append("probabilities must lie in [0, 1]")
        if min(self.max_pedestrians, self.max_parked) < 0 or self.lateral_accel <= 0 or self.sensor_range_m <= 0:
            problems.append("counts must be non-negative, lateral_accel and sensor_range_m positive")
        if problems:
            raise ValueError(f"invalid SyntheticConfig: {'; '.join(problems)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SyntheticConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        known = {f.name: f for f in fields(SyntheticConfig)}
        unknown = set(d) - set(known)
        if unknown:
            raise ValueError(f"unknown synthetic config keys: {sorted(unknown)}")
        kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return SyntheticConfig(**kwargs)


ARGOVERSE1: Final = "argoverse1"
ARGOVERSE2: Final = "argoverse2"
# The benchmarks' time splits at 10 Hz: Argoverse 1 observes 2 s and predicts 3 s, Argoverse 2 observes 5 s
# and predicts 6 s.
_SPLITS: Final = {ARGOVERSE1: (20, 30), ARGOVERSE2: (50, 60)}
PROTOCOLS: Final = tuple(_SPLITS)


def protocol_config(name: str, base: SyntheticConfig | None = None) -> SyntheticConfig:
    """``base`` (default: the defaults) with the 10 Hz time split of benchmark ``name`` (:data:`PROTOCOLS`)."""
    if name not in _SPLITS:
        raise ValueError(f"unknown synthetic protocol {name!r}; expected one of {list(PROTOCOLS)}")
    history, future = _SPLITS[name]
    return replace(base or SyntheticConfig(), hz=10.0, history_steps=history, future_steps=future)
