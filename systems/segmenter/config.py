"""Segmenter and training configs (Drake yaml_load_typed dataclasses; nested as Scenario.segmenter)."""


from dataclasses import dataclass

from lapclip.systems.geometry import TARGET_LENGTH_M

# Ways a network's output becomes labels (SegmenterConfig.decode; decode.py).
DECODINGS = ("region", "middle", "argmax", "debiased", "completed")


@dataclass
class SegmenterConfig:
    """How the diagram's Segmenter runs.

    Nested in the Scenario as ``Scenario.segmenter``.
    """

    # Checkpoint file; a relative path is resolved against the package folder models/weights.
    weights: str = "ptnet_phantom.pt"
    # Expected network architecture ("ptnet" | "reference"); "" accepts whatever the checkpoint holds.
    arch: str = ""
    # torch intra-op threads used for inference (0 leaves torch's setting alone).
    threads: int = 2
    # Use at most as many threads as CPUs are free at each inference (threads.py: a thread that shares its CPU
    # with a busy process stalls the others at every operator); False: always `threads` (bit-for-bit repeatable
    # runs; the logits of 1 and 2 threads differ by < 1e-5).
    adapt_threads: bool = True
    # How 7-class logits become the 3-way result: "logit" | "probability" (merged scores, as fine-tuning
    # trained them), "raw_argmax" (the reference code's behaviour), "" = the checkpoint's training mode.
    merge_mode: str = ""
    # Labels of a 7-class network: "region" decodes one contiguous target region of target_length_m
    # per vessel from the 7-class probabilities (decode.py: the definition of a target region imposed
    # on the network's evidence); "middle" places that window on the middle of the predicted vessel (the
    # definition applied to the vessel's geometry, decode.py); "argmax" keeps the per-point argmax of the
    # merged scores; "debiased" that argmax with the merged probabilities divided by the training's class
    # weights ** debias_power (decode.debiased_labels: a class-weighted loss tilts the posteriors towards
    # the rare target classes); "completed" those debiased regions grown to target_length_m where shorter,
    # within the points a milder debiasing (power 0.25) calls target (decode.completed_labels: 3-label
    # fine-tuned networks, whose regions stop short of an end); "" = what the checkpoint records (its
    # training chose it, train.py DEFAULT_DECODE; "region" for files without).
    decode: str = ""
    debias_power: float = 0.5
    # Test-time augmentation: average the network's probabilities over this many views of the cloud (the
    # cloud and tta - 1 fixed rotations about its centroid, each axis within +-tta_deg; augment.py
    # test_time_copies); 1 = one pass, 0 = what the checkpoint records (1 for files without). Costs tta
    # forward passes (view by view). ptnet_wide.pt records 8: on clouds unlike its training it steadies the
    # vessel regions (models/weights/ptnet_wide.md); the fine-tuned and default networks record none.
    tta: int = 0
    tta_deg: float = 20.0
    # True: the test-time views share the cloud's own neighbourhoods (sub-sampling, kNN graphs, interpolation:
    # computed once, ptnet.py forward_views; rotations keep distances): 2.3x faster through `evaluate`, but
    # less accurate (ptnet_wide.pt, 72 rodlet test clouds: any-identity success 87.5 % against 92.4 %).
    # False: each view finds its own along its rotated axes (what the checkpoints were measured with).
    tta_shared: bool = False
    # Length of a target region along its vessel, m (docs/architecture.md: 30 mm either side of the middle),
    # and the linking distance of a vessel's points into one component, m.
    target_length_m: float = TARGET_LENGTH_M
    region_gap_m: float = 0.015
    # Region points need p_target > region_tissue_odds x p(background + gallbladder + fat).
    region_tissue_odds: float = 3.0
    # "cpu" or "cuda".
    device: str = "cpu"
    # ptnet on the CPU through its fused native kernels where they are built (systems/native: the same
    # function to rounding, the same neighbours; ~1.7x faster on the 2-core machine); False: torch's operators.
    native_kernels: bool = True
    # Period at which the system checks its input for a new capture, seconds.
    check_period_s: float = 0.01
    # Use the cloud's ground-truth labels instead of the network (OracleSegmenter; tests and ablations).
    use_ground_truth: bool = False


@dataclass
class AugmentConfig:
    """Training augmentations (metric units; see augment.py for the semantics and the unit conversion)."""

    # PointWOLF local deformation (ablation only).
    pointwolf: bool = False
    # RandomPatches: number of patches U{0..max_patches} and points per patch U{0..max_patch_points}.
    max_patches: int = 30
    max_patch_points: int = 200
    # Per-axis rotation range, degrees (uniform in [-deg, +deg]).
    rotate_deg: float = 90.0
    # Shear: off-diagonal entries uniform in [-shear, shear].
    shear: float = 0.3
    # Stretch: diagonal entries uniform in [1 - stretch, 1 + stretch].
    stretch: float = 0.3
    # Jitter bound d_max, metres (VariableJitter draws d ~ U[0, d_max] per cloud).
    jitter_m: float = 0.007
    # True: VariableJitter; False: standard jitter with d = d_max.
    variable_jitter: bool = True


def pretrain_augment() -> AugmentConfig:
    """The paper's pre-training set (RandomPatches on, 90 deg, 0.3, 0.3, d_max 0.04 units ~ 7 mm)."""
    return AugmentConfig()


def finetune_augment() -> AugmentConfig:
    """The paper's weaker fine-tuning set (no RandomPatches, 45 deg, 0.2, 0.2, d_max 0.01 units ~ 1.8 mm)."""
    return AugmentConfig(max_patches=0, max_patch_points=0, rotate_deg=45.0, shear=0.2, stretch=0.2,
                         jitter_m=0.0018)


@dataclass
class TrainConfig:
    """One training run (pretrain or finetune)."""

    # "pretrain" (7 classes, weighted CE) or "finetune" (3 labels, merged loss).
    stage: str = "pretrain"
    # Network registry name: "ptnet" | "reference".
    arch: str = "ptnet"
    # Epochs, clouds per batch (per process), points per cloud (each cloud resampled to this many).
    epochs: int = 30
    batch: int = 8
    points: int = 7000
    # Adam learning rate at epoch 0 (lr_e = lr * lr_decay**e); 0 picks 5e-4 (pretrain) / 2.5e-4 (finetune).
    lr: float = 0.0
    lr_decay: float = 0.98
    # Fraction of the clouds held out for validation (chosen by a seeded permutation).
    hold_out: float = 0.1
    # Seed of the split, the shuffling, the augmentations and the initialization.
    seed: int = 0
    # Class weights w ~ freq**-class_weight_power (1 = the paper's inverse frequency; 0 = unweighted).
    class_weight_power: float = 1.0
    # Fine-tuning merge of the 7 logits: "logit" (LogitMerging) | "probability" (ProbabilityMerging).
    merge_mode: str = "logit"
    # Fine-tuning: train only the head and this many finest up-sampling stages (-1 = the whole network).
    finetune_up_stages: int = 3
    # Fine-tuning: weight of the keep-classes term (losses.keep_classes_loss: the split of the merged
    # background into its 5 classes held to the initial model, whose duct/artery identity is aligned per
    # cloud to the labels); 0 = the paper's loss alone. Chosen on the rodlet validation set (36 clouds,
    # seed 51; ptnet_synthetic init, 30 epochs, 3 up stages): 0 -> target mIoU 0.712 / success 70.8 %,
    # 1 -> 0.693 / 68.1 %; with decoder_probabilities region decoding no longer collapses without it.
    keep_classes: float = 0.0
    # Network outputs: 7 (the architecture's classes) or 3 (background, target duct, target artery:
    # the "no additional classes" ablation, pre-trained on the 3-label view of synthetic data).
    num_classes: int = 7
    # DataLoader worker processes (0 = load in the training process).
    workers: int = 0
    # torch intra-op threads per process (0 leaves torch's default).
    threads: int = 1
    # Stop after this many optimizer steps per epoch (0 = the whole epoch); for smoke tests.
    max_steps_per_epoch: int = 0
    # Test-time views the Segmenter averages by default, recorded in the checkpoint (SegmenterConfig.tta;
    # 0 = the stage's default, see train.DEFAULT_TTA).
    tta: int = 0
    # How the Segmenter decodes the trained network's target regions by default, recorded in the
    # checkpoint (one of DECODINGS; "" = the stage's default, see train.DEFAULT_DECODE).
    decode: str = ""
    # Augmentations; empty default picks the stage's paper set.
    augment: AugmentConfig | None = None
    # The named recipe (training/recipes.py) whose defaults filled the fields not set explicitly; "" = none.
    recipe: str = ""
