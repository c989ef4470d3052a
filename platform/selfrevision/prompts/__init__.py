"""The paper's prompts as versioned templates, and tolerant parsers for what models reply."""

from selfrevision.prompts.parsing import (
    PARSERS,
    ParseResult,
    parse_critique,
    parse_json_reply,
    parse_plan,
    parse_verify,
    plan_steps,
)
from selfrevision.prompts.templates import PROMPTS, PromptTemplate, SystemPrompt, get_prompt, system_prompt_text

__all__ = [
    "PARSERS",
    "PROMPTS",
    "ParseResult",
    "PromptTemplate",
    "SystemPrompt",
    "get_prompt",
    "system_prompt_text",
    "parse_critique",
    "parse_json_reply",
    "parse_plan",
    "parse_verify",
    "plan_steps",
]
