"""VQA pairs whose answers are computed from the sample and its scene.

Questions (key: question -> answer):

- ``speed``: current speed, rounded to 0.1 m/s;
- ``next_action``: the expert's route and speed action (see :mod:`commentary`);
- ``brake``: yes when the speed action is stop, remain stopped or decelerate, with the leading
  vehicle as the reason where there is one;
- ``command``: the navigation command;
- ``vehicle_ahead`` (scene only): the nearest vehicle ahead (``x > 0``, ``|y| <= x``, within
  50 m) and its distance, rounded to a metre;
- ``count_20m`` (scene only): how many agents are within 20 m of the ego at t0 (all agents of
  the log at that time, not only the nearest ``max_agents``).
"""

from __future__ import annotations

import numpy as np

from anchortools.dataset.commentary import (
    ROUTE_ACTIONS,
    ROUTE_PHRASES,
    SPEED_ACTIONS,
    SPEED_PHRASES,
    Facts,
    object_word,
)
from anchortools.dataset.prompts import COMMAND_SENTENCES
from anchortools.dataset.scene import Scene
from anchortools.dataset.seeding import choice

__all__ = ["QUESTIONS", "SCENE_QUESTIONS", "vqa_pairs"]

#: Question key -> question text.
QUESTIONS: dict[str, str] = {
    "speed": "What is the current speed of the ego vehicle?",
    "next_action": "What will the ego vehicle do next?",
    "brake": "Does the ego vehicle need to brake? Why?",
    "command": "What is the navigation command?",
    "vehicle_ahead": "What is the nearest vehicle ahead of the ego vehicle and how far away is it?",
    "count_20m": "How many road users are within 20 m of the ego vehicle?",
}
#: Questions asked only where the log store has the sample's scene.
SCENE_QUESTIONS = ("vehicle_ahead", "count_20m")
_BRAKE = ("stop", "remain_stopped", "decelerate")


def _answer(
    key: str, i: int, speed: float, command: int, facts: Facts, scene: Scene, phrase: int
) -> str:
    sa = SPEED_ACTIONS[facts.speed_action[i]]
    if key == "speed":
        return f"The current speed is {speed:.1f} m/s."
    if key == "next_action":
        route = ROUTE_PHRASES[ROUTE_ACTIONS[facts.route_action[i]]][phrase]
        return (
            f"The ego vehicle will {route[0].lower() + route[1:]} and {SPEED_PHRASES[sa][phrase]}."
        )
    if key == "brake":
        if sa not in _BRAKE:
            return "No, the ego vehicle does not need to brake."
        slot = int(facts.lead_slot[i])
        if slot >= 0:
            d = round(float(facts.lead_dist[i]))
            obj = object_word(scene, i, slot)
            return f"Yes, the ego vehicle needs to brake because of the {obj} {d} m ahead."
        return "Yes, the ego vehicle needs to brake."
    if key == "command":
        return f"The command is to {COMMAND_SENTENCES.get(int(command), COMMAND_SENTENCES[4])}."
    if key == "vehicle_ahead":
        slot = int(facts.ahead_slot[i])
        if slot < 0:
            return "There is no vehicle ahead of the ego vehicle."
        d = round(float(facts.ahead_dist[i]))
        return f"The nearest vehicle ahead is a {object_word(scene, i, slot)}, {d} m away."
    if key == "count_20m":
        c = int(scene.n_within_20[i])
        return (
            "There is 1 road user within 20 m."
            if c == 1
            else f"There are {c} road users within 20 m."
        )
    raise KeyError(key)


def vqa_pairs(
    speed: np.ndarray,
    command: np.ndarray,
    facts: Facts,
    scene: Scene,
    keys: np.ndarray,
    stream: int,
) -> list[tuple[str, str, str]]:
    """One ``(question key, question, answer)`` per sample, the question drawn per sample."""
    base = [k for k in QUESTIONS if k not in SCENE_QUESTIONS]
    full = list(QUESTIONS)
    n_choices = np.where(scene.has_log, len(full), len(base))
    q = choice(keys, stream, n_choices)
    phrase = choice(keys, stream + 1, 3)
    out = []
    for i in range(len(keys)):
        key = (full if scene.has_log[i] else base)[q[i]]
        out.append(
            (
                key,
                QUESTIONS[key],
                _answer(key, i, float(speed[i]), int(command[i]), facts, scene, phrase[i]),
            )
        )
    return out
