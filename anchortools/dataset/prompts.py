"""Prompt and answer text in SimLingo's format, and the token conventions of the dataset.

The trainer adds exactly :data:`ANCHOR_CONTROL_TOKEN`, the ``K`` strings
``ANCHOR_TOKEN_FORMAT.format(k=k)`` (``k = 0 .. K-1``), :data:`TARGET_POINT_TOKEN` and the two
dream-mode tokens to its vocabulary. Every answer ends with
``"<ANCHOR> <anchor_{k}>"`` where ``k`` is the nearest anchor of the row's trajectory.
"""

from __future__ import annotations

import re

import numpy as np

__all__ = [
    "ANCHOR_CONTROL_TOKEN",
    "ANCHOR_TOKEN_FORMAT",
    "ANCHOR_TOKEN_RE",
    "COMMAND_SENTENCES",
    "INSTRUCTION_FOLLOWING_TOKEN",
    "SAFETY_TOKEN",
    "TARGET_POINT_TOKEN",
    "anchor_suffix",
    "anchor_token",
    "driving_prompt",
    "nav_text",
    "prompt_head",
    "special_tokens",
    "speed_text",
]

#: Control token that starts anchor-token prediction (the paper's inserted control token).
ANCHOR_CONTROL_TOKEN = "<ANCHOR>"
#: Anchor token of anchor ``k`` (0-based, one per codebook anchor).
ANCHOR_TOKEN_FORMAT = "<anchor_{k}>"
#: Matches the anchor token at the end of an answer; group 1 is ``k``.
ANCHOR_TOKEN_RE = re.compile(r"<ANCHOR> <anchor_(\d+)>$")
#: Placeholder whose embedding the model replaces by an MLP of a target point (two per prompt).
TARGET_POINT_TOKEN = "<TARGET_POINT>"
#: Dream prompts start with one of these (SimLingo's two dreamer modes).
SAFETY_TOKEN = "<SAFETY>"
INSTRUCTION_FOLLOWING_TOKEN = "<INSTRUCTION_FOLLOWING>"

#: SimLingo's navigational command sentences (``get_navigational_conditioning``), by command.
COMMAND_SENTENCES: dict[int, str] = {
    1: "go left at the next intersection",
    2: "go right at the next intersection",
    3: "go straight at the next intersection",
    4: "follow the road",
    5: "do a lane change to the left",
    6: "do a lane change to the right",
}


def anchor_token(k: int) -> str:
    """The anchor token of anchor ``k``."""
    return ANCHOR_TOKEN_FORMAT.format(k=int(k))


def anchor_suffix(k: int) -> str:
    """``"<ANCHOR> <anchor_{k}>"``: the end of every answer."""
    return f"{ANCHOR_CONTROL_TOKEN} {anchor_token(k)}"


def special_tokens(k: int) -> list[str]:
    """Every token the trainer must add to the vocabulary for a codebook of ``k`` anchors."""
    return [
        ANCHOR_CONTROL_TOKEN,
        TARGET_POINT_TOKEN,
        SAFETY_TOKEN,
        INSTRUCTION_FOLLOWING_TOKEN,
        *(anchor_token(i) for i in range(k)),
    ]


def speed_text(speed: float) -> str:
    """``"Current speed: 5.3 m/s."`` (rounded to 0.1 as SimLingo)."""
    return f"Current speed: {float(speed):.1f} m/s."


def nav_text(command: int, target_point: np.ndarray, use_command: bool) -> str:
    """The navigation part of a prompt.

    ``use_command`` false gives ``"Target waypoint: <TARGET_POINT><TARGET_POINT>."``; true gives
    SimLingo's command sentence, e.g. ``"Command: go left at the next intersection in 23
    meter."`` with the distance to the target point rounded to a metre (follow-the-road has no
    distance).
    """
    if not use_command:
        return f"Target waypoint: {TARGET_POINT_TOKEN}{TARGET_POINT_TOKEN}."
    cmd = int(command)
    sentence = COMMAND_SENTENCES.get(cmd, COMMAND_SENTENCES[4])
    if cmd == 4 or cmd not in COMMAND_SENTENCES:
        return f"Command: {sentence}."
    dist = round(float(np.hypot(target_point[0], target_point[1])))
    return f"Command: {sentence} in {dist} meter."


def prompt_head(speed: float, command: int, target_point: np.ndarray, use_command: bool) -> str:
    """Speed and navigation, the start of every prompt (:func:`speed_text`, :func:`nav_text`)."""
    return f"{speed_text(speed)} {nav_text(command, target_point, use_command)}"


def driving_prompt(speed: float, command: int, target_point: np.ndarray, use_command: bool) -> str:
    """The prompt of a plain driving row (``make-dataset``'s, and a closed-loop driver's)."""
    return f"{prompt_head(speed, command, target_point, use_command)} Predict the waypoints."
