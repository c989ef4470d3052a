"""Parsers never raise on model output, and say how they succeeded."""

import pytest

from selfrevision.errors import ConfigError
from selfrevision.prompts import (
    PROMPTS,
    get_prompt,
    parse_critique,
    parse_json_reply,
    parse_plan,
    parse_verify,
    plan_steps,
)
from selfrevision.prompts.parsing import parse_critique_reference, parse_plan_reference, parse_verify_reference


@pytest.mark.parametrize(
    "text, expected",
    [
        ("Yes", True), ("yes", True), ("**yes**", True), ("Yes.", True), ("YES, plan 2 is better", True),
        ("No", False), ("no.", False), ("**No**", False), ("I would say no", False),
        ("Plan 2: yes", True),
    ],
)
def test_verify_answers(text, expected):
    result = parse_verify(text)
    assert result.ok and result.value is expected


@pytest.mark.parametrize("text", ["", "   ", None, "Plan 2 is clearly superior"])
def test_verify_unparseable_is_not_a_crash(text):
    result = parse_verify(text)
    assert not result.ok and result.value is None


def test_plan_tags_greedy_between_first_open_and_last_close():
    text = "Sure!\n<plan>\n1. Walk to the sink\n2. Pick up the <plan> cup\n</plan> bye </plan>"
    result = parse_plan(text)
    assert result.ok and result.method == "tags"
    assert result.value.startswith("1. Walk to the sink") and result.value.endswith("bye")


def test_plan_unclosed_tag_from_truncated_output():
    result = parse_plan("<plan>1. Open the fridge\n2. Take the")
    assert result.ok and result.method == "open_tag" and "Open the fridge" in result.value


def test_plan_json_with_fences_and_trailing_text():
    text = '```json\n{"Revised Plan": "1. Go\\n2. Grab"}\n```\nHope this helps!'
    result = parse_plan(text)
    assert result.ok and result.method == "json" and result.value == "1. Go\n2. Grab"


def test_plan_json_list_of_steps():
    result = parse_plan('{"Plan": ["Navigate to the desk", "Stack the papers"]}')
    assert result.value == "1. Navigate to the desk\n2. Stack the papers"


def test_plan_numbered_list_without_tags():
    result = parse_plan("1) Go to the clock\n2) Grab the clock\n3) Adjust the time")
    assert result.ok and result.method == "numbered"
    assert plan_steps(result.value) == ["Go to the clock", "Grab the clock", "Adjust the time"]


def test_plan_pipe_separated_steps():
    result = parse_plan("Navigate to the Monitor | Identify the Flight Section | Read the Status")
    assert result.ok and result.method == "pipes"
    assert plan_steps(result.value)[1] == "Identify the Flight Section"


def test_reference_csv_steps_split():
    steps = plan_steps("1. Navigate to the Cabinet |2. Organize Magazines Neatly |3. Align Remote Controls")
    assert steps == ["Navigate to the Cabinet", "Organize Magazines Neatly", "Align Remote Controls"]


@pytest.mark.parametrize("text", ["", None, "I cannot help with that."])
def test_plan_failures_fall_back_to_raw_text(text):
    result = parse_plan(text)
    assert not result.ok
    assert result.value == (text or "").strip()


def test_critique_tags_raw_and_empty():
    assert parse_critique("<critic>1. Missing the cup</critic>").value == "1. Missing the cup"
    raw = parse_critique("The plan ignores the sink.")
    assert raw.ok and raw.method == "raw"
    empty = parse_critique("")
    assert not empty.ok and empty.value == ""  # the published code crashed here


@pytest.mark.parametrize(
    "text",
    [
        '{"decision": "keep", "blurry": "ok"}',
        '```json\n{"decision": "keep", "blurry": "ok"}\n```',
        'Here you go: {"decision": "keep", "blurry": "ok"} -- done',
        "{'decision': 'keep', 'blurry': 'ok'}",
        '{"decision": "keep", "blurry": "ok",}',
        '{"decision": "keep", "blurry": "ok"',
    ],
)
def test_json_reply_tolerance(text):
    result = parse_json_reply(text)
    assert result.ok and result.value["decision"] == "keep"


@pytest.mark.parametrize("text", ["", "not json at all", "[1, 2, 3]", "{broken: ,}"])
def test_json_reply_failures(text):
    result = parse_json_reply(text)
    assert not result.ok and result.value is None


def test_prompts_are_versioned_and_render():
    assert len(PROMPTS) >= 11
    critique = get_prompt("critique").render(user_input="Tidy up", current_plan="1. Go")
    assert 'User Input: "Tidy up"' in critique and "<critic>" in critique
    verify = get_prompt("verify@paper-v1")
    assert set(verify.fields) == {"user_input", "initial_plan", "revised_plan"}
    rubric = get_prompt("judge_rubric").render(user_input="x", plan_steps_json='["1. a"]')
    assert '"high_level_plan": ["1. a"]' in rubric
    with pytest.raises(ConfigError, match="unknown prompt"):
        get_prompt("critique@v9")


# --- parsing: reference (the published code's reading) -----------------------------------

@pytest.mark.parametrize(
    "text, tolerant, reference",
    [
        ("Yes", True, True),
        ("yes.", True, True),
        ("**Yes**", True, True),  # letters only: "**yes**" -> "yes"
        ("I think yes", True, False),  # the first token decides
        ("Plan 2: yes", True, False),
        ("Yes, but no", True, True),
        ("No", False, False),
        ("yess", None, False),  # tolerant finds no yes/no word: unparsed
    ],
)
def test_verify_first_token_both_ways(text, tolerant, reference):
    assert parse_verify(text).value is tolerant
    parsed = parse_verify_reference(text)
    assert parsed.ok and parsed.value is reference and parsed.method == "first_token"


@pytest.mark.parametrize("text", ["", "   \n"])
def test_verify_reference_empty_is_a_failed_parse_where_the_published_code_crashed(text):
    parsed = parse_verify_reference(text)
    assert (parsed.ok, parsed.value, parsed.method) == (False, None, "empty")


@pytest.mark.parametrize(
    "text, tolerant_ok, reference_ok",
    [
        ("<plan>1. Go</plan>", True, True),
        ("1. Go to the sink\n2. Wash the cup", True, False),  # numbered list, no tags
        ("Go to the sink | Wash the cup", True, False),  # pipes
        ("<plan>1. Go to the sink\n2. Wash", True, False),  # unclosed (truncated) tag
        ('{"Plan": "1. Go"}', True, True),
        ('{"Revised Plan": "1. Go", "Plan": "1. Stay"}', True, True),
        ('{"steps": ["Go"]}', True, False),  # only "Revised Plan" / "Plan" count
        ("<PLAN>1. Go</PLAN>", True, False),  # the published tags are lower-case
    ],
)
def test_plan_structures_accepted_both_ways(text, tolerant_ok, reference_ok):
    assert parse_plan(text).ok is tolerant_ok
    parsed = parse_plan_reference(text)
    assert parsed.ok is reference_ok
    if not reference_ok:
        assert parsed.value == text.strip()  # the raw text, flagged


def test_plan_reference_reads_json_only_when_braces_are_present():
    # braces anywhere switch the published reader to JSON: a tagged plan with "{...}" fails
    text = "<plan>1. Put the {red} cup away</plan>"
    assert parse_plan(text).value == "1. Put the {red} cup away"
    assert not parse_plan_reference(text).ok
    assert parse_plan_reference('Here: {"Revised Plan": "1. Go"} done').value == "1. Go"


def test_plan_reference_greedy_span_drops_inner_tags():
    parsed = parse_plan_reference("x <plan>1. A</plan> and <plan>2. B</plan> y")
    assert (parsed.value, parsed.method) == ("1. A and 2. B", "tags")
    assert not parse_plan_reference("<plan> </plan>").ok  # empty: a failed parse here


def test_critique_reference_untagged_text_is_used_but_flagged_and_empty_fails():
    assert parse_critique_reference("<critic>1. Too vague</critic>").value == "1. Too vague"
    raw = parse_critique_reference("The plan misses the cup.")
    assert (raw.value, raw.ok, raw.method) == ("The plan misses the cup.", False, "raw")
    for empty in ("", "  ", "<critic> </critic>"):
        assert parse_critique_reference(empty).method == "empty"
        assert parse_critique_reference(empty).value == ""
