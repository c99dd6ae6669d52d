"""Transfer: the wide synthetic recipe varies what real phantoms vary in; the rodlet family is its own
recipe; fine-tuning keeps the vessel classes for region decoding; identity-free metrics; operator swap."""

import numpy as np
import pytest
import torch

from lapclip.models.phantom.builder import build_phantom, phantom_wide_config, synthetic_wide_config
from lapclip.models.phantom.rodlet import GENERATOR_VERSION as RODLET_VERSION
from lapclip.models.phantom.rodlet import build_rodlet_phantom
from lapclip.systems.geometry import arc_lengths
from lapclip.systems.segmenter import merging
from lapclip.systems.segmenter.metrics import better_assignment, cloud_miou, swap_identity
from lapclip.systems.segmenter.training import losses

SEEDS = range(24)


@pytest.fixture(scope="module")
def wide():
    cfg = synthetic_wide_config()
    return [build_phantom(s, "synthetic", config=cfg) for s in SEEDS]


def _end_offset(p):
    """Signed lateral offset (y in P) of the artery's far end relative to the duct's."""
    return p.vessels["cystic_artery"].centreline[-1, 1] - p.vessels["cystic_duct"].centreline[-1, 1]


def test_wide_recipe_puts_either_vessel_on_either_side_with_varied_spacing_and_radii(wide):
    sides = {np.sign(_end_offset(p)) for p in wide}
    assert sides == {-1.0, 1.0}                                  # duct left of artery and right of it
    walls, ends = [], []
    for p in wide:
        (cd, rd), (ca, ra) = ((p.vessels[v].centreline, p.vessels[v].radius) for v in ("cystic_duct", "cystic_artery"))
        sd, sa = arc_lengths(cd), arc_lengths(ca)
        walls.append(np.min(np.linalg.norm(cd[sd > 0.012][:, None] - ca[sa > 0.012][None], axis=-1)) - rd - ra)
        ends.append(np.linalg.norm(cd[-1] - ca[-1]))
    assert min(walls) < 0.002 and max(ends) > 0.040             # near-touching ... widely spread
    diam = [2 * v.radius for p in wide for v in p.vessels.values()]
    assert min(diam) < 0.003 and max(diam) > 0.0045 and max(diam) <= 0.006 + 1e-9
    heights = [p.vessels[v].centreline[-1, 2] for p in wide for v in p.vessels]
    assert min(heights) < 0.025 and max(heights) > 0.04         # level to tilted courses
    # The default (procedural phantom) recipe is unchanged by the new knobs: duct always towards +y.
    assert all(_end_offset(build_phantom(s, "phantom")) < 0 for s in range(4))


def test_wide_recipe_adds_support_rods_and_a_junction_tube_in_some_scenes(wide):
    from lapclip.models.phantom.mesh import points_inside
    names = [[m.name for m in p.meshes["other"]] for p in wide]
    with_rods = [p for p, n in zip(wide, names) if any(x.startswith("support_") for x in n)]
    with_junction = [n for n in names if "junction" in n]
    assert 0 < len(with_rods) < len(wide) and 0 < len(with_junction) < len(wide)
    for p in with_rods:   # each rod starts just under a vessel and ends lower, near the table
        for rod in (m for m in p.meshes["other"] if m.name.startswith("support_")):
            z = rod.vertices[:, 2]
            assert z.min() < 0.006 and z.max() > z.min() + 0.004
            centre = rod.vertices.mean(axis=0)
            assert not any(points_inside(centre[None], p.meshes[v][0])[0] for v in ("cystic_duct", "cystic_artery"))
    # the procedural phantom recipe (and our shipped data) draws none of them
    assert not any(m.name.startswith(("support_", "junction")) for s in range(4)
                   for m in build_phantom(s, "phantom").meshes["other"])


def test_wide_phantom_family_varies_the_anatomy_but_keeps_the_bench_tubes_and_the_duct_side():
    """--family wide: the wide recipe's anatomy built as bench phantoms (5 mm tubes, ring, duct towards +y)."""
    ph = [build_phantom(70000 + s, "phantom", config=phantom_wide_config()) for s in range(16)]
    assert all(_end_offset(p) < 0 for p in ph)                 # the duct's far end on +y: one convention
    assert all(abs(v.radius - 0.0025) < 1e-9 for p in ph for v in p.vessels.values())
    ends = [np.linalg.norm(p.vessels["cystic_duct"].centreline[-1] - p.vessels["cystic_artery"].centreline[-1])
            for p in ph]
    assert min(ends) < 0.02 and max(ends) > 0.04                # parallel ... diverging
    names = [m.name for p in ph for m in p.meshes["other"]]
    assert any(n.startswith("support_") for n in names) and "junction" in names
    lengths = [np.ptp(p.meshes["gallbladder"][0].vertices[:, 0]) for p in ph]
    assert max(lengths) - min(lengths) > 0.02                   # gallbladders of different sizes


def test_wide_scene_poses_turn_the_course_in_any_direction_and_views_vary():
    from lapclip.diagrams.experiments.generate import (
        bench_like_camera_pose,
        synthetic_camera_pose,
        synthetic_scene_pose,
    )
    yaws = []
    for i in range(40):
        X = synthetic_scene_pose(np.random.default_rng(i))
        x_axis = X.rotation().matrix()[:, 0]
        yaws.append(np.degrees(np.arctan2(x_axis[1], x_axis[0])))
        assert abs(x_axis[2]) < np.sin(np.radians(15))           # tilted at most ~10 deg per axis
    hist = np.histogram(yaws, bins=4, range=(-180, 180))[0]
    assert (hist > 0).all()                                      # courses in all four quadrants
    c = np.array([0.55, 0.0, 0.03])
    near = [np.linalg.norm(synthetic_camera_pose(np.random.default_rng(i), c).translation() - c) for i in range(20)]
    far = [np.linalg.norm(bench_like_camera_pose(np.random.default_rng(i), c).translation() - c) for i in range(20)]
    assert 0.29 < min(near) and max(near) < 0.42 and 0.88 < min(far) and max(far) < 1.62


def test_rodlet_family_is_its_own_recipe_deterministic_and_arranged_the_other_way():
    a, b = build_rodlet_phantom(3), build_rodlet_phantom(3)
    assert a.generator_version == RODLET_VERSION != build_phantom(3, "phantom").generator_version
    for k in a.meshes:
        for m1, m2 in zip(a.meshes[k], b.meshes[k]):
            np.testing.assert_array_equal(m1.vertices, m2.vertices)
    names = {m.name for m in a.meshes["other"]}
    assert "cbd" in names and sum(n.startswith("rodlet_") for n in names) == 4 and "ring" in names
    for s in range(6):
        p = build_rodlet_phantom(s)
        assert _end_offset(p) > 0                                # artery towards +y (ours: -y)
        for v in p.vessels.values():
            assert v.radius == pytest.approx(0.0025)
            assert 0.080 <= arc_lengths(v.centreline)[-1] <= 0.135
    with pytest.raises(ValueError):
        build_rodlet_phantom(-1)


def test_generate_rodlet_family_and_refuse_mixing(tmp_path):
    from lapclip.diagrams.experiments.generate import generate
    from lapclip.systems.pointcloud.samples import SampleError, load_sample
    m = generate("phantom", 1, 5, tmp_path / "rod", family="rodlet", progress=False)
    assert m["family"] == "rodlet" and m["samples_written"] == 1
    d = load_sample(tmp_path / "rod" / "sample_000000.npz")
    assert {1, 2} <= set(np.unique(d["labels"]))
    with pytest.raises(SampleError, match="family"):
        generate("phantom", 2, 5, tmp_path / "rod", progress=False)      # procedural into a rodlet set
    with pytest.raises(SampleError, match="seed"):
        generate("phantom", 2, 6, tmp_path / "rod", family="rodlet", progress=False)
    with pytest.raises(ValueError, match="--family"):
        generate("synthetic", 1, 5, tmp_path / "x", family="rodlet", progress=False)


# -- fine-tuning keeps the vessel classes ---------------------------------------------------------

def test_teacher_identity_is_aligned_to_the_labels_convention():
    p = torch.full((2, 4, 7), 0.01)
    p[:, :2, 1] = 0.9   # the teacher calls points 0, 1 duct ...
    p[:, 2:, 2] = 0.9   # ... and points 2, 3 artery
    labels = torch.tensor([[1, 1, 2, 2], [2, 2, 1, 1]])  # cloud 1 has the other convention
    out = losses.align_teacher_identity(p, labels)
    torch.testing.assert_close(out[0], p[0])
    torch.testing.assert_close(out[1][:, [0, 2, 1, 3, 4, 6, 5]], p[1])


def test_keep_classes_loss_is_zero_at_the_teacher_and_pulls_a_drifted_split_back():
    torch.manual_seed(0)
    logits = torch.randn(1, 50, 7)
    t = torch.softmax(logits, -1)
    assert float(losses.keep_classes_loss(logits, t)) == pytest.approx(0.0, abs=1e-6)
    drift = logits.clone().requires_grad_(True)
    with torch.no_grad():
        drift[..., 5] -= 5.0                                    # vessel class collapsed into background
    loss = losses.keep_classes_loss(drift, t)
    assert float(loss.detach()) > 0.1
    loss.backward()
    assert float(drift.grad[..., 5].mean()) < 0                 # gradient descent raises class 5 again
    # The target classes are left to the 3-label loss.
    assert float(drift.grad[..., 1].abs().max()) == 0.0


def test_finetune_with_merged_loss_then_region_decoding(tmp_path):
    """Fine-tune a pre-trained toy network with the merged 3-label loss and decode its regions: with the
    keep-classes term the vessel classes survive (decoding finds both targets), and the run records it."""
    from test_segmenter_train import make_dataset, toy_sample

    from lapclip.systems.segmenter.checkpoint import load_checkpoint
    from lapclip.systems.segmenter.config import TrainConfig
    from lapclip.systems.segmenter.decode import decode_target_regions
    from lapclip.systems.segmenter.training.trainer import train

    torch.set_num_threads(1)
    pre_data = make_dataset(tmp_path / "pre", 4, n=300, kind="synthetic")
    ft_data = make_dataset(tmp_path / "ft", 4, n=300, seed0=50)
    from lapclip.systems.segmenter.config import AugmentConfig
    none = AugmentConfig(max_patches=0, rotate_deg=0.0, shear=0.0, stretch=0.0, jitter_m=0.0)
    small = dict(batch=2, points=300, hold_out=0.0, threads=1, class_weight_power=0.5, augment=none)
    train(TrainConfig(stage="pretrain", epochs=25, lr=3e-3, **small), pre_data, tmp_path / "p", progress=False)
    teacher, _ = load_checkpoint(tmp_path / "p" / "model.pt")
    s = toy_sample(77, 300)
    x = torch.from_numpy(s["points"])[None]
    with torch.no_grad():
        t7 = torch.softmax(teacher.eval()(x), -1)
    runs = {}
    for keep in (0.0, 1.0):
        cfg = TrainConfig(stage="finetune", epochs=15, lr=5e-4, keep_classes=keep, **small)
        train(cfg, ft_data, tmp_path / f"f{keep}", init=tmp_path / "p" / "model.pt", progress=False)
        model, ck = load_checkpoint(tmp_path / f"f{keep}" / "model.pt")
        assert ck["train_info"]["config"]["keep_classes"] == keep
        with torch.no_grad():
            logits = model.eval()(x)
        drift = float(losses.keep_classes_loss(logits, t7))     # split of the merged classes vs the teacher
        p7 = merging.decoder_probabilities(logits, ck["merge_mode"])[0].numpy()
        labels, _ = decode_target_regions(s["points"], p7, length_m=0.06, gap_m=0.015, min_points=5)
        runs[keep] = (drift, labels)
    assert runs[1.0][0] < 0.5 * runs[0.0][0]                    # the term keeps the split of the classes
    labels = runs[1.0][1]
    ref = np.where(np.isin(s["labels"], (1, 2)), s["labels"], 0)
    assert {1, 2} <= set(np.unique(labels))
    assert cloud_miou(labels, ref)[1] > 0.5
    # The plain 7-way softmax of the same logit-merged network is what collapsed before.
    assert ck["merge_mode"] == "logit"


def test_decoder_probabilities_follow_the_merge_mode():
    logits = torch.tensor([[3.0, 0.0, -4.0, -2.0, -2.0, -2.0, -2.0]])
    plain = torch.softmax(logits, -1)
    torch.testing.assert_close(merging.decoder_probabilities(logits, "probability"), plain)
    p = merging.decoder_probabilities(logits, "logit")
    assert float(p.sum()) == pytest.approx(1.0)
    assert int(p.argmax()) == 1 and int(plain.argmax()) == 0        # merged: the target wins
    merged3 = torch.softmax(merging.merge_logits(logits, "logit"), -1)
    assert float(p[0, 1]) == pytest.approx(float(merged3[0, 1]))


# -- identity-free metrics ------------------------------------------------------------------------

def _t(success, found=True, chamfer=0.3):
    return {"success": success, "found": found, "chamfer_mm": chamfer}


def test_any_identity_picks_the_better_assignment_per_cloud():
    assert list(swap_identity(np.array([0, 1, 2, 2]))) == [0, 2, 1, 1]
    plain, swapped = [_t(False, chamfer=9.0), _t(False, chamfer=8.0)], [_t(True), _t(True)]
    assert better_assignment(plain, swapped) is swapped
    assert better_assignment(swapped, plain) is swapped
    tie = [_t(True), _t(False, False, None)]
    assert better_assignment(tie, [_t(True), _t(False, False, None)]) is tie   # as-is on a tie


def test_evaluate_reports_any_identity_figures_beside_the_plain_ones(tmp_path):
    """A segmenter that returns the truth with the identities swapped: plain success 0, any-identity 1."""
    from lapclip.diagrams.experiments.evaluate import evaluate_dataset
    from lapclip.diagrams.experiments.generate import generate
    from lapclip.systems.types import Segmentation, to_three_labels

    generate("phantom", 2, 3, tmp_path / "d", scene="test", progress=False)

    class Swapper:
        needs_labels = True

        def segment(self, points, labels=None):
            lab = swap_identity(to_three_labels(labels)).astype(np.uint8)
            return Segmentation(points=points, labels=lab, scores=np.zeros((len(lab), 3), np.float32),
                                model_id="swapper", reason="")

    res = evaluate_dataset(tmp_path / "d", segmenter=Swapper())
    assert res["success_rate"] == 0.0 and res["target_miou"] == 0.0
    assert res["success_rate_any_identity"] == 1.0 and res["target_miou_any_identity"] == pytest.approx(1.0)
