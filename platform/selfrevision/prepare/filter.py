"""The VLM quality filter: the paper's prompt, a tolerant reply parser and the decision rule.

The prompt asks for ``{"blurry", "darkness", "zoomed-in", "far-out", "decision"}``. Models spell
the keys and values loosely (``Zoomed_In``, ``"OK"``, ``"Keep."``), so keys are normalised to
lower case with hyphens and values to lower case without surrounding punctuation. The published
rule keeps an image only if ``decision`` is ``keep`` *and* ``zoomed-in`` is ``ok``; the rule is
the config's ``filter.keep_if`` (field -> accepted values). A reply is usable only if it holds a
JSON object with every field the rule reads; anything else is retried and, if it never becomes
usable, recorded (``filter.on_invalid``) instead of silently dropping the image as the published
code did.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from selfrevision.prompts import ParseResult, parse_json_reply


def normalise_key(key: str) -> str:
    """``"Zoomed_In"``, ``"zoomed in"`` and ``" zoomed-in "`` all become ``"zoomed-in"``."""
    return re.sub(r"[\s_]+", "-", str(key).strip().lower())


def normalise_value(value) -> str:
    """``" Keep. "`` -> ``"keep"``; ``"Too  Zoomed-In"`` -> ``"too zoomed-in"``."""
    text = re.sub(r"\s+", " ", str(value).strip().lower())
    return text.strip(" .,;:!*\"'`")


def parse_filter_reply(text: str | None, keep_if: dict[str, list[str]]) -> ParseResult:
    """The normalised verdict (field -> value) if the reply has every field ``keep_if`` reads."""
    parsed = parse_json_reply(text)
    if not parsed.ok:
        return parsed
    verdict = {normalise_key(k): normalise_value(v) for k, v in parsed.value.items()}
    missing = [key for key in keep_if if normalise_key(key) not in verdict]
    if missing:
        return ParseResult(verdict, False, "missing_keys", f"the reply has no {', '.join(missing)}")
    return ParseResult(verdict, True, parsed.method)


@dataclass
class FilterDecision:
    keep: bool
    reasons: list[str] = field(default_factory=list)  # "<field>=<value>" for each field that failed


def apply_keep_if(verdict: dict[str, str], keep_if: dict[str, list[str]]) -> FilterDecision:
    """Keep only if every field of the rule has an accepted value."""
    reasons = []
    for key, accepted in keep_if.items():
        value = verdict.get(normalise_key(key))
        if value not in {normalise_value(a) for a in accepted}:
            reasons.append(f"{normalise_key(key)}={value}")
    return FilterDecision(not reasons, reasons)
