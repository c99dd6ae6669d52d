"""Spline localizer: target region -> skeleton -> cubic B-spline -> three clip targets per vessel.

Modules:
    config    LocalizerConfig, SkeletonConfig (Scenario.localizer).
    skeleton  extract_skeleton: Laplacian-based contraction (Cao et al. 2010), MST ordering, binned nodes.
    spline    VesselSpline (arc length, tangent, closest point, transformed), fit_vessel_spline.
    localize  localize_vessel: one region -> centreline spline in C and W, targets, status.
    targets   make_targets, target_at, clip_rotation: clip poses X_WT through the trocar.
    adjust    move_target, set_spacing, reorder_targets: operator adjustments.
    metrics   chamfer_to_curve, chamfer_nearest_sample, chamfer_centreline, localize_and_score.
    system    SplineLocalizer (LeafSystem), localize_segmentation.
    bench     bench_localizer, evaluate_ground_truth.
    synthetic tube_surface and test curves (tests, benchmarks).
"""
