"""The global semantic label catalogue.

Label ids are stable across scenes and releases (a change is announced in the CHANGELOG).
Id 0 is "nothing" (background beyond the far plane); the structural labels are never targets
(and, but for the door frames in ``hiem_sb3``'s default sub-goal space, never sub-goals); every
other label is an object that may be a target and a sub-goal.
"""

from __future__ import annotations

STRUCTURAL_LABELS: tuple[str, ...] = ("nothing", "wall", "floor", "ceiling", "door_frame")

OBJECT_LABELS: tuple[str, ...] = (
    "sofa",
    "television",
    "tv_stand",
    "coffee_table",
    "music_player",
    "side_table",
    "bookshelf",
    "armchair",
    "floor_lamp",
    "plant",
    "dining_table",
    "chair",
    "refrigerator",
    "stove",
    "sink",
    "kitchen_counter",
    "microwave",
    "cabinet",
    "bed",
    "nightstand",
    "wardrobe",
    "dresser",
    "toilet",
    "bathtub",
    "washbasin",
    "towel_rack",
    "desk",
    "office_chair",
    "laptop",
    "monitor",
    "printer",
    "filing_cabinet",
    "trash_can",
    "vase",
    "piano",
    "fireplace",
)

#: Every label, indexed by its id.
LABELS: tuple[str, ...] = STRUCTURAL_LABELS + OBJECT_LABELS
#: Label name -> id.
LABEL_IDS: dict[str, int] = {name: i for i, name in enumerate(LABELS)}
N_LABELS: int = len(LABELS)
#: Ids of the labels that may be targets and sub-goals (all objects, no structure; HIEM's default
#: sub-goal space adds the door frames: ``hiem_sb3.common.subgoals.default_subgoal_label_ids``).
OBJECT_LABEL_IDS: tuple[int, ...] = tuple(LABEL_IDS[name] for name in OBJECT_LABELS)
SUBGOAL_LABEL_IDS: tuple[int, ...] = OBJECT_LABEL_IDS


def label_id(label: str | int) -> int:
    """Resolve a label name or id to its id.

    :param label: a label name from ``LABELS`` or an integer id
    :return: the label id
    """
    if isinstance(label, bool):
        raise TypeError(f"label must be a name or an int id, got {label!r}")
    if isinstance(label, int) or (hasattr(label, "__index__") and not isinstance(label, str)):
        idx = int(label)  # numpy integers too
        if not 0 <= idx < N_LABELS:
            raise ValueError(f"label id {idx} out of range: valid ids are 0..{N_LABELS - 1}")
        return idx
    if isinstance(label, str):
        if label not in LABEL_IDS:
            raise ValueError(f"unknown label {label!r}; valid labels: {', '.join(OBJECT_LABELS)}")
        return LABEL_IDS[label]
    raise TypeError(f"label must be a name or an int id, got {type(label).__name__}")
