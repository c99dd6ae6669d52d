"""Leave-one-family-out (``lapclip lofo``): zero-shot and N-cloud fine-tuning figures on phantom families that
pre-training never saw.

The protocol, in the order it runs (docs/experiments/perception.md "Leave-one-family-out"):

1. **Data.** Per held-out family its test set (``--family F --count 72 --seed 31``: 12 phantoms x 6 views, as
   the rodlet test set) and its fine-tuning set (``--count 60 --seed 21``: 12 phantoms x 5); the validation set
   is drawn from the *training* distribution (the phantom grammar, ``--family grammar --count 36 --seed 51
   --phantoms 36``). Each is taken from ``data_root`` when there, else generated into it (resumable; a folder
   of another dataset is refused).
2. **Choices on validation only.** The zero-shot decoding is chosen among ``decodes`` on the validation set
   (any-identity success, then any-identity target mIoU, then the order given). The fine-tuning recipe is the
   default of ``lapclip train finetune`` (``recommended``) with ``--init`` the checkpoint under test; the
   fine-tuned network is its last epoch. Nothing is chosen on a held-out family.
3. **Fine-tuning.** For each family and each N in ``counts``: the first N clouds of its fine-tuning set
   (copied to ``OUT/ft_data/F_N``), trained into ``OUT/finetune/F_N`` (a finished run is reused).
4. **Test, once, at the end.** Each held-out test set is measured only now: zero-shot with the chosen
   decoding and each fine-tuned network with its recorded decoding. Every measurement is kept as
   ``OUT/test/F/NAME.json``; one already there is reused, never repeated, so a test set is measured once
   per configuration even when the command is run again.

``OUT/lofo.json`` (``LOFO_FORMAT``) holds the settings, the dataset commands, the validation candidates and
the choice, and per family the zero-shot and per-N figures (the evaluate keys of SHORT_KEYS;
``success_rate_any_identity`` counts the operator's one swap) with the goals of docs/experiments/README.md.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from lapclip.diagrams.experiments.evaluate import evaluate_dataset, write_json
from lapclip.diagrams.experiments.generate import generate
from lapclip.diagrams.experiments.views import FAMILIES

LOFO_FORMAT = "lapclip-lofo/1"
DEFAULT_FAMILIES = ("rodlet", "tray", "catenary")
DEFAULT_COUNTS = (10, 20, 40, 60)
# Families that are, or are drawn like, the pre-training distribution: never held out.
TRAINING_FAMILIES = ("grammar",)
SHORT_KEYS = ("n_clouds", "miou", "target_miou", "spline_found_rate", "chamfer_mm", "success_rate",
              "target_miou_any_identity", "success_rate_any_identity")
# The goals (docs/experiments/README.md): zero-shot any-identity success; success and target mIoU after N clouds.
GOALS = {"zero_shot_success_rate_any_identity": 0.90, "success_rate_60": 0.98, "target_miou_60": 0.80,
         "success_rate_20": 0.95}


class LofoError(ValueError):
    """A setting or input the protocol cannot use (one line)."""


@dataclass
class DataSpec:
    """One dataset of the protocol: ``lapclip generate --kind phantom --family F --count C --seed S --phantoms P``."""

    family: str
    count: int
    seed: int
    phantoms: int

    def folder(self, root: Path, role: str) -> Path:
        return Path(root) / f"{self.family}_{role}_s{self.seed}_n{self.count}"

    def command(self, out: Path) -> str:
        return (f"lapclip generate --kind phantom --family {self.family} --count {self.count} --seed {self.seed} "
                f"--phantoms {self.phantoms} --out {out}")


@dataclass
class LofoSettings:
    checkpoint: Path
    out: Path
    families: tuple[str, ...] = DEFAULT_FAMILIES
    counts: tuple[int, ...] = DEFAULT_COUNTS
    data_root: Path | None = None          # default OUT/data
    test: tuple[int, int, int] = (72, 31, 12)        # count, seed, phantoms
    finetune: tuple[int, int, int] = (60, 21, 12)
    validation: tuple[int, int, int] = (36, 51, 36)
    validation_family: str = "grammar"
    decodes: tuple[str, ...] = ("region", "middle")
    tta: int = 8                           # zero-shot test-time views
    finetuned_tta: int = 0                 # 0: what the fine-tuned checkpoint records
    epochs: int | None = None              # None: the recipe's
    points: int = 7000
    max_steps: int = 0
    threads: int = 2
    workers: int = 1
    seed: int = 0
    device: str = "auto"
    progress: bool = False
    extra: dict = field(default_factory=dict)

    def check(self) -> None:
        if not Path(self.checkpoint).is_file():
            raise LofoError(f"--init {self.checkpoint}: no such checkpoint")
        if not self.families:
            raise LofoError("--families: at least one held-out family")
        for f in self.families:
            if f not in FAMILIES:
                raise LofoError(f"--families: unknown family {f!r} (one of {', '.join(FAMILIES)})")
            if f in TRAINING_FAMILIES or f == self.validation_family:
                raise LofoError(f"--families: {f} is the training distribution, it cannot be held out")
        if len(set(self.families)) != len(self.families):
            raise LofoError("--families: a family is named twice")
        if not self.counts or min(self.counts) < 1 or max(self.counts) > self.finetune[0]:
            raise LofoError(f"--counts must lie in 1..{self.finetune[0]} (the fine-tuning set's size)")
        sets = (("--test", self.test), ("--finetune", self.finetune), ("--validation", self.validation))
        for name, (c, s, p) in sets:
            if c < 1 or s < 0 or p < 1:
                raise LofoError(f"{name}: count and phantoms must be >= 1 and the seed >= 0")
        if self.test[1] in (self.finetune[1], self.validation[1]):
            raise LofoError("the test seed must differ from the fine-tuning and validation seeds")
        if not self.decodes:
            raise LofoError("--decodes: at least one decoding")
        for name, v in (("--tta", self.tta), ("--points", self.points), ("--threads", self.threads)):
            if v < 1:
                raise LofoError(f"{name} must be >= 1, got {v}")


def _log(msg: str) -> None:
    print(f"lofo: {msg}", file=sys.stderr, flush=True)


def _short(res: dict) -> dict:
    return {k: res.get(k) for k in SHORT_KEYS}


def _ensure(spec: DataSpec, folder: Path, st: LofoSettings) -> Path:
    generate("phantom", spec.count, spec.seed, folder, workers=st.workers, progress=st.progress, family=spec.family,
             phantoms=spec.phantoms)
    return folder


def _segmenter(weights: Path, decode: str, tta: int, threads: int):
    from lapclip.systems.segmenter.config import SegmenterConfig
    from lapclip.systems.segmenter.segmenter import Segmenter

    return Segmenter(SegmenterConfig(decode=decode, tta=tta, threads=threads), weights=str(weights))


def choose_zero_shot(st: LofoSettings, val_dir: Path, out: Path) -> dict:
    """Evaluate each candidate decoding on the validation set; the best by any-identity success, then
    any-identity target mIoU (ties: the first given). Kept in ``out`` (reused when there)."""
    if out.is_file():
        return json.loads(out.read_text())
    cands = []
    for decode in st.decodes:
        res = evaluate_dataset(val_dir, segmenter=_segmenter(st.checkpoint, decode, st.tta, st.threads))
        cands.append({"decode": decode, "tta": st.tta, **_short(res)})
        _log(f"validation {decode}: any-identity success {res['success_rate_any_identity']}")

    def key(c):
        return (c["success_rate_any_identity"] or 0.0, c["target_miou_any_identity"] or 0.0)
    best = max(cands, key=key)   # max keeps the first of equals
    result = {"data": str(val_dir), "candidates": cands, "chosen": {"decode": best["decode"], "tta": best["tta"]},
              "rule": "highest success_rate_any_identity, then target_miou_any_identity, on validation only"}
    write_json(out, result)
    return result


def finetune_one(st: LofoSettings, ft_dir: Path, n: int, run_dir: Path, data_dir: Path) -> Path:
    """Fine-tune the checkpoint on the first ``n`` clouds of ``ft_dir`` with the default recipe; returns
    the run's model.pt (a finished run is reused)."""
    from lapclip.systems.pointcloud.samples import sample_paths
    from lapclip.systems.segmenter.training.recipes import DEFAULT_RECIPE, apply_recipe
    from lapclip.systems.segmenter.training.trainer import train

    paths = sample_paths(ft_dir)[:n]
    if len(paths) < n:
        raise LofoError(f"{ft_dir}: {len(paths)} clouds, {n} needed")
    data_dir.mkdir(parents=True, exist_ok=True)
    for p in paths:
        if not (data_dir / p.name).exists():
            shutil.copyfile(p, data_dir / p.name)
    given = dict(init=str(st.checkpoint), epochs=st.epochs, points=st.points, threads=st.threads, seed=st.seed,
                 max_steps_per_epoch=st.max_steps)
    cfg, init = apply_recipe(DEFAULT_RECIPE, "finetune", given)
    train(cfg, data_dir, run_dir, init=init, resume=True, progress=st.progress, device=st.device)
    return run_dir / "model.pt"


def _measure_once(path: Path, data: Path, weights: Path, decode: str, tta: int, threads: int) -> dict:
    """A test measurement, kept at ``path``; one already there is returned, never measured again."""
    if path.is_file():
        return json.loads(path.read_text())
    res = evaluate_dataset(data, segmenter=_segmenter(weights, decode, tta, threads))
    rec = {"data": str(data), "weights": str(weights), "decode": decode or "(checkpoint's)",
           "tta": tta or "(checkpoint's)", "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           **_short(res)}
    write_json(path, rec)
    return rec


def _goals(zero: dict, tuned: dict) -> dict:
    def ge(v, goal):
        return None if v is None else bool(v >= goal)
    out = {"zero_shot_success_rate_any_identity": ge(zero.get("success_rate_any_identity"),
                                                     GOALS["zero_shot_success_rate_any_identity"])}
    if "60" in tuned:
        out["success_rate_60"] = ge(tuned["60"].get("success_rate"), GOALS["success_rate_60"])
        out["target_miou_60"] = ge(tuned["60"].get("target_miou"), GOALS["target_miou_60"])
    if "20" in tuned:
        out["success_rate_20"] = ge(tuned["20"].get("success_rate"), GOALS["success_rate_20"])
    return out


def run_lofo(st: LofoSettings) -> dict:
    """Run the protocol (module docstring); returns the lofo.json dict (also written to OUT/lofo.json)."""
    st.check()
    out = Path(st.out)
    root = Path(st.data_root) if st.data_root is not None else out / "data"
    val = DataSpec(st.validation_family, *st.validation)
    specs = {f: {"test": DataSpec(f, *st.test), "finetune": DataSpec(f, *st.finetune)} for f in st.families}
    t0 = time.perf_counter()
    # 1. data
    val_dir = _ensure(val, val.folder(root, "validation"), st)
    dirs = {}
    for f, roles in specs.items():
        dirs[f] = {role: _ensure(spec, spec.folder(root, role), st) for role, spec in roles.items()}
        _log(f"{f}: data ready")
    # 2. choices on validation
    choice = choose_zero_shot(st, val_dir, out / "validation.json")
    decode, tta = choice["chosen"]["decode"], choice["chosen"]["tta"]
    # 3. fine-tuning (no test set read)
    models = {}
    for f in st.families:
        for n in st.counts:
            _log(f"{f}: fine-tuning on {n} clouds")
            models[(f, n)] = finetune_one(st, dirs[f]["finetune"], n, out / "finetune" / f"{f}_{n}",
                                          out / "ft_data" / f"{f}_{n}")
    # 4. the test sets, once, at the end
    held = {}
    for f in st.families:
        test_dir = dirs[f]["test"]
        zero = _measure_once(out / "test" / f / "zero_shot.json", test_dir, Path(st.checkpoint), decode, tta,
                             st.threads)
        tuned = {str(n): _measure_once(out / "test" / f / f"finetuned_{n}.json", test_dir, models[(f, n)], "",
                                       st.finetuned_tta, st.threads) for n in st.counts}
        held[f] = {"test": {"data": str(test_dir), "command": specs[f]["test"].command(test_dir)},
                   "finetune_data": {"data": str(dirs[f]["finetune"]),
                                     "command": specs[f]["finetune"].command(dirs[f]["finetune"])},
                   "zero_shot": zero, "finetuned": tuned, "goals_met": _goals(zero, tuned)}
        _log(f"{f}: zero-shot any-identity {zero['success_rate_any_identity']}, "
             + ", ".join(f"N={n} {tuned[str(n)]['success_rate']}" for n in st.counts))
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(st).items() if k not in ("extra",)}
    result = {"format": LOFO_FORMAT, "checkpoint": str(st.checkpoint), "settings": settings,
              "validation": {**choice, "command": val.command(val_dir)},
              "protocol": "choices on validation phantoms of the training distribution only; each held-out "
                          "test set measured once, at the end (OUT/test/F/*.json are reused, never repeated)",
              "goals": GOALS, "held_out": held, "wall_s": round(time.perf_counter() - t0, 1)}
    write_json(out / "lofo.json", result)
    return result
