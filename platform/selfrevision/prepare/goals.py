"""Goal generation: turn one reply into one (image, request) pair per generated user request.

The paper's prompt (and its variants) asks for nine keys, ``User_Input1``, ``Steps1``,
``Robot_Response1`` ... ``Robot_Response3``, with the steps separated by ``|``. Key spelling is
tolerated (case, ``_``/space/``-`` ignored), and so are steps given as a list. Request ``k`` exists
if ``User_Input<k>`` is a non-empty string; its steps become the pair's ``reference_plan`` (one
numbered step per line, the platform's plan format) and its robot response is kept too. A reply
with no usable request at all is a failed parse.

A pair's id is derived from the image id, the prompt id and the request's slot ``k`` — not from
the generated text — so if an image's goals are ever generated twice (a retried task), both
copies carry the same ids and the shard deduplication keeps exactly one.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

from selfrevision.prompts import ParseResult, parse_json_reply, plan_steps


@dataclass(frozen=True)
class GeneratedGoal:
    index: int  # the request's slot in the reply, from 1
    request: str
    steps: tuple[str, ...]
    robot_response: str | None

    @property
    def reference_plan(self) -> str | None:
        return "\n".join(f"{i}. {s}" for i, s in enumerate(self.steps, 1)) if self.steps else None


def _key(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", str(name).lower())


def _steps(value) -> tuple[str, ...]:
    if isinstance(value, list):
        value = "\n".join(str(v) for v in value)
    if not isinstance(value, str):
        return ()
    return tuple(plan_steps(value))


def _text(value) -> str | None:
    return (value.strip() or None) if isinstance(value, str) else None


def parse_goals(text: str | None, requests_per_image: int) -> ParseResult:
    """The goals of a reply (value: ``list[GeneratedGoal]``); ok if at least one request is usable."""
    parsed = parse_json_reply(text)
    if not parsed.ok:
        return parsed
    fields = {_key(k): v for k, v in parsed.value.items()}
    goals = []
    for k in range(1, requests_per_image + 1):
        request = _text(fields.get(f"userinput{k}"))
        if request:
            goals.append(
                GeneratedGoal(k, request, _steps(fields.get(f"steps{k}")), _text(fields.get(f"robotresponse{k}")))
            )
    if not goals:
        return ParseResult([], False, "no_requests", f"no User_Input1..{requests_per_image} in the reply")
    return ParseResult(goals, True, parsed.method)


def goal_pair_id(image_id: str, prompt_id: str, index: int) -> str:
    """The stable id of the pair in slot ``index`` of an image's goals under one prompt."""
    return hashlib.sha1(f"{image_id}\x00{prompt_id}\x00{index}".encode()).hexdigest()[:16]
