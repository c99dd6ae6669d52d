"""Writes notebooks/one_clip.ipynb (kept as code here so reviews see plain Python; run after edits)."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

cells = [
    new_markdown_cell("""# One clip with lapclip

This notebook walks through one clip of the procedure: the scenario, the diagram, a live Meshcat view,
the run (capture, segmentation, spline localization, operator approval, RCM-constrained motion, the clip
closing and its evaluation against the phantom's true centreline), the report and the MCAP log.

Set `LAPCLIP_NOTEBOOK_SHORT=1` (the tests do) for a quick run with ground-truth segmentation."""),
    new_code_cell("""import json, os, tempfile
from pathlib import Path

from lapclip.diagrams.scenario import LoadScenario, DumpScenario
from lapclip.diagrams.procedure import MakeClipPositioningDiagram, RunProcedure

SHORT = bool(os.environ.get("LAPCLIP_NOTEBOOK_SHORT"))
override = "{segmenter: {use_ground_truth: true}}" if SHORT else None
scenario = LoadScenario(scenario_name="OneClip", data=override)
print(DumpScenario(scenario)[:600], "...")"""),
    new_markdown_cell("""## The diagram
Every stage is a LeafSystem; the station exports the same port names in simulation and on hardware."""),
    new_code_cell("""built = MakeClipPositioningDiagram(scenario)
print([built.diagram.GetSubsystemByName(n).get_name() for n in
       ("station", "point_cloud_source", "segmenter", "spline_localizer", "operator_gate", "rcm_controller")])"""),
    new_markdown_cell("""## Run one clip, watching in Meshcat
Open the printed URL in a browser to watch live; `replay.html` in the output folder replays it later."""),
    new_code_cell("""from pydrake.geometry import StartMeshcat
meshcat = StartMeshcat()
out = Path(tempfile.mkdtemp(prefix="lapclip_one_clip_"))
report = RunProcedure(scenario, out_dir=out, meshcat=meshcat)"""),
    new_code_cell("""clip = report["clips"][0]
print(json.dumps(clip, indent=1))
assert report["clip_count"] == 1"""),
    new_markdown_cell("""## The log
`log.mcap` uses Foxglove schemas (open it in Foxglove); here we read it with the mcap library."""),
    new_code_cell("""from collections import Counter
from lapclip.systems.logger.mcap_log import iter_log
counts = Counter(msg.topic for msg in iter_log(out / "log.mcap"))
for topic, n in sorted(counts.items()):
    print(f"{topic:32s} {n}")
events = [m.value["type"] for m in iter_log(out / "log.mcap", topics=["/operator/events"])]
print(events)"""),
]

nb = new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                          "language": "python"}})
path = Path(__file__).with_name("one_clip.ipynb")
nbformat.write(nb, path)
print(f"wrote {path.name}")
