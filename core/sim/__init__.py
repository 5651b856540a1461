"""Physics: the humanoid in a Brax pipeline, PD control at 30 Hz, thrown boxes, falls."""
