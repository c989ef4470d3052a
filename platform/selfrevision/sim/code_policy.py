"""Code as policies: a model turns a plan into Python over the block world's primitive API.

The prompt (``code_policy`` in the prompt registry) is this project's own (the paper does not
publish one): it documents the five primitives and the coordinate convention, gives one short
worked example, lists the scene's objects and asks for code only. Any
:class:`~selfrevision.engines.Engine` can answer it, one query per (case, plan) through
:class:`~selfrevision.engines.asker.Asker`; the code is then run by
:func:`selfrevision.sim.sandbox.run_policy_code`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from selfrevision.engines import Engine, SamplingParams
from selfrevision.engines.asker import Asker, Query, as_text
from selfrevision.prompts import get_prompt
from selfrevision.sim.config import CodePolicySettings
from selfrevision.sim.scenes import Case

_FENCE = re.compile(r"```[ \t]*(?:python|py)?[ \t]*\n(.*?)(?:```|$)", re.DOTALL | re.IGNORECASE)
_CODE_TAG = re.compile(r"<code>(.*?)(?:</code>|$)", re.DOTALL | re.IGNORECASE)


def policy_prompt(case: Case, plan: str) -> str:
    return get_prompt("code_policy").render(objects=", ".join(case.block_names), goal=case.user_input,
                                            plan=plan.strip())


def extract_code(text: str) -> str:
    """The code in a model's answer: the first fenced block, else a ``<code>`` part, else all of it."""
    for pattern in (_FENCE, _CODE_TAG):
        match = pattern.search(text)
        if match:
            return match.group(1).strip("\n")
    return text.strip()


@dataclass
class PolicyCode:
    code: str | None
    raw: str
    error: str | None = None


def write_policy_code(engine: Engine, cases: Sequence[Case], plans: Sequence[str],
                      settings: CodePolicySettings | None = None) -> list[PolicyCode]:
    """One query per (case, plan), all in flight together; a failed generation gives ``code=None``."""
    settings = settings or CodePolicySettings()
    if len(cases) != len(plans):
        raise ValueError(f"{len(cases)} cases but {len(plans)} plans")
    sampling = SamplingParams(temperature=settings.temperature, max_tokens=settings.max_tokens)
    queries = [Query(str(i), policy_prompt(c, p)) for i, (c, p) in enumerate(zip(cases, plans))]
    answers = Asker(engine, sampling, concurrency=max(len(queries), 1)).ask(queries, as_text)
    out = []
    for query in queries:
        answer = answers[query.key]
        if answer.error is not None:
            out.append(PolicyCode(None, answer.reply, f"code generation failed: {answer.error}"))
        else:
            out.append(PolicyCode(extract_code(answer.reply), answer.reply))
    return out
