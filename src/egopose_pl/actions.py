"""The official xR-EgoPose action map: Mixamo clip name -> one of 9 categories.

Clip names may carry a `_mixamo_com...` suffix, which is stripped. Unknown clips get no category
(None): they count once in "All" and in no category (the official evaluator counts them twice;
`metrics.PoseMetrics` offers that as `double_count_unmapped`).
"""

from __future__ import annotations

import re

# Index = category id. The official code spells 0 "Gesticuling".
CATEGORIES: tuple[str, ...] = (
    "Gesticulating", "Reacting", "Greeting", "Talking", "UpperStretching",
    "Gaming", "LowerStretching", "Patting", "Walking",
)
OFFICIAL_CATEGORY_NAMES: tuple[str, ...] = ("Gesticuling",) + CATEGORIES[1:]

CLIP_CATEGORY: dict[str, int] = {
    "anim_Clip1": 8, "Opening_A_Lid": 0, "Dribble": 5, "Boxing": 5, "Standing_Arguing__1_": 3, "Happy": 3,
    "Plotting": 3, "Counting": 4, "Standing_Arguing": 0, "Standing_2H_Cast_Spell_01": 4, "Shooting_Gun": 5,
    "Two_Hand_Spell_Casting": 0, "Shaking_Hands_2": 2, "Hands_Forward_Gesture": 2, "Rifle_Punch": 1,
    "Baseball_Umpire": 5, "Angry_Gesture": 0, "Waving_Gesture": 0, "Taunt_Gesture": 0, "Golf_Putt_Failure": 5,
    "Rejected": 1, "Shake_Fist": 2, "Revealing_Dice": 5, "Golf_Putt_Failure__1_": 5, "No": 3, "Angry_Point": 1,
    "Agreeing": 3, "Sitting_Thumbs_Up": 6, "Standing_Thumbs_Up": 4, "Patting": 7, "Petting": 7,
    "Petting_Animal": 7, "Taking_Punch": 0, "Standing_1H_Magic_Attack_01": 4, "Talking": 3,
    "Standing_Greeting": 2, "Happy_Hand_Gesture": 0, "Dismissing_Gesture": 1, "Strong_Gesture": 1,
    "Pointing_Gesture": 1, "Golf_Putt_Victory": 5, "Pointing": 0, "Thinking": 4, "Loser": 1, "Reaching_Out": 3,
    "Crazy_Gesture": 0, "Golf_Putt_Victory__1_": 5, "Insult": 3, "Arm_Gesture": 0, "Beckoning": 1, "Charge": 5,
    "Weight_Shift_Gesture": 8, "Pain_Gesture": 1, "Fist_Pump": 0, "Terrified": 1, "Surprised": 1,
    "Clapping": 1, "Rallying": 1, "Hand_Raising": 0, "Sitting_Disapproval": 6, "Quick_Formal_Bow": 2,
    "Counting__1_": 0, "Tpose_Take_001": 4, "upper_stretching": 4, "lower_stretching": 6, "walking": 8,
}

# Motion-corpus action names -> the official clip whose category fits; the other corpus actions (run, dash,
# kick, slash, dance, guide, respond, call, ...) fit no official category and get none.
CORPUS_ACTION_CLIP: dict[str, str] = {
    # Bandai-Namco Research Motiondataset-1 contents
    "walk": "walking", "walk-back": "walking", "walk-left": "walking", "walk-right": "walking",
    "bow": "Quick_Formal_Bow", "bye": "Waving_Gesture", "byebye": "Waving_Gesture", "punch": "Boxing",
}

_SUFFIX = re.compile(r"_mixamo_com.*$")


def clip_name(action: str) -> str:
    """Strip the `_mixamo_com...` suffix."""
    return _SUFFIX.sub("", action)


def action_category(action: str | None) -> int | None:
    """Category id of a clip name (suffix allowed) or of a corpus action (CORPUS_ACTION_CLIP), or None when
    neither is known."""
    if not action:
        return None
    name = clip_name(action)
    return CLIP_CATEGORY.get(CORPUS_ACTION_CLIP.get(name, name))


def category_name(category: int | None) -> str | None:
    """The name (CATEGORIES) of an action category id; None for None."""
    return None if category is None else CATEGORIES[category]
