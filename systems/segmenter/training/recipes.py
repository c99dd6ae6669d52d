"""Named training recipes: what ``lapclip train finetune --data D`` does without flags, and the paper's.

A recipe fills the TrainConfig fields (and the ``--init`` checkpoint) that the command line leaves unset;
any flag given explicitly wins over the recipe. The checkpoint records the recipe's name
(``TrainConfig.recipe``) beside every field it set, so a run says how it was made.

- ``recommended`` (the default): fine-tune the shipped wide-phantom pre-training (``ptnet_wide.pt``) with
  probability merging, no augmentation, 120 epochs at lr 5e-4: the recipe the README's Workflow 2 measures
  (rodlet test set 97.9 % success; a phantom recipe from outside the repository: 100 %), chosen on
  validation family splits (docs/experiments/perception.md).
- ``paper``: the seed paper's fine-tuning: its synthetic pre-training (``ptnet_synthetic.pt``), logit
  merging, its weaker fine-tuning augmentations (no RandomPatches, 45 deg, 0.2, 0.2, ~1.8 mm jitter),
  50 epochs at lr 2.5e-4.

Pre-training has one recipe (the paper's: 30 epochs, lr 5e-4, its full augmentation set) under both names.
"""

from __future__ import annotations

import dataclasses

from lapclip.systems.segmenter.config import AugmentConfig, TrainConfig, finetune_augment, pretrain_augment

RECIPES = ("recommended", "paper")
DEFAULT_RECIPE = "recommended"


def no_augment() -> AugmentConfig:
    """No augmentation at all (the recommended fine-tuning)."""
    return AugmentConfig(max_patches=0, max_patch_points=0, rotate_deg=0.0, shear=0.0, stretch=0.0, jitter_m=0.0)


def recipe_defaults(recipe: str, stage: str) -> dict:
    """The TrainConfig fields (plus ``init``: a shipped checkpoint name, or None) that ``recipe`` sets for
    ``stage``. Raises ValueError for an unknown recipe or stage."""
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r} (one of {', '.join(RECIPES)})")
    if stage == "pretrain":
        return {"epochs": 30, "lr": 5e-4, "merge_mode": "logit", "augment": pretrain_augment(), "init": None}
    if stage != "finetune":
        raise ValueError(f"stage must be 'pretrain' or 'finetune', got {stage!r}")
    if recipe == "paper":
        return {"epochs": 50, "lr": 2.5e-4, "merge_mode": "logit", "augment": finetune_augment(),
                "init": "ptnet_synthetic.pt"}
    return {"epochs": 120, "lr": 5e-4, "merge_mode": "probability", "augment": no_augment(),
            "init": "ptnet_wide.pt"}


def apply_recipe(recipe: str, stage: str, given: dict) -> tuple[TrainConfig, str | None]:
    """A TrainConfig for ``stage`` from ``recipe``'s defaults overridden by ``given`` (the fields the
    user set explicitly; ``init`` among them), and the init checkpoint to start from.

    ``given`` may hold any TrainConfig field plus ``init``; values of None count as not given.
    """
    fields = {k: v for k, v in given.items() if v is not None}
    defaults = recipe_defaults(recipe, stage)
    init = fields.pop("init", defaults.pop("init"))
    defaults.pop("init", None)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"not training settings: {', '.join(unknown)}")
    merged = {**defaults, **fields, "stage": stage, "recipe": recipe}
    return TrainConfig(**merged), init
