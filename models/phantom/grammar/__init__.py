"""The phantom grammar: one generator whose draws differ in structure, not only in parameters.

Organs are random implicit surfaces (sums of ellipsoidal metaballs with smoothed noise: implicit.py,
organs.py); the gallbladder lies beside the vessels on either side or behind them, in a liver bed, beside a
liver, apart from it or with no liver at all; the vessel trees branch and join (a duct into a
common-bile-duct-like tube, an artery from a parent vessel, a side branch, or neither: vessels.py), tubes of
1.8-7 mm; supports, rings, graspers, retractors and placed clips, or nothing (items.py); identity conventions
drawn at random (which tube is the duct, on which side it runs, which is thicker). The cameras (cameras.py):
several classes of 3D camera anywhere on a hemisphere at 0.3-1.6 m, any roll. ``build_grammar_phantom(seed)``
(build.py) gives a :class:`~lapclip.models.phantom.phantom.Phantom` whose ``info["structure"]`` says what
was drawn; ``lapclip generate --kind phantom --family grammar`` makes samples of it.
"""

from lapclip.models.phantom.grammar.build import GENERATOR_VERSION, build_grammar_phantom
from lapclip.models.phantom.grammar.cameras import PROFILES, View, draw_view

__all__ = ["GENERATOR_VERSION", "PROFILES", "View", "build_grammar_phantom", "draw_view"]
