import re
from pathlib import Path

import pytest

from egopose_pl.actions import CATEGORIES, CLIP_CATEGORY, action_category, clip_name

REFERENCE = Path(__file__).resolve().parents[3] / "shared" / "reference" / "xr-egopose.md"


def test_suffix_stripped_and_mapped():
    assert clip_name("Boxing_mixamo_com_12") == "Boxing"
    assert action_category("Boxing_mixamo_com_12") == CATEGORIES.index("Gaming")
    assert action_category("walking") == CATEGORIES.index("Walking")
    assert action_category("Sitting_Thumbs_Up") == CATEGORIES.index("LowerStretching")


def test_unknown_clip_has_no_category():
    assert action_category("Moonwalk") is None
    assert action_category(None) is None and action_category("") is None


def test_map_equals_the_reference_table():
    if not REFERENCE.exists():
        pytest.skip("../shared/reference absent")
    section = REFERENCE.read_text().split("## 5. Actions")[1].split("## 6.")[0]
    table = section.split("'Gesticuling'):")[1]
    pairs = dict((name, int(cat)) for name, cat in re.findall(r"([A-Za-z0-9_]+) (\d)\b", table))
    assert pairs == CLIP_CATEGORY
    assert set(CLIP_CATEGORY.values()) == set(range(9))
