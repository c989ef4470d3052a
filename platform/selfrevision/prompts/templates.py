"""Every prompt of the paper's appendix, in one place, as versioned templates.

Each template has a ``name`` and a ``version``; results record ``name@version`` so a cached
judgment or a trained checkpoint can say exactly which wording produced it. Changing a wording
means adding a new version, never editing an old one in place. Variants (e.g. other goal
generation prompts) are selected in config by ``name@version``.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from functools import cached_property
from typing import Annotated

from pydantic import AfterValidator

from selfrevision.errors import ConfigError


@dataclass(frozen=True)
class PromptTemplate:
    name: str
    version: str
    text: str

    @property
    def id(self) -> str:
        return f"{self.name}@{self.version}"

    @cached_property  # parsed once: every model call renders a template
    def fields(self) -> tuple[str, ...]:
        return tuple(f for _, f, _, _ in string.Formatter().parse(self.text) if f)

    def render(self, **values: str) -> str:
        missing = [f for f in self.fields if f not in values]
        if missing:
            raise KeyError(f"prompt {self.id} needs {missing}")
        return self.text.format(**{f: values[f] for f in self.fields})


# --- Self-distillation (paper, appendix "Self-Distillation/Improvement") -------------------

INITIAL_PLAN = PromptTemplate("initial_plan", "paper-v1", """\
You are writing instructions for a robot in the image. Make a detailed plan which responds to the users input. \
You can only use the items you see in the given image and must make your plan specific to this setting.

You should respond with only the numbered plan which starts with "<plan>" and ends with "</plan>".
No other text should be outputted. Do not use any markdown formatting, code block symbols (such as triple \
backticks), headings, summaries, or nested bullet points

User Input: "{user_input}\"""")

CRITIQUE = PromptTemplate("critique", "paper-v1", """\
You are reviewing a high-level plan for a robot based on a user request and an image of the environment.

Your goal is to identify critical flaws, gaps, or missed opportunities that would significantly improve the \
plan's feasibility, clarity, or alignment with the depicted environment. Focus on major missing steps, \
unrealistic assumptions, or vague actions that reduce the quality of the plan. Avoid nitpicking or commenting \
on minor stylistic issues.

Ground your feedback in the visual context and user intent. Prioritize issues that would materially impact \
the robot's ability to execute the task successfully.

Output a clean, single-level numbered list of feedback enclosed between <critic> and </critic>. Each item \
should describe one clear issue or suggestion for meaningful improvement.

Do not suggest rewordings or edits—focus only on diagnosing problems.

User Input: "{user_input}"

Current Plan: "{current_plan}\"""")

REVISE = PromptTemplate("revise", "paper-v1", """\
You are revising a high-level robot plan based on critical feedback, the user's request, and an image of the \
environment.

Use the feedback to identify key flaws and address them with substantive improvements. Focus on clarity, \
feasibility, and grounding the plan in the actual visual context. Prioritize corrections that enable the \
robot to effectively and realistically complete the task.

Make **meaningful changes**, not surface-level edits. Omit redundant or overly detailed instructions that \
don't improve execution. Avoid speculative details unless they're clearly justified by the visual context.

Output a clean, single-level numbered list of steps enclosed between <plan> and </plan>. Do not include \
titles, nested lists, extra commentary, or any formatting besides the numbering.

User Input: "{user_input}"

Current Plan: "{current_plan}"

Feedback: "{criticism}\"""")

REVISE_NO_FEEDBACK = PromptTemplate("revise_no_feedback", "paper-v1", """\
You are revising a high-level plan for a robot. You will be given a user's input and the current plan. \
Your task is to revise and improve the plan.

When revising:
1. Make sure to use only objects visible in the image
2. Provide a step-by-step plan specific to the setting
3. Address all aspects of the user input
4. Ensure logical ordering of actions
5. Add spatial details where needed
6. Ensure all actions are feasible in the environment shown

Respond only with the revised, numbered steps which starts with "<plan>" and ends with "</plan>". Do not \
include any additional text. Do not use markdown formatting or code block symbols (such as triple backticks).

User Input: {user_input}
Current Plan: {current_plan}""")

VERIFY = PromptTemplate("verify", "paper-v1", """\
You are evaluating two sets of instructions for a robot in the image.
You will be given a user input and two high-level plans.
Compare the two plans and respond with "yes" if Plan 2 better fulfills the user request than Plan 1; \
otherwise, respond with "no".
Good plans generally use only items visible in the image and are specific to the setting shown.
A better plan more effectively uses only items visible in the image and is more specific to the setting shown.
It also demonstrates stronger coverage, more logical order, greater completeness, and better grounding in \
the image.
Do not use any markdown formatting or code block symbols (such as triple backticks).

User Input: "{user_input}"

Plan 1: "{initial_plan}"

Plan 2: "{revised_plan}\"""")

# --- Baselines ------------------------------------------------------------------------------

FEWSHOT_PLAN = PromptTemplate("fewshot_plan", "paper-v1", """\
You are writing instructions for a robot in the image. Make a detailed plan which responds to the users input.
You can only use the items you see in the given image and must make your plan specific to this setting.
You should respond with only the numbered plan and no other text should be outputted.
Do not use any markdown formatting or code block symbols (such as triple backticks).

Example 1
User Input: Hmm, I don't think the time on that clock is correct.
Plan: 1. Navigate to the Clock
2. Grab the Clock
3. Adjust the Time to 12:15
4. Return the Clock

Example 2
User Input: Can you make my drink colder?
Plan: 1. Navigate to the Fridge
2. Open the Freezer Door
3. Locate the Ice Tray
4. Collect the Ice
5. Close the Freezer Door
6. Navigate back to the Person
7. Put the Ice in the Drink

Example 3
User Input: Can you hang this picture for me?
Plan: 1. Pick up the Hammer and Nail
2. Insert Nail into the Wall with Hammer
3. Put Down the Tools
4. Pick up Picture
5. Hang the Picture

User Input: {user_input}
Plan:""")

# Best-of-N's selection step: the paper says "a final inference step to select the best plan" without
# giving its wording, so this one is the project's own (hence the "project" version tag).
SELECT_BEST = PromptTemplate("select_best", "project-v1", """\
You are choosing the best of several high-level plans for a robot in the image.
Good plans use only items visible in the image, are specific to the setting shown, cover the whole user \
request, are in a logical order and are complete.

User Input: "{user_input}"

{numbered_plans}

Respond with only the number of the best plan.""")

# --- Evaluation -----------------------------------------------------------------------------

# The project's pairwise judge (the default): the paper's five criteria as its annotation
# instructions state them, asking for the JSON keys the published judge reads (A / B / Tie per
# criterion). Neither the paper's nor the published code's wording verbatim, hence "project";
# the published judge's own prompt is judge_pairwise@authors-v1 below.
JUDGE_PAIRWISE = PromptTemplate("judge_pairwise", "project-v1", """\
You will be given a user input and two corresponding plans (Plan A and Plan B) with high-level steps that \
can be used by a robot to respond to the user input in a specific setting. I will also provide an image of \
the setting when available.

Your task is to evaluate which plan is better based on the following criteria:

### Coverage (Does the plan fully address the user input?)
- Does the plan thoroughly address all aspects of the user input without omissions?
- Does the plan cover the main points of the user input, or does it miss details?

### Ordering (Is the plan well-ordered?)
- Is the sequence of steps logical and efficient?
- Would any reordering of steps improve the plan?

### Completeness (Is the plan complete and informative?)
- Does the plan provide a complete picture of what needs to be done?
- Are the steps specific and detailed enough?
- Are there any gaps in the plan?

### Image Groundedness (Can this plan be carried out in the specific setting shown in the image?)
- Are all objects and actions mentioned clearly present or possible in the given setting in the image?
- Is the plan specific and well grounded to the setting seen in the image?

### Overall Assessment
- Considering all criteria above, which plan is better overall?

User Input: "{user_input}"

Plan A:
{plan_a}

Plan B:
{plan_b}

Respond strictly in JSON format with the keys "Coverage", "Coverage Explanation", "Ordering", \
"Ordering Explanation", "Completeness", "Completeness Explanation", "Image-Grounded", \
"Image-Grounded Explanation", "Overall" and "Overall Explanation". Each criterion's value is "A", "B" or \
"Tie"; keep each explanation brief (< 10 words). Do not use any markdown formatting or code block symbols \
(such as triple backticks).""")

JUDGE_RUBRIC = PromptTemplate("judge_rubric", "paper-v1", """\
You will be given an image of a setting, a user input and a corresponding plan with high-level steps that \
can be used by a robot to respond to the user input in that setting. Only output a valid json (python \
dictionary) and keep any explanation brief < 10 words.
Your task is to evaluate the plan based on the following five criteria:

Coverage (Does the plan fully address the user input?)
- 5 (Definitely): The plan thoroughly addresses all aspects of the user input without omissions.
- 4 (Mostly): The plan covers the main points of the user input, but might miss a few minor details.
- 3 (Somewhat): The plan addresses some aspects of the user input, but not comprehensively.
- 2 (Slightly): The plan barely touches on the user's input and misses several key points.
- 1 (Not at all): The plan fails to address the user input or is irrelevant.

Ordering (Is the plan well-ordered?)
- 5 (Definitely): The ordering does not need any changes.
- 4 (Mostly): The ordering is generally good, but there might be a few minor adjustments.
- 3 (Somewhat): I could see reordering some of these, but it would be more of a stylistic change.
- 2 (Slightly): The ordering could use some improvements, but it's not entirely bad.
- 1 (Not at all): Ordering is bad or nonsensical.

Completeness (Is the plan complete and informative?)
- 5 (Definitely): The plan provides a complete and informative picture of what needs to be done to respond \
to the user input.
- 4 (Mostly): The plan is mostly complete and informative, with only a few minor gaps.
- 3 (Somewhat): The steps are somewhat general, but overall you get what you need. You might need a few \
minor details.
- 2 (Slightly): The plan is missing several key details and is not fully clear.
- 1 (Not at all): The plan is really bland and dominated by unnecessary, irrelevant, and/or repetitive \
steps, or key steps are missing.

Image Grounded (Can this plan be carried out in the specific setting shown in the image?)
- 5 (Definitely): All objects and actions mentioned are clearly present in the image; the plan is specific \
to the setting seen in the image.
- 4 (Mostly): The plan makes sense for the setting seen in the image, with only minor mismatches (e.g., one \
object might be assumed but not shown, or include vague actions to be done in the image presented).
- 3 (Somewhat): The plan is partially grounded in the setting shown in the image, but some steps rely on \
questionable assumptions about what's available or possible to be done.
- 2 (Slightly): Several actions or objects don't appear to match the specific setting in the image, making \
the plan hard to execute as described.
- 1 (Not at all): The plan feels unrealistic or unrelated to the specific setting in the image—objects are \
used that are not in the image, actions are implausible or vague, or it seems like the setting was ignored \
entirely.

Overall (Is the plan overall good?)
- 5 (Definitely): The plan is overall good. A good plan should be well-ordered, complete, and contain no \
repetitive or unnecessary steps.
- 4 (Mostly): The plan is mostly good. It's generally well-organized and complete but could use some \
improvements in detail or clarity.
- 3 (Somewhat): The steps are somewhat general, but overall you get what you need.
- 2 (Slightly): The plan is lacking in key details, and some steps feel unnecessary or unclear, but it \
somewhat meets the requirements.
- 1 (Not at all): The plan is really bland and not good with repetitive or unnecessary steps.
---

**Example 1 Input**
{{"user_input": "Can you take my picture with this background?", "high_level_plan": ["1. Navigate to the \
Arch", "2. Position at the Ideal Angle", "3. Adjust Camera Settings", "4. Capture the Panoramic Photo"]}}

**Example 1 Output**
{{"Coverage": 5, "Coverage Explanation": "The plan is completely relevant to the user input.", \
"Ordering": 5, "Ordering Explanation": "The steps are in the correct order.", "Completeness": 4, \
"Completeness Explanation": "The plan is mostly complete but lacks specific details about how to adjust the \
settings.", "Image Grounded": 4, "Image Grounded Explanation": "The plan includes only objects in the \
setting, but it maybe be hard to navigate through the rocks without more directions.", "Overall": 4, \
"Overall Explanation": "The plan is mostly good with minor gaps in detail."}}

**Example 2 Input**
{{"user_input": "I'm going on a roadtrip, can you grab me a snack?", "high_level_plan": ["1. Navigate to the \
Fridge", "2. Open the Fridge", "3. Grab a Grape"]}}

**Example 2 Output**
{{"Coverage": 4, "Coverage Explanation": "Although the plan does get food, one grape might not be enough \
food for a roadtrip.", "Ordering": 5, "Ordering Explanation": "The steps are in the correct order.", \
"Completeness": 2, "Completeness Explanation": "The plan does not bring the food to the human.", \
"Image Grounded": 5, "Image Grounded Explanation": "The plan includes objects in the setting.", \
"Overall": 3, "Overall Explanation": "The plan is only slightly address the user input but does not \
complete it."}}

Respond strictly in JSON format with the key "Coverage", "Coverage Explanation", "Ordering", "Ordering \
Explanation", "Completeness", "Completeness Explanation", "Image Grounded", "Image Grounded Explanation", \
"Overall", and "Overall Explanation". Do not use any markdown formatting or code block symbols (such as \
triple backticks).

**Input**
{{"user_input": "{user_input}", "high_level_plan": {plan_steps_json}}}""")

# --- Data preparation -----------------------------------------------------------------------

IMAGE_FILTER = PromptTemplate("image_filter", "paper-v1", """\
You are evaluating an image to decide whether it should be filtered out for data generation purposes.
An ideal image should provide clear environmental context for robots, as these images will be used to \
generate a list of tasks that robots can perform based on the given situation.
Specifically, images should be filtered out if they meet any of the following criteria:
1) too blurry (slight blurriness is acceptable if objects remain identifiable, but excessively blurry images \
should be excluded.),
2) too dark (some darkness is acceptable as long as objects can still be discerned. However, images that are \
too dark to identify objects should be filtered out.),
3) too zoomed-in (images that are overly focused on a single detail (e.g., close-ups of flowers or a single \
individual) and lack broader environmental context should be excluded.),
4) too far-out (images taken from too far away, like more than 100 feet away, or those that primarily \
capture abstract landscapes, making it difficult to infer meaningful tasks specific for the environment, \
should be filtered out).

Please provide feedback for each criterion and the overall decision in JSON format as shown in the example \
below:
{{"blurry":"blurry/ok","darkness":"too dark/quite dark/slightly dark/ok", "zoomed-in": "too \
zoomed-in/somewhat zoomed-in/ok", "far-out":"too far-out/somewhat far-out/ok", "decision":"keep/filter"}}""")

GOAL_GENERATION = PromptTemplate("goal_generation", "paper-v1", """\
Given an image generate 3 plausible user inputs from someone in the image directed at a robot, which would \
then cause the robot to do a task. The user inputs can be statements or questions.

Also, for each input, generate a list of high-level steps for the robot to finish the task. Make sure the \
high-level steps are specific to the setting in the image.

Lastly, for each input, generate a short response by the robot that indicates what it plans to do.

Do not mention the image or picture. The user inputs should be very different from each other and specific \
to the scene. Separate the high-level steps using "|". Respond strictly in JSON format with 9 keys: \
'User_Input1', 'Steps1', 'Robot_Response1',…, 'User_Input3', 'Steps3', 'Robot_Response3'. Do not use any \
markdown formatting or code block symbols (such as triple backticks).""")

# The paper says several like-versions of the goal prompt were used; this variant (the project's own
# wording) asks for household tasks that need manipulation, for more diverse requests.
GOAL_GENERATION_MANIPULATION = PromptTemplate("goal_generation", "project-manipulation-v1", """\
Look at the scene and write 3 different requests that a person in this place might give a helpful household \
robot. Each request should need the robot to move, pick up, open, clean or arrange things that are really \
in the scene, and the three requests should be about different objects.

For each request also write the high-level steps the robot would take, specific to this scene and separated \
by "|", and one short sentence the robot would say back.

Never mention the image or the picture. Respond strictly in JSON format with 9 keys: 'User_Input1', \
'Steps1', 'Robot_Response1', 'User_Input2', 'Steps2', 'Robot_Response2', 'User_Input3', 'Steps3', \
'Robot_Response3'. Do not use any markdown formatting or code block symbols (such as triple backticks).""")

# --- Path-trace study (the authors' HAMSTER script and the HAMSTER path model) ---------------

# The authors' action-restricted prompts for the real-world HAMSTER scenes, verbatim from
# chan0park/SelfReVision, src/main_hamster.py (commit 3aaadda): first_prompt, self_criticism_prompt,
# self_revision_prompt and final_question. Only "move", "place", "pick up and place", "pick up and
# put", "put", "hit", "push" and "press" are allowed, one atomic action per step.
INITIAL_PLAN_HAMSTER = PromptTemplate("initial_plan", "authors-hamster-v1", """\
You are writing instructions for a robot in the image. Make a detailed plan which responds to the users input. You can only use the items you see in the given image and must make your plan specific to this setting. \n\

Follow these rules:
0. Only actions to use for plans: "move", "place", "pick up and place", "pick up and put", "put", "hit", "push", "press"
1. Base your plan strictly on what is visible in the image. Do not make assumptions or use “if” statements where visual evidence is available.
2. Use only one physical action per step. Avoid combining actions like "grasp and place" in a single step.
3. Ground each step in spatial or physical reasoning if relevant (e.g., proximity, reachability, obstructions).
4. Each step should be self-contained and atomic—either a perception, decision, or action.
5. Do not speculate about tools or options not seen in the image.
6. Avoid vague directives like “monitor,” “ensure,” or “check” unless grounded in specific sensor input or environmental cue visible in the image.

You should respond with only the numbered plan which starts with "<plan>" and ends with "</plan>". \n\
No other text should be outputted. Do not use any markdown formatting, code block symbols (such as triple backticks), headings, summaries, or nested bullet points

User Input: {user_input}""")

CRITIQUE_HAMSTER = PromptTemplate("critique", "authors-hamster-v1", """\
You are reviewing a high-level plan for a robot based on a user request and an image of the environment.

Your goal is to identify critical flaws, gaps, or missed opportunities that would significantly improve the plan’s feasibility, clarity, or alignment with the depicted environment in achieving the user's goal. Focus on major missing steps, unrealistic assumptions, or vague actions that reduce the quality of the plan. Avoid nitpicking or commenting on minor stylistic issues.

Ground your feedback in the visual context and user intent. Prioritize issues that would materially impact the robot’s ability to execute the task successfully.

Focus on criticizing:
- Use of any actions that are not "move", "place", "pick up and place", "pick up and put", "put", "hit", "push", or "press"
- Use of conditional statements where certainty is possible based on the image.
- Multiple actions combined into one step (violates atomicity).
- Missing perception steps or spatial reasoning (e.g., not checking for obstructions or visibility).
- Any vague or speculative instructions not grounded in visual data.

Output a clean, single-level numbered list of feedback enclosed between <critic> and </critic>. Each item should describe one clear issue or suggestion for meaningful improvement.

Do not suggest rewordings or edits—focus only on diagnosing problems.

User Input: {user_input}
Current Plan: {current_plan}""")

REVISE_HAMSTER = PromptTemplate("revise", "authors-hamster-v1", """\
You are revising a high-level robot plan based on critical feedback, the user’s request, and an image of the environment.

Use the feedback to address key flaws with substantive improvements. Focus on clarity, feasibility, and grounding the plan in the actual visual context. Prioritize corrections that enable the robot to effectively and realistically complete the task.

Make **meaningful changes**, not surface-level edits. Omit redundant or overly detailed instructions that don't improve execution. Avoid speculative details unless they're clearly justified by the visual context.

Focus on revising the plans by following these rules:
- Only using the following actions for the plans: "move", "place", "pick up and place", "pick up and put", "put", "hit", "push", "press"
- Removing unnecessary conditional logic by inferring from the image.
- Making each step atomic (only one action or decision per step).
- Adding missing perceptual/spatial reasoning where needed (e.g., line of sight, object accessibility).
- Avoiding vague goals like “monitor” or “ensure” unless clearly tied to observable image context.
- Achieve the goal of the user input.

Output a clean, single-level numbered list of steps enclosed between <plan> and </plan>. Do not include titles, nested lists, extra commentary, or any formatting besides the numbering.

User Input: {user_input}
Current Plan: {current_plan}
Feedback: {criticism}""")

VERIFY_HAMSTER = PromptTemplate("verify", "authors-hamster-v1", """\
You are comparing two sets of plans for a robot in the image.
You will be given a user input and two high-level plans.
Compare the two plans and respond with "yes" if Plan 2 better fulfills the user request than Plan 1; otherwise, respond with "no".
Good plans generally use only items visible in the image and are specific to the setting shown.
A better plan more effectively uses only items visible in the image and is more specific to the setting shown.
It also demonstrates stronger coverage, more logical order, greater completeness, and better grounding in the image.
Do not use any markdown formatting or code block symbols (such as triple backticks).

User Input: {user_input}
Plan 1: {initial_plan}
Plan 2: {revised_plan}""")

# The path model's question, verbatim from HAMSTER's example client (HAMSTER_beta,
# gradio_server_example.py, send_request; the same text in the amburger66/HAMSTER_beta@4b578ff and
# lee-su-yun/HAMSTER_beta@371c66d copies): the prompt the HAMSTER VLM was served with. The leading
# newline is part of it.
HAMSTER_PATH = PromptTemplate("hamster_path", "hamster-beta-v1", """
In the image, please execute the command described in <quest>{quest}</quest>.
Provide a sequence of points denoting the trajectory of a robot gripper to achieve the goal.
Format your answer as a list of tuples enclosed by <ans> and </ans> tags. For example:
<ans>[(0.25, 0.32), (0.32, 0.17), (0.13, 0.24), <action>Open Gripper</action>, (0.74, 0.21), <action>Close Gripper</action>, ...]</ans>
The tuple denotes point x and y location of the end effector in the image. The action tags indicate gripper actions.
Coordinates should be floats between 0 and 1, representing relative positions.
Remember to provide points between <ans> and </ans> tags and think step by step.""")

# The optional VLM rater of drawn paths (the paper's raters were people, so the wording is the
# project's own). It describes the drawing of selfrevision.sim.traces.draw_path.
TRACE_RATING = PromptTemplate("trace_rating", "project-v1", """\
The picture shows a scene with a robot gripper's planned path drawn on it: the line runs from orange \
(start) to blue (end), a filled green dot marks where the gripper closes on an object and a white ring \
where it opens. The robot was asked to carry out this single step of a plan: "{step}"

Would the gripper, following the drawn path, carry out this step correctly: the right object, the right \
motion and the right place? Answer with only "yes" or "no".""")

# --- The block world's prompts (worded by this project: the paper publishes none of them) --------

# The code-as-policies prompt of the embodied suite's ``executor: code`` (selfrevision.sim.code_policy):
# the five primitives, the coordinate convention, one worked example, the scene's objects.
CODE_POLICY = PromptTemplate("code_policy", "project-v1", """\
You write Python code that makes a robot arm carry out a plan on a table with blocks.

The code may call only these functions:
- get_obj_names() -> list of the object names, such as ["red block", "blue block"]
- get_obj_pos(name) -> (x, y): where the object is on the table, in metres
- denormalize_xy([u, v]) -> (x, y): the table position, in metres, of normalized table coordinates
  (u, v), each between 0 and 1: (0, 0) is the bottom-left corner of the dark mat in the picture,
  (1, 1) its top-right corner, u grows to the right and v grows up the picture
- pick_place(name, (x, y)): picks the object up and puts it down at (x, y), in metres
- say(text): tells the person what the robot is doing

Write plain Python: no import statements, no files, no names that start with an underscore.
Built-in functions such as range, len, min, max, zip, enumerate, round and abs are available.

Example plan:
1. Move the red block to (0.2, 0.5)
2. Move the blue block to (0.8, 0.5)
Example code:
```python
for name, uv in [("red block", [0.2, 0.5]), ("blue block", [0.8, 0.5])]:
    pick_place(name, denormalize_xy(uv))
say("The red and blue blocks are in a row.")
```

Objects on the table: {objects}
Goal: {goal}
Plan:
{plan}

Answer with the code only, in one ```python block.""")

# The path question of the block world's trace study (selfrevision.sim.traces.predict_block_paths), in
# HAMSTER's answer format, for any VLM.
GRIPPER_PATH = PromptTemplate("gripper_path", "project-v1", """\
The picture shows a table seen by a robot's camera. The robot's gripper must carry out
this step: <quest>{step}</quest>

Give the gripper's path in the picture as a list of points between <ans> and </ans>. Each point is
(x, y), where x and y are fractions of the picture's width and height between 0 and 1, measured
from the top-left corner (x to the right, y down). Put <action>Close Gripper</action> where the
gripper closes on an object and <action>Open Gripper</action> where it lets go. For example:
<ans>[(0.52, 0.40), (0.50, 0.62), <action>Close Gripper</action>, (0.47, 0.45), (0.30, 0.58),
<action>Open Gripper</action>]</ans>""")

# The embodied suite's request to the planner (``embodied.request_template``'s default): the goal,
# the blocks and the published plans' step format, which the block executor parses.
BLOCK_REQUEST = PromptTemplate("block_request", "project-v1", (
    "{goal} The blocks on the table are the {items}. Write one step per line as "
    '"Move the <colour> block to (x, y)", with x and y in normalized table coordinates: (0, 0) is the '
    "table's bottom-left corner and (1, 1) its top-right corner. Not every block must be used."
))

# --- The published code's own prompts (chan0park/SelfReVision, commit 3aaadda, src/) --------
#
# Where the authors' scripts worded a prompt differently from the paper's appendix (spacing,
# quoting, the system turn, the block study's prompts, the judge), their text is reproduced here
# verbatim as an "authors" version, so that conf/paper/ runs what the published code ran. The
# "paper-v1" versions above stay the defaults. tests/fixtures/authors_prompts.json holds the same
# texts rendered, for the tests to compare against.

# Source: main_selfrevision.py, main_blocks.py and main_sft.py (every call, the system turn).
SYSTEM_AUTHORS = PromptTemplate('system', 'authors-v1', (
    "You're a helpful assistant and robot whose main role is to plan the steps the robot should take in response to the user's input."
))

# Qwen2.5-VL's chat template's own default system turn: what the train job sends by default, so
# a checkpoint trained on Qwen and evaluated without a system turn sees the same prompt.
SYSTEM_QWEN_DEFAULT = PromptTemplate("system", "qwen-default-v1", "You are a helpful assistant.")

# Source: main_selfrevision.py, first_prompt.
INITIAL_PLAN_AUTHORS = PromptTemplate('initial_plan', 'authors-v1', (
    "You are writing instructions for a robot in the image. Make a detailed plan which responds to the users input. You can only use the items you see in the given image and must make your plan specific to this setting. \n"
    "You should respond with only the numbered plan which starts with \"<plan>\" and ends with \"</plan>\". \n"
    "No other text should be outputted. Do not use any markdown formatting, code block symbols (such as triple backticks), headings, summaries, or nested bullet points\n"
    "\n"
    "User Input: {user_input}"
))

# Source: main_selfrevision.py, self_criticism_prompt.
CRITIQUE_AUTHORS = PromptTemplate('critique', 'authors-v1', (
    "You are reviewing a high-level plan for a robot based on a user request and an image of the environment.\n"
    "\n"
    "Your goal is to identify critical flaws, gaps, or missed opportunities that would significantly improve the plan’s feasibility, clarity, or alignment with the depicted environment. Focus on major missing steps, unrealistic assumptions, or vague actions that reduce the quality of the plan. Avoid nitpicking or commenting on minor stylistic issues.\n"
    "\n"
    "Ground your feedback in the visual context and user intent. Prioritize issues that would materially impact the robot’s ability to execute the task successfully.\n"
    "\n"
    "Output a clean, single-level numbered list of feedback enclosed between <critic> and </critic>. Each item should describe one clear issue or suggestion for meaningful improvement.\n"
    "\n"
    "Do not suggest rewordings or edits—focus only on diagnosing problems.\n"
    "\n"
    "User Input: {user_input}\n"
    "Current Plan: {current_plan}"
))

# Source: main_selfrevision.py, self_revision_prompt.
REVISE_AUTHORS = PromptTemplate('revise', 'authors-v1', (
    "You are revising a high-level robot plan based on critical feedback, the user’s request, and an image of the environment.\n"
    "\n"
    "Use the feedback to identify key flaws and address them with substantive improvements. Focus on clarity, feasibility, and grounding the plan in the actual visual context. Prioritize corrections that enable the robot to effectively and realistically complete the task.\n"
    "\n"
    "Make **meaningful changes**, not surface-level edits. Omit redundant or overly detailed instructions that don't improve execution. Avoid speculative details unless they're clearly justified by the visual context.\n"
    "\n"
    "Output a clean, single-level numbered list of steps enclosed between <plan> and </plan>. Do not include titles, nested lists, extra commentary, or any formatting besides the numbering.\n"
    "\n"
    "User Input: {user_input}\n"
    "Current Plan: {current_plan}\n"
    "Feedback: {criticism}"
))

# Source: main_selfrevision.py, final_question.
VERIFY_AUTHORS = PromptTemplate('verify', 'authors-v1', (
    "You are evaluating two sets of instructions for a robot in the image.\n"
    "You will be given a user input and two high-level plans.\n"
    "Compare the two plans and respond with \"yes\" if Plan 2 better fulfills the user request than Plan 1; otherwise, respond with \"no\".\n"
    "Good plans generally use only items visible in the image and are specific to the setting shown.\n"
    "A better plan more effectively uses only items visible in the image and is more specific to the setting shown.\n"
    "It also demonstrates stronger coverage, more logical order, greater completeness, and better grounding in the image.\n"
    "Do not use any markdown formatting or code block symbols (such as triple backticks).\n"
    "\n"
    "User Input: {user_input}\n"
    "Plan 1: {initial_plan}\n"
    "Plan 2: {revised_plan}"
))

# Source: llm_judge_eval.py, winrate_evaluation_prompt + the user input and plans it appends.
JUDGE_PAIRWISE_AUTHORS = PromptTemplate('judge_pairwise', 'authors-v1', (
    "You will be given a user input and two corresponding plans (Plan A and Plan B) with high-level steps that can be used by a robot to respond to the user input in a specific setting. I will also provide an image of the setting when available.\n"
    "\n"
    "Your task is to evaluate which plan is better based on the following criteria:\n"
    "\n"
    "### Coverage (Does the plan fully address the user input?)\n"
    "- Does the plan thoroughly address all aspects of the user input without omissions?\n"
    "- Does the plan cover the main points of the user input, or does it miss details?\n"
    "\n"
    "### Ordering (Is the plan well-ordered?)\n"
    "- Is the sequence of steps logical and efficient?\n"
    "- Would any reordering of steps improve the plan?\n"
    "\n"
    "### Completeness (Is the plan complete and informative?)\n"
    "- Does the plan provide a complete picture of what needs to be done?\n"
    "- Are the steps specific and detailed enough?\n"
    "- Are there any gaps in the plan?\n"
    "\n"
    "### Image Grounded (Can this plan be carried out in the specific setting shown in the image?)**\n"
    "- Are all objects and actions mentioned clearly present or possible in the given setting in the image? \n"
    "- Is the plan specific and well grounded to the setting seen in the image?\n"
    "\n"
    "### Overall Assessment\n"
    "- Considering all criteria above, which plan is better overall?\n"
    "\n"
    "For each of the five criteria (Coverage, Ordering, Completeness, Image-Grounded, and Overall), please:\n"
    "1. Determine which plan is better (A, B, or Tie)\n"
    "2. Provide a brief explanation (1-2 sentences) for your decision\n"
    "\n"
    "Respond strictly in JSON format with the following structure:\n"
    "{{\n"
    "  \"Coverage\": \"A or B or Tie\",\n"
    "  \"Coverage_Explanation\": \"Brief explanation\",\n"
    "  \"Ordering\": \"A or B or Tie\",\n"
    "  \"Ordering_Explanation\": \"Brief explanation\",\n"
    "  \"Completeness\": \"A or B or Tie\",\n"
    "  \"Completeness_Explanation\": \"Brief explanation\",\n"
    "  \"Image-Grounded\": \"A or B or Tie\", \n"
    "  \"Image-Grounded_Explanation\": \"Brief explanation\",\n"
    "  \"Overall\": \"A or B or Tie\",\n"
    "  \"Overall_Explanation\": \"Brief explanation\"\n"
    "}}\n"
    "\n"
    "Do not use any markdown formatting or code block symbols. Only output a valid JSON object.\n"
    "\n"
    "### **User Input**\n"
    "\"{user_input}\"\n"
    "\n"
    "### **Plan A**\n"
    "{plan_a}\n"
    "\n"
    "### **Plan B**\n"
    "{plan_b}\n"
))

# Source: main_blocks.py: the two worked examples its first, self-criticism and self-revision
# prompts each repeat verbatim (spliced into the three templates below).
_BLOCKS_EXAMPLES = (
    "Goal: Create a Y with the blocks provided\n"
    "Items: red block, yellow block, brown block, purple block, green block\n"
    "Plan: <plan>1. Move the red block to (.4,.1)\n"
    "2. Move the yellow block to (.4,.3)\n"
    "3. Move the green block to (.2,.5)\n"
    "4. Move the brown block to (.6,.5)</plan>\n"
    "\n"
    "Goal: Create a circle with the blocks provided\n"
    "Items: pink block, gray block, black block, red block, green block, brown block, blue block, and yellow block.\n"
    "Plan: <plan>1. Move the red block to (.5,.95)\n"
    "2. Move the yellow block to (.75,.85)\n"
    "3. Move the green block to (.9,.5)\n"
    "4. Move the brown block to (.75,.15)\n"
    "5. Move the gray block to (.5, .05)\n"
    "6. Move the blue block to (.25, .15)\n"
    "7. Move the pink block to (.1, .5)\n"
    "8. Move the black block to (.25, .85)</plan>\n"
)

# Source: main_blocks.py, first_prompt.
INITIAL_PLAN_BLOCKS = PromptTemplate('initial_plan', 'authors-blocks-v1', (
    "\n"
    "You are writing instructions for a robot to rearrange blocks into a meaningful shape or pattern based on a goal.\n"
    "\n"
    "Follow this process:\n"
    "1. First, describe a high-level **layout plan** that assigns blocks to parts of the shape (e.g., \"eyes\", \"corners\", \"mouth\").\n"
    "2. Then, write a detailed **movement plan** using exact coordinates to place each block to achieve the layout. \n"
    "3. Use only listed items.\n"
    "4. Use normalized coordinates in the range [0, 1] × [0, 1] (where (0, 0) is bottom-left and (1, 1) is top-right)\n"
    "5. Not all blocks need to be used. Decide the optimal number of blocks to use to achieve the goal.\n"
    "\n"
    "Valid action format:\n"
    "Move [object] to [coordinates] (e.g., \"Move the green block to [0.5, 0.4]\")\n"
    "\n"
    "Respond only with:\n"
    "<layout>...</layout>\n"
    "<plan>1...\n"
    "2...</plan>\n"
    "\n"
    "Do not include any other text, formatting, or markdown, and the plan has to be a list of numbered steps.\n"
    "\n"
    "Examples:\n"
    + _BLOCKS_EXAMPLES +
    "\n"
    "Goal: {user_input}\n"
    "Items: {items}\n"
))

# Source: main_blocks.py, self_criticism_prompt.
CRITIQUE_BLOCKS = PromptTemplate('critique', 'authors-blocks-v1', (
    "You are reviewing a robot's block placement plan (coordinates) based on the specified goal and the list of available blocks.\n"
    "Your task is to identify **major flaws** that would prevent the robot from achieving the specified layout in the goal correctly. Prioritize issues on coordinates and object types. \n"
    "\n"
    "Follow these criteria:\n"
    "1. Consider the layout implied by the goal (e.g., letter shape, smiley face).\n"
    "2. Check if all necessary components are represented (e.g., two eyes).\n"
    "3. Ensure block placements (coordinates) are placd to form the desired shape.\n"
    "4. Watch for duplicate block references or contradictory actions.\n"
    "5. The plan must only use the listed items and coordinates in the range [0, 1] × [0, 1] (where (0, 0) is bottom-left and (1, 1) is top-right).\n"
    "6. Not all blocks need to be used. Decide the optimal number of blocks to use to achieve the goal.\n"
    "7. Valid action format: Move [object] to [coordinates] (e.g., \"Move the green block to [0.5, 0.4]\")\n"
    "\n"
    "Examples of Good Plans:\n"
    + _BLOCKS_EXAMPLES +
    "\n"
    "Output a clean, single-level numbered list of feedback enclosed between <critic> and </critic>. Each item should describe one clear issue or suggestion for meaningful improvement.\n"
    "\n"
    "Goal: {user_input}\n"
    "Items: {items}\n"
    "Current Plan: {current_plan}"
))

# Source: main_blocks.py, self_revision_prompt.
REVISE_BLOCKS = PromptTemplate('revise', 'authors-blocks-v1', (
    "You are revising a robot's block placement plan based on a visual goal and critical feedback.\n"
    "\n"
    "Revise the plan as follows:\n"
    "1. Correct the errors identified in the feedback.\n"
    "2. Ensure all required blocks are placed in appropriate roles to fulfill the layout of the goal.\n"
    "3. Keep the plan minimal but complete—do not omit essential steps or objects.\n"
    "4. Omit redundant or overly detailed instructions that don't improve execution.\n"
    "5. The plan must only use the listed items and coordinates in the range [0, 1] × [0, 1] (where (0, 0) is bottom-left and (1, 1) is top-right).\n"
    "6. Not all blocks need to be used. Decide the optimal number of blocks to use to achieve the goal.\n"
    "7. Valid action format: Move [object] to [coordinates] (e.g., \"Move the green block to [0.5, 0.4]\")\n"
    "\n"
    "Examples of Good Plans:\n"
    + _BLOCKS_EXAMPLES +
    "\n"
    "Output a clean, single-level numbered list of steps enclosed between <plan> and </plan>.\n"
    "\n"
    "Goal: {user_input}\n"
    "Items: {items}\n"
    "Current Plan: {current_plan}\n"
    "Feedback: {criticism}"
))

# Source: main_blocks.py, final_question.
VERIFY_BLOCKS = PromptTemplate('verify', 'authors-blocks-v1', (
    "You are comparing two robot plans for arranging blocks to fulfill the specified visual goal.\n"
    "\n"
    "Your decision must be based on how well each plan uses the available blocks to form the correct **spatial layout** for the goal.\n"
    "Follow these criteria:\n"
    "1. Consider the layout implied by the goal (e.g., letter shape, smiley face).\n"
    "2. Check if all necessary components are represented (e.g., two eyes).\n"
    "3. Ensure block placements (coordinates) are placd to form the desired shape.\n"
    "4. Avoid duplicate block references or contradictory actions.\n"
    "5. The plan must only use the listed items and coordinates in the range [0, 1] × [0, 1] (where (0, 0) is bottom-left and (1, 1) is top-right).\n"
    "6. Valid action format: Move [object] to [coordinates] (e.g., \"Move the green block to [0.5, 0.4]\")\n"
    "\n"
    "If Plan 2 creates a **more complete or accurate shape** than Plan 1, respond only with: yes\n"
    "Otherwise, respond only with: no\n"
    "\n"
    "Do not include any extra text, explanation, or formatting.\n"
    "\n"
    "Goal: {user_input}\n"
    "Items: {items}\n"
    "Plan 1: {initial_plan}\n"
    "Plan 2: {revised_plan}\n"
    "Plan 2 is better than Plan 1: "
))

# Source: image_filtering.py, PROMPT (sent text first, then the image).
IMAGE_FILTER_AUTHORS = PromptTemplate('image_filter', 'authors-v1', (
    "\n"
    "You are evaluating an image to decide whether it should be filtered out for data generation purposes. \n"
    "An ideal image should provide clear environmental context for robots, as these images will be used to generate a list of tasks that robots can perform based on the given situation.\n"
    "Specifically, images should be filtered out if they meet any of the following criteria:\n"
    "1) too blurry (slight blurriness is acceptable if objects remain identifiable, but excessively blurry images should be excluded.), \n"
    "2) too dark (some darkness is acceptable as long as objects can still be discerned. However, images that are too dark to identify objects should be filtered out.), \n"
    "3) too zoomed-in (images that are overly focused on a single detail (e.g., close-ups of flowers or a single individual) and lack broader environmental context should be excluded.),\n"
    "4) too far-out (images taken from too far away, like mroe than 100 feet away, or those that primarily capture abstract landscapes, making it difficult to infer meaningful tasks specific for the environment, should be filtered out).\n"
    "\n"
    "Please provide feedback for each criterion and the overall decision in JSON format as shown in the example below:\n"
    "`{{\"blurry\":\"blurry/ok\",\"darkness\":\"too dark/quite dark/slightly dark/ok\", \"zoomed-in\": \"too zoomed-in/somewhat zoomed-in/ok\", \"far-out\":\"too far-out/somewhat far-out/ok\", \"decision\":\"keep/filter\"`}}\n"
))

PROMPTS: dict[str, PromptTemplate] = {
    p.id: p
    for p in (
        INITIAL_PLAN,
        CRITIQUE,
        REVISE,
        REVISE_NO_FEEDBACK,
        VERIFY,
        FEWSHOT_PLAN,
        SELECT_BEST,
        JUDGE_PAIRWISE,
        JUDGE_RUBRIC,
        IMAGE_FILTER,
        GOAL_GENERATION,
        GOAL_GENERATION_MANIPULATION,
        INITIAL_PLAN_HAMSTER,
        CRITIQUE_HAMSTER,
        REVISE_HAMSTER,
        VERIFY_HAMSTER,
        HAMSTER_PATH,
        TRACE_RATING,
        CODE_POLICY,
        GRIPPER_PATH,
        BLOCK_REQUEST,
        SYSTEM_AUTHORS,
        SYSTEM_QWEN_DEFAULT,
        INITIAL_PLAN_AUTHORS,
        CRITIQUE_AUTHORS,
        REVISE_AUTHORS,
        VERIFY_AUTHORS,
        JUDGE_PAIRWISE_AUTHORS,
        INITIAL_PLAN_BLOCKS,
        CRITIQUE_BLOCKS,
        REVISE_BLOCKS,
        VERIFY_BLOCKS,
        IMAGE_FILTER_AUTHORS,
    )
}

DEFAULT_VERSION = {
    "initial_plan": "paper-v1",
    "critique": "paper-v1",
    "revise": "paper-v1",
    "revise_no_feedback": "paper-v1",
    "verify": "paper-v1",
    "fewshot_plan": "paper-v1",
    "select_best": "project-v1",
    "judge_pairwise": "project-v1",
    "judge_rubric": "paper-v1",
    "image_filter": "paper-v1",
    "goal_generation": "paper-v1",
    "hamster_path": "hamster-beta-v1",
    "trace_rating": "project-v1",
    "code_policy": "project-v1",
    "gripper_path": "project-v1",
    "block_request": "project-v1",
}


def get_prompt(ref: str) -> PromptTemplate:
    """Look up ``name`` (its default version) or ``name@version``; unknown refs are config errors."""
    ref = ref if "@" in ref else f"{ref}@{DEFAULT_VERSION.get(ref, '')}"
    try:
        return PROMPTS[ref]
    except KeyError:
        raise ConfigError(f"unknown prompt {ref!r}; known prompts: {', '.join(sorted(PROMPTS))}") from None


def system_prompt_text(ref: str | None) -> str | None:
    """The text of a ``system@<version>`` template, or ``None`` for no system turn (``null`` or
    empty: the model's chat template decides; Qwen2.5-VL's adds its own default)."""
    if not ref:
        return None
    template = get_prompt(ref)
    if template.name != "system":
        raise ConfigError(f"{template.id} is a {template.name!r} prompt, not a system prompt (e.g. system@authors-v1)")
    return template.text


def _check_system_prompt(ref: str | None) -> str | None:
    system_prompt_text(ref)
    return ref


# A config key naming a ``system@<version>`` template (or null / "" for none), checked on load.
SystemPrompt = Annotated[str | None, AfterValidator(_check_system_prompt)]
