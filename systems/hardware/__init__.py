"""The robot-side driver program (``lapclip driver franka``): drake-franka-driver's LCM contract."""
