"""Drawing of perception and planning results: class palette, Meshcat drawing functions."""
