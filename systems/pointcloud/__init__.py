"""Point clouds: simulated Zivid-like capture, preprocessing, the sample format and the source systems.

- ``config``: CameraConfig (with NoiseConfig) and PreprocessConfig (Scenario.camera / .preprocess).
- ``camera``: CloudRenderer (Drake RgbdSensor + headless VTK), depth_to_points, label_targets.
- ``noise``: apply_depth_noise (0.1 mm precision, grazing-angle and specular dropouts, outliers).
- ``preprocess``: preprocess (crop, table removal, outlier removal, 3 mm voxel grid), voxel_grid.
- ``samples``: the .npz sample format, load_sample, Dataset, manifests.
- ``source``: PointCloudSource (live camera) and FileCloudSource (PLY/PCD/sample replay) LeafSystems.
- ``testscene``: a primitive stand-in scene for tests; ``figure``: docs/figures/clouds.png.

Datasets are made by ``lapclip generate`` (lapclip.diagrams.experiments.generate) and ``lapclip import-real``
(lapclip.diagrams.experiments.import_real).
"""
