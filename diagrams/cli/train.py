"""``lapclip train pretrain|finetune``: CLI glue for lapclip.systems.segmenter.training.trainer.

Examples::

    lapclip train pretrain --data data/synthetic --out runs/pre --epochs 30 --batch 8
    lapclip train finetune --data data/phantom_ft --out runs/ft        # the recommended recipe
    lapclip train finetune --data data/phantom_ft --recipe paper --init runs/pre/model.pt --out runs/ft
    torchrun --nproc-per-node 4 -m lapclip.diagrams.cli train pretrain --data DIR --out runs/pre   # data parallel
"""

from __future__ import annotations

import argparse
import logging

from lapclip.diagrams.cli.errors import UserError, user_errors


def add_train_arguments(parser: argparse.ArgumentParser) -> None:
    from lapclip.systems.segmenter.config import DECODINGS

    parser.add_argument("stage", choices=["pretrain", "finetune"], help="pretrain (7 classes) or finetune (3 labels)")
    parser.add_argument("--data", required=True, help="folder of sample_*.npz files (several: DIR1+DIR2)")
    parser.add_argument("--recipe", default="recommended", choices=["recommended", "paper"],
                        help="defaults for every setting not given (training/recipes.py): recommended (fine-tune "
                             "ptnet_wide.pt, probability merging, no augmentation, 120 epochs, lr 5e-4) or the "
                             "paper's (ptnet_synthetic.pt, logit merging, its augmentations, 50 epochs, lr 2.5e-4)")
    parser.add_argument("--init", default=None,
                        help="checkpoint to start from (default: the recipe's; a shipped name or a path)")
    parser.add_argument("--arch", default="ptnet", choices=["ptnet", "reference"], help="network (default ptnet)")
    parser.add_argument("--epochs", type=int, default=None, help="epochs (default: the recipe's)")
    parser.add_argument("--batch", type=int, default=8, help="clouds per batch and process (default 8)")
    parser.add_argument("--points", type=int, default=7000,
                        help="points per cloud after resampling (default 7000: whole phantom clouds)")
    parser.add_argument("--out", default="runs/train", help="output folder (checkpoints, logs, loss.png)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument("--seed", type=int, default=0, help="seed of split, shuffling, augmentation, init")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (default: the recipe's)")
    parser.add_argument("--hold-out", type=float, default=0.1, help="validation fraction (default 0.1)")
    parser.add_argument("--merge", default=None, choices=["logit", "probability"],
                        help="fine-tuning merge of the 7 logits (default: the recipe's)")
    parser.add_argument("--weight-power", type=float, default=1.0,
                        help="class weights ~ frequency**-POWER (1: the paper's inverse frequency)")
    parser.add_argument("--augment", default="", choices=["", "pretrain", "finetune", "none"],
                        help="augmentation set (default: the recipe's)")
    parser.add_argument("--up-stages", type=int, default=3,
                        help="fine-tuning: train the head and this many up stages (-1: everything)")
    parser.add_argument("--keep-classes", type=float, default=0.0,
                        help="fine-tuning: weight of a term holding the merged classes' split to --init "
                             "(default 0: the paper's loss alone, chosen on a validation set)")
    parser.add_argument("--decode", default="", choices=("",) + DECODINGS,
                        help="how the Segmenter decodes the trained network by default, recorded in the "
                             "checkpoint (default: region after pretrain, completed after finetune)")
    parser.add_argument("--tta", type=int, default=0,
                        help="test-time views the Segmenter averages by default, recorded in the checkpoint "
                             "(default 0: 1 after pretrain, 8 after finetune)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    parser.add_argument("--workers", type=int, default=0, help="data-loader processes (default 0)")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--max-steps", type=int, default=0, help="stop each epoch after this many steps (smoke runs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace):
    """(TrainConfig, init checkpoint) from the command line: the recipe's defaults, then every flag given."""
    from lapclip.systems.segmenter.config import finetune_augment, pretrain_augment
    from lapclip.systems.segmenter.training.recipes import apply_recipe, no_augment

    augment = {"": None, "pretrain": pretrain_augment(), "finetune": finetune_augment(), "none": no_augment()}[
        getattr(args, "augment", "") or ""]
    given = dict(init=args.init, augment=augment, arch=args.arch, epochs=args.epochs, batch=args.batch,
                 points=args.points, lr=args.lr, hold_out=args.hold_out, seed=args.seed, merge_mode=args.merge,
                 finetune_up_stages=args.up_stages, keep_classes=getattr(args, "keep_classes", 0.0),
                 class_weight_power=args.weight_power, decode=getattr(args, "decode", ""),
                 tta=getattr(args, "tta", 0), workers=args.workers, threads=args.threads,
                 max_steps_per_epoch=args.max_steps)
    try:
        cfg, init = apply_recipe(getattr(args, "recipe", "recommended"), args.stage, given)
    except ValueError as e:
        raise UserError(str(e)) from None
    if init:
        from lapclip.systems.segmenter.segmenter import resolve_weights

        path = resolve_weights(init)
        if not path.exists():
            raise UserError(f"--init {init}: no such checkpoint (neither a path nor a shipped weights file)")
        init = str(path)
    return cfg, init


@user_errors("train", ValueError)  # TrainError is a ValueError
def run_train(args: argparse.Namespace) -> int:
    from lapclip.systems.segmenter.training.trainer import train

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for name, v in (("--epochs", args.epochs), ("--batch", args.batch)):
        if v is not None and v < 1:
            raise UserError(f"{name} must be >= 1")
    if not 0 <= args.hold_out < 1:
        raise UserError(f"--hold-out must be a fraction in [0, 1), got {args.hold_out}")
    cfg, init = config_from_args(args)
    if cfg.stage == "finetune":
        print(f"recipe {cfg.recipe}: init {init}, {cfg.merge_mode} merging, {cfg.epochs} epochs, lr {cfg.lr:g}")
    summary = train(cfg, args.data, args.out, init=init, resume=args.resume,
                    progress=not args.no_progress, device=args.device)
    if summary["log"]:
        print(f"done: {args.out}/model.pt  last epoch {summary['log']}")
    return 0
