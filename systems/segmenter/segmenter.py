"""The segmenter: network inference on one cloud, and its Drake LeafSystem.

- ``Segmenter``: loads a checkpoint once; ``segment(points_C) -> Segmentation`` with the merged 3-way
  scores (eval mode, torch.inference_mode, deterministic for a thread count), on as many torch threads as CPUs
  are free, up to ``SegmenterConfig.threads`` (threads.py; 1 and 2 threads give logits within 1e-5).
  Bad input (wrong shape/dtype, NaN/inf, fewer points than the network needs) gives a Segmentation whose
  reason starts with "not segmented: "; nothing raises inside torch.
- ``OracleSegmenter``: returns the cloud's ground-truth labels (3-label view); for tests and ablations.
- ``SegmenterSystem``: input ``cloud`` (types.Cloud), outputs ``segmentation`` (types.Segmentation) and
  ``status`` (str). A periodic unrestricted update (SegmenterConfig.check_period_s) runs inference when a
  new capture_id arrives and stores the result in abstract state; outputs only read state.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.segmenter.config import DECODINGS, SegmenterConfig
from lapclip.systems.segmenter.threads import set_inference_threads
from lapclip.systems.segmenter.tta import test_time_copies
from lapclip.systems.types import Cloud, Segmentation, to_three_labels

log = logging.getLogger(__name__)



def weights_dir() -> Path:
    """The package's shipped-weights folder (lapclip.models / weights)."""
    import lapclip.models

    return Path(lapclip.models.__file__).resolve().parent / "weights"


def resolve_weights(path: str | Path) -> Path:
    """A relative weights path is taken relative to the package's models/weights folder (if it exists
    there), else relative to the working directory."""
    p = Path(path)
    if p.is_absolute() or p.exists():
        return p
    return weights_dir() / p


def _not_segmented(points, reason: str, capture_id: int = -1, X_WC=None, model_id: str = "") -> Segmentation:
    pts = np.zeros((0, 3), np.float32)
    try:
        arr = np.asarray(points)
        if arr.ndim == 2 and arr.shape[1] == 3 and np.issubdtype(arr.dtype, np.number):
            pts = arr.astype(np.float32)
    except Exception:  # noqa: BLE001 - anything unreadable just keeps an empty cloud
        pass
    n = len(pts)
    kw = {} if X_WC is None else {"X_WC": X_WC}
    return Segmentation(points=pts, labels=np.zeros(n, np.uint8), scores=np.full((n, 3), np.nan, np.float32),
                        model_id=model_id, capture_id=capture_id, reason=f"not segmented: {reason}", **kw)


def check_points(points, min_points: int) -> str:
    """Why a points array cannot be segmented, or "" when it can."""
    if not isinstance(points, np.ndarray):
        return f"points must be a numpy array, got {type(points).__name__}"
    if points.ndim != 2 or points.shape[1] != 3:
        return f"points must have shape (N, 3), got {points.shape}"
    if not np.issubdtype(points.dtype, np.floating):
        return f"points must be float32 or float64, got {points.dtype}"
    if len(points) < min_points:
        return f"{len(points)} points < {min_points} the network needs"
    if not np.all(np.isfinite(points)):
        return f"{int((~np.isfinite(points).all(1)).sum())} points are NaN or inf"
    return ""


class Segmenter:
    """Network inference on one cloud.

    Args:
        config: SegmenterConfig (weights, arch, threads, merge_mode, device).
        weights: overrides config.weights.
    Raises:
        CheckpointError (a ValueError, one line) when the weights are missing or do not match config.arch.
    """

    needs_labels = False

    def __init__(self, config: SegmenterConfig | None = None, *, weights: str | Path | None = None):
        import torch

        from lapclip.systems.allocator import keep_freed_memory
        from lapclip.systems.segmenter.checkpoint import CheckpointError, load_checkpoint

        keep_freed_memory()
        self.config = config or SegmenterConfig()
        path = resolve_weights(weights if weights is not None else self.config.weights)
        if self.config.device not in ("cpu", "cuda"):
            raise ValueError(f"segmenter device must be 'cpu' or 'cuda', got {self.config.device!r}")
        if self.config.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("segmenter device 'cuda' asked for, but torch sees no CUDA device")
        self.model, ckpt = load_checkpoint(path, arch=self.config.arch or None, device=self.config.device)
        if hasattr(self.model, "use_native"):
            self.model.use_native = bool(self.config.native_kernels)
        self.num_classes = ckpt["num_classes"]
        mode = self.config.merge_mode or ckpt.get("merge_mode", "logit")
        if self.num_classes == 3:
            mode = "none"
        self.merge_mode = mode
        if self.config.decode not in ("",) + DECODINGS:
            raise ValueError(f"segmenter decode must be one of {', '.join(DECODINGS)} or '' (the checkpoint's), "
                             f"got {self.config.decode!r}")
        decode = self.config.decode or ckpt.get("decode") or "region"
        if decode not in DECODINGS:
            raise CheckpointError(f"{path}: records an unknown decode {decode!r}")
        self.class_weights = ckpt.get("class_weights")
        if decode in ("debiased", "completed") and \
                (self.class_weights is None or len(self.class_weights) not in (3, 7)):
            raise CheckpointError(f"{path}: decode {decode!r} needs the training's class weights, and this "
                                  f"checkpoint holds none")
        # Region decoding needs the vessel classes of a 7-class network.
        self.decode = decode if self.num_classes == 7 or decode in ("debiased", "completed") else "argmax"
        if self.config.tta < 0 or not self.config.tta_deg >= 0:
            raise ValueError(f"segmenter tta must be >= 0 (0: the checkpoint's) and tta_deg >= 0, got "
                             f"{self.config.tta}, {self.config.tta_deg}")
        self.tta = int(self.config.tta or ckpt.get("tta") or 1)
        if self.tta < 1:
            raise CheckpointError(f"{path}: records test-time views {ckpt.get('tta')!r}, not >= 1")
        self.model_id = f"{ckpt['arch']}:{path.name}" + ("" if self.decode == "argmax" else f"+{self.decode}") + \
            ("" if self.tta == 1 else f"+tta{self.tta}")
        self.min_points = int(getattr(self.model, "min_points", 64))
        self.last_threads = None  # torch threads of the last inference (threads.py)

    def segment(self, points_C, *, capture_id: int = -1, X_WC=None) -> Segmentation:
        """Segment one cloud.

        Args:
            points_C: (N, 3) float32/float64, metres, camera frame C.
        Returns:
            Segmentation (labels in {0, 1, 2}, scores (N, 3) merged probabilities); on bad input a
            Segmentation with reason "not segmented: ..." and NaN scores.
        """
        import torch

        from lapclip.systems.segmenter.decode import completed_labels, debiased_labels, decode_target_regions
        from lapclip.systems.segmenter.merging import decoder_probabilities, merged_scores

        reason = check_points(points_C, self.min_points)
        if reason:
            return _not_segmented(points_C, reason, capture_id, X_WC, self.model_id)
        t0 = time.perf_counter()
        self.last_threads = set_inference_threads(self.config.threads, self.config.adapt_threads)
        pts = np.ascontiguousarray(points_C, np.float32)
        try:
            with torch.inference_mode():
                # One view, or the test-time views (their probabilities averaged).
                views = pts[None] if self.tta == 1 else test_time_copies(pts, self.tta, self.config.tta_deg)
                views = torch.from_numpy(views).to(self.config.device)
                if self.tta > 1 and hasattr(self.model, "forward_views"):  # the views batched or one by one (ptnet.py)
                    logits = self.model.forward_views(views, shared=self.config.tta_shared).float()
                else:
                    logits = self.model(views).float()
                scores, labels = merged_scores(logits, self.merge_mode)
                if self.tta > 1:
                    scores = scores.mean(0)
                    if self.merge_mode == "raw_argmax":  # the reference's rule on the averaged 7 probabilities
                        labels = torch.softmax(logits, -1).mean(0).argmax(-1)
                        labels = torch.where(labels >= 3, torch.zeros_like(labels), labels)
                    else:
                        labels = scores.argmax(-1)
                else:
                    scores, labels = scores[0], labels[0]
                scores = scores.cpu().numpy()
                labels = labels.cpu().numpy().astype(np.uint8)
                debias = self.decode in ("debiased", "completed")
                needs7 = self.decode != "argmax" and (not debias or len(self.class_weights) == 7)
                if needs7:
                    probs7 = decoder_probabilities(logits, self.merge_mode).mean(0).cpu().numpy()
                if debias:  # 3 weights divide the merged scores; 7 the 7 probabilities
                    p = scores if len(self.class_weights) == 3 else probs7
                    labels = debiased_labels(p, self.class_weights, self.config.debias_power) \
                        if self.decode == "debiased" else \
                        completed_labels(pts, p, self.class_weights, power=self.config.debias_power,
                                         length_m=self.config.target_length_m, gap_m=self.config.region_gap_m)
            if self.decode in ("region", "middle"):
                labels, notes = decode_target_regions(pts, probs7, length_m=self.config.target_length_m,
                                                  gap_m=self.config.region_gap_m,
                                                  tissue_odds=self.config.region_tissue_odds,
                                                  place=self.decode)
                for note in notes:  # a vessel that kept the argmax labels (the localizer says why no spline)
                    log.debug("capture %d: region decoding: %s", capture_id, note)
        except RuntimeError as e:  # e.g. out of memory: a status, not a crash
            return _not_segmented(points_C, f"inference failed ({str(e).splitlines()[0]})", capture_id, X_WC,
                                  self.model_id)
        kw = {} if X_WC is None else {"X_WC": X_WC}
        return Segmentation(points=pts, labels=labels, scores=scores, model_id=self.model_id,
                            elapsed_s=time.perf_counter() - t0, capture_id=capture_id, reason="", **kw)

    def segment_cloud(self, cloud: Cloud) -> Segmentation:
        if not cloud.ok:
            return _not_segmented(cloud.points, cloud.reason or "empty cloud", cloud.capture_id, cloud.X_WC,
                                  self.model_id)
        return self.segment(cloud.points, capture_id=cloud.capture_id, X_WC=cloud.X_WC)


class OracleSegmenter:
    """Ground-truth 'segmentation': the cloud's own labels mapped to the 3-label view (tests, ablations)."""

    needs_labels = True
    model_id = "oracle:ground_truth"
    min_points = 1

    def __init__(self, config: SegmenterConfig | None = None):
        self.config = config or SegmenterConfig(use_ground_truth=True)

    def segment(self, points_C, *, labels=None, capture_id: int = -1, X_WC=None) -> Segmentation:
        reason = check_points(points_C, self.min_points)
        if not reason and labels is None:
            reason = "the oracle needs ground-truth labels and the cloud has none"
        if not reason and len(labels) != len(points_C):
            reason = f"{len(labels)} labels for {len(points_C)} points"
        if reason:
            return _not_segmented(points_C, reason, capture_id, X_WC, self.model_id)
        t0 = time.perf_counter()
        lab = to_three_labels(np.asarray(labels)).astype(np.uint8)
        scores = np.eye(3, dtype=np.float32)[lab]
        kw = {} if X_WC is None else {"X_WC": X_WC}
        return Segmentation(points=np.asarray(points_C, np.float32), labels=lab, scores=scores,
                            model_id=self.model_id, elapsed_s=time.perf_counter() - t0,
                            capture_id=capture_id, reason="", **kw)

    def segment_cloud(self, cloud: Cloud) -> Segmentation:
        if not cloud.ok:
            return _not_segmented(cloud.points, cloud.reason or "empty cloud", cloud.capture_id, cloud.X_WC,
                                  self.model_id)
        return self.segment(cloud.points, labels=cloud.labels, capture_id=cloud.capture_id, X_WC=cloud.X_WC)


def make_segmenter(config: SegmenterConfig | None = None):
    """Segmenter or OracleSegmenter as config.use_ground_truth says."""
    config = config or SegmenterConfig()
    return OracleSegmenter(config) if config.use_ground_truth else Segmenter(config)


class SegmenterSystem(LeafSystem):
    """Segments each new capture of the preprocessed cloud.

    .. pydrake_system::

        name: SegmenterSystem
        input_ports:
        - cloud
        output_ports:
        - segmentation
        - status

    Args:
        config: SegmenterConfig (use_ground_truth picks the OracleSegmenter).
        segmenter: an already built Segmenter/OracleSegmenter (overrides config's weights).

    Inference runs in a periodic unrestricted update (every config.check_period_s) that fires the
    work only when the input's capture_id differs from the last one segmented; tests can force it
    with ``system.ExecuteForcedEvents(context)``. Outputs read state.
    """

    def __init__(self, config: SegmenterConfig | None = None, *, segmenter=None):
        super().__init__()
        self._config = config or SegmenterConfig()
        self._segmenter = segmenter or make_segmenter(self._config)
        self._cloud_port = self.DeclareAbstractInputPort("cloud", AbstractValue.Make(Cloud()))
        self._seg_index = self.DeclareAbstractState(AbstractValue.Make(Segmentation()))
        self._status_index = self.DeclareAbstractState(AbstractValue.Make("waiting for a cloud"))
        self.DeclareStateOutputPort("segmentation", self._seg_index)
        self.DeclareStateOutputPort("status", self._status_index)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._config.check_period_s, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    @property
    def segmenter(self):
        return self._segmenter

    def _update(self, context, state):
        if not self._cloud_port.HasValue(context):
            state.get_mutable_abstract_state(self._status_index).set_value("cloud input not connected")
            return
        cloud = self._cloud_port.Eval(context)
        last = context.get_abstract_state(self._seg_index).get_value()
        if cloud.capture_id < 0 or cloud.capture_id == last.capture_id:
            return EventStatus.DidNothing()     # (Drake then leaves the state, and what depends on it, alone)
        seg = self._segmenter.segment_cloud(cloud)
        if seg.ok:
            n1 = int((seg.labels == 1).sum())
            n2 = int((seg.labels == 2).sum())
            threads = getattr(self._segmenter, "last_threads", None)
            status = (f"capture {cloud.capture_id}: {len(seg.labels)} points, duct {n1}, artery {n2}, "
                      f"{seg.elapsed_s * 1e3:.0f} ms" + (f" on {threads} threads" if threads else "") +
                      f" ({seg.model_id})")
        else:
            status = f"capture {cloud.capture_id}: {seg.reason}"
        state.get_mutable_abstract_state(self._seg_index).set_value(seg)
        state.get_mutable_abstract_state(self._status_index).set_value(status)
