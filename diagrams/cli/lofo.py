"""``lapclip lofo``: leave-one-family-out figures of a pre-trained checkpoint (diagrams/experiments/lofo.py).

Example (the protocol of docs/experiments/perception.md "Leave-one-family-out")::

    lapclip lofo --init runs/grammar_pre/model.pt --out runs/lofo --families rodlet,tray,catenary
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lapclip.diagrams.cli.errors import UserError, user_errors


def _ints(text: str, flag: str, n: int | None = None) -> tuple[int, ...]:
    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UserError(f"{flag}: comma-separated integers expected, got {text!r}") from None
    if n is not None and len(vals) != n:
        raise UserError(f"{flag}: {n} integers expected (COUNT,SEED,PHANTOMS), got {text!r}")
    return vals


def add_lofo_arguments(parser: argparse.ArgumentParser) -> None:
    from lapclip.diagrams.experiments.lofo import DEFAULT_COUNTS, DEFAULT_FAMILIES

    parser.add_argument("--init", required=True,
                        help="the pre-trained checkpoint under test (a path or a shipped weights name)")
    parser.add_argument("--out", type=Path, required=True,
                        help="output folder (resumable: finished fine-tunings and test measurements are reused)")
    parser.add_argument("--families", default=",".join(DEFAULT_FAMILIES),
                        help=f"held-out phantom families, comma-separated (default {','.join(DEFAULT_FAMILIES)})")
    parser.add_argument("--counts", default=",".join(map(str, DEFAULT_COUNTS)),
                        help="fine-tuning set sizes N (default 10,20,40,60)")
    parser.add_argument("--data-root", type=Path, default=None,
                        help="where the datasets are taken from or generated to (default OUT/data)")
    parser.add_argument("--test", default="72,31,12", help="test set COUNT,SEED,PHANTOMS per family (default 72,31,12)")
    parser.add_argument("--finetune", default="60,21,12",
                        help="fine-tuning set COUNT,SEED,PHANTOMS per family (default 60,21,12)")
    parser.add_argument("--validation", default="36,51,36",
                        help="validation set of the training distribution (the grammar) COUNT,SEED,PHANTOMS "
                             "(default 36,51,36)")
    parser.add_argument("--decodes", default="region,middle",
                        help="zero-shot decodings to choose from on validation (default region,middle)")
    parser.add_argument("--tta", type=int, default=8, help="zero-shot test-time views (default 8)")
    parser.add_argument("--finetuned-tta", type=int, default=0,
                        help="test-time views of the fine-tuned networks (default 0: what each records)")
    parser.add_argument("--epochs", type=int, default=None, help="fine-tuning epochs (default: the recipe's, 120)")
    parser.add_argument("--points", type=int, default=7000, help="points per cloud in fine-tuning (default 7000)")
    parser.add_argument("--max-steps", type=int, default=0, help="steps per fine-tuning epoch (smoke runs)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--workers", type=int, default=1, help="generation processes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="fine-tuning seed (default 0)")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--json", type=Path, default=None, help="also write lofo.json here")


@user_errors("lofo", ValueError, OSError)  # LofoError, TrainError, SampleError are ValueErrors
def run_lofo(args: argparse.Namespace) -> int:
    from lapclip.diagrams.cli.outputs import refuse_unwritable_file
    from lapclip.diagrams.experiments.evaluate import write_json
    from lapclip.diagrams.experiments.lofo import LofoSettings
    from lapclip.diagrams.experiments.lofo import run_lofo as run
    from lapclip.systems.segmenter.segmenter import resolve_weights

    init = resolve_weights(args.init)
    if not Path(init).is_file():
        raise UserError(f"--init {args.init}: no such checkpoint (neither a path nor a shipped weights file)")
    if args.epochs is not None and args.epochs < 1:
        raise UserError(f"--epochs must be >= 1, got {args.epochs}")
    if args.json is not None:
        refuse_unwritable_file(args.json, "--json")
    st = LofoSettings(checkpoint=Path(init), out=args.out,
                      families=tuple(f.strip() for f in args.families.split(",") if f.strip()),
                      counts=_ints(args.counts, "--counts"), data_root=args.data_root,
                      test=_ints(args.test, "--test", 3), finetune=_ints(args.finetune, "--finetune", 3),
                      validation=_ints(args.validation, "--validation", 3),
                      decodes=tuple(d.strip() for d in args.decodes.split(",") if d.strip()), tta=args.tta,
                      finetuned_tta=args.finetuned_tta, epochs=args.epochs, points=args.points,
                      max_steps=args.max_steps, threads=args.threads, workers=args.workers, seed=args.seed,
                      device=args.device)
    from lapclip.systems.segmenter.config import DECODINGS
    bad = [d for d in st.decodes if d not in DECODINGS]
    if bad:
        raise UserError(f"--decodes: unknown decoding {bad[0]!r} (one of {', '.join(DECODINGS)})")
    result = run(st)
    if args.json is not None:
        write_json(args.json, result)
    short = {f: {"zero_shot_any_identity": r["zero_shot"]["success_rate_any_identity"],
                 "finetuned_success": {n: v["success_rate"] for n, v in r["finetuned"].items()}}
             for f, r in result["held_out"].items()}
    print(json.dumps(short))
    print(f"-> {Path(args.out) / 'lofo.json'}")
    return 0
